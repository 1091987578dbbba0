"""Fitting a scene and writing what ``render``/``fit`` promise (DESIGN.md), atomically."""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .energy import EnergyReport
from .geometry import export
from .io import child, result_set, write_image_atomic, write_json_atomic, write_text_atomic
from .joint import GAUGE_FIXED, JointObjective
from .metrics import segmentation_scores
from .objective import Objective
from .optimize import DEFAULT_METHOD, Iteration, make_optimizer
from .overlay import label_image, overlay
from .psml import write_properties
from .scene import Scene


@dataclass
class FitResult:
    method: str
    theta0: np.ndarray
    theta: np.ndarray
    energy: float  # total E at θ
    initial_energy: float
    history: list[Iteration] = field(default_factory=list)
    evaluations: int = 0
    renders: int = 0
    seconds: float = 0.0
    stopped: bool = False
    supersample: int = 1  # > 1: the history's energies are the area-weighted E the search descended

    @property
    def iterations(self) -> int:
        """How many iterations the search made: its answer, repeated last where it ended on
        another point (:func:`fit`), keeps its own iteration's number."""
        return max((h.index for h in self.history), default=0)


def objective_for(scene: Scene, renderer=None, *, fit_view: bool | Sequence[str] = False,
                  fixed: Collection[str] = ()) -> Objective | JointObjective:  # fmt: skip
    """The scene's E(θ); with ``fit_view`` θ also carries the view θv (:mod:`workbench.view`):
    ``True`` for its orbit (yaw, pitch), or the names of those to estimate. ``fixed`` names
    parameters that stay where θ0 puts them (as ``KEY.fixed = true`` in a properties file).

    A multi-view scene gives a :class:`~workbench.joint.JointObjective` (Σ over views) with one
    θv per view; the first view's distance and yfov stay fixed, as they set the world's scale."""
    params = scene.parameters.holding(fixed) if fixed else scene.parameters
    orbits = [None] * len(scene.views)
    if fit_view:
        from .view import DEFAULT_FREE, OrbitView

        free = DEFAULT_FREE if fit_view is True else tuple(fit_view)
        model0 = scene.grammar.derive(scene.parameters.as_dict())
        orbits = [OrbitView.around(v.camera, model0, free=tuple(f for f in free if i or len(scene.views) == 1
                                                             or f not in GAUGE_FIXED))
                  for i, v in enumerate(scene.views)]  # fmt: skip
    if len(scene.views) == 1:
        return Objective(scene.grammar, scene.camera, scene.likelihood, params, renderer, view=orbits[0])
    return JointObjective.of(scene.grammar, [(v.name, v.camera, v.likelihood, o) for v, o in zip(scene.views, orbits)],
                             params, renderer)  # fmt: skip


def fit(scene: Scene, method: str = DEFAULT_METHOD, *, theta0: np.ndarray | None = None,
        objective: Objective | None = None, on_iteration: Callable[[Iteration], None] | None = None,
        should_stop: Callable[[], bool] | None = None, workers: int = 1, **settings) -> FitResult:  # fmt: skip
    """Search θg for ``scene`` from θ0 (default: the scene's starting guess).

    ``workers`` > 1 evaluates each gradient's perturbations (``gd``) or each CMA-ES generation
    in that many processes.
    """
    obj = objective or objective_for(scene)
    if workers > 1 and obj.pool is None:
        from .parallel import EvaluatorPool

        obj.pool = EvaluatorPool(obj, workers)
        try:
            return fit(scene, method, theta0=theta0, objective=obj, on_iteration=on_iteration,
                       should_stop=should_stop, **settings)  # fmt: skip
        finally:
            obj.pool.close()
            obj.pool = None
    ps = obj.params
    theta0 = ps.values if theta0 is None else np.asarray(theta0, float)
    if len(theta0) == obj.n_model < len(ps):  # θg alone: the view starts at the scene's camera
        theta0 = np.concatenate([theta0, ps.values[obj.n_model :]])
    ev0, r0 = obj.evaluations, obj.renders
    t0 = time.perf_counter()
    history: list[Iteration] = []
    best: Iteration | None = None
    stopped = False
    for step in _iterations(obj, method, theta0, settings):
        history.append(step)
        if best is None or step.energy <= best.energy:
            best = step
        if on_iteration:
            on_iteration(step)
        if should_stop and should_stop():
            stopped = True
            break
    assert best is not None
    if method != "gd" and best is not history[-1]:
        # the search ended on a point it turned down (robust's last narrow CMA-ES, a Stop after a
        # probe): its answer comes last, under its own iteration's number, so the plot,
        # energy.csv and the history end on the returned θ
        history.append(Iteration(best.index, best.theta, best.energy, obj.evaluations, obj.renders))
        if on_iteration:
            on_iteration(history[-1])
    theta = best.theta if method != "gd" else history[-1].theta  # gd reports where it stopped
    # the search's counts and time, read before the two reports below render: the same numbers
    # as the history's last entry (energy.csv's last row said 3,594 renders, result.json 3,596)
    evaluations, renders, seconds = obj.evaluations - ev0, obj.renders - r0, time.perf_counter() - t0
    return FitResult(method, theta0, theta, obj.report(theta).total, obj.report(theta0).total,
                     history, evaluations, renders, seconds, stopped, settings.get("supersample", 1))  # fmt: skip


# With a view to estimate: θg alone at the current view, globally and with more restarts (at
# a view a few degrees off, the right repeat-count basin is narrower), then θg and θv together
# from there, locally.
HELD_SETTINGS = {"restarts": 3}
JOINT_SETTINGS = {"sigma0": 0.05, "restarts": 0}
VIEW_ROUNDS = 2


def _iterations(obj: Objective, method: str, theta0: np.ndarray, settings: dict) -> Iterator[Iteration]:
    """The searcher's iterations. With a view to estimate, alternate: θg at the current view
    (a global search over θg and θv together lands in wrong repeat-count basins far more often),
    then θg and θv together from there, locally; twice, so θg is searched again at a better view."""
    if isinstance(obj, JointObjective) and obj.view is None and method in ("robust", "cmaes"):
        theta0 = _proposed_start(obj, method, theta0, settings)  # (--fit-view has its own rounds)
    if obj.view is None or not obj.params.free[obj.n_model :].any():
        yield from make_optimizer(method, **settings).iterate(obj, theta0)
        return
    held, start, index = obj.with_view_free(()), np.asarray(theta0, float), 0
    gd = method == "gd"
    cma = method in ("robust", "cmaes")  # the restart settings are CMA-ES's
    alone = {**(HELD_SETTINGS if cma else {}), **settings}
    joint = {**(JOINT_SETTINGS if cma else {}), **settings}
    for _ in range(VIEW_ROUNDS):
        for o, kw in ((held, alone), (obj, joint)):
            best = None
            for step in make_optimizer(method, **kw).iterate(o, start):
                if gd or best is None or step.energy <= best.energy:
                    best = step
                yield replace(step, index=index + step.index)
            index += step.index + 1
            start = best.theta


def _view_files(scene: Scene, obj, theta: np.ndarray, out: Path, doc: dict) -> None:
    """The fitted view(s): ``camera.toml`` (per view under ``NAME/``) and ``result.json``'s ``view``."""
    from .synth import camera_toml

    n, names = obj.n_model, obj.params.names
    parts = [(scene.name, obj, theta)] if not scene.others else \
        [(nm, p, obj.part_theta(theta, i)) for i, (nm, p) in enumerate(zip(obj.names, obj.parts))]  # fmt: skip
    tables = {}
    for name, part, th in parts:
        if part.view is None:
            continue
        tables[name] = part.view.table(th[n:])
        where = child(out, name, "camera.toml") if name and scene.others else out / "camera.toml"
        write_text_atomic(where, f"# the view fitted by workbench fit --fit-view\n{camera_toml(tables[name])}\n")
    doc["view"] = {"params": dict(zip(names[n:], map(float, theta[n:])))}
    if scene.others:
        doc["view"]["cameras"] = tables
    else:
        doc["view"]["camera"] = tables[scene.name]


def _scores(scene: Scene, label_map: np.ndarray) -> dict:
    if scene.truth_labels is None:
        return {}
    s = segmentation_scores(label_map, scene.truth_labels, scene.labels)
    return {"pixel_accuracy": s["pixel_accuracy"], "mean_iou": s["mean_iou"]}


def _proposed_start(obj: JointObjective, method: str, theta0: np.ndarray, settings: dict) -> np.ndarray:
    """Each view proposes θg (the searcher's coarse global stage on that view alone, its view
    held); the joint search starts from whichever proposal, or θ0, the joint energy likes best.
    One deceptive view (the facade seen from its left: a basin of too few floors that most random
    starts fall into) then cannot lead the joint search astray when another view is clear."""
    searcher = make_optimizer(method, **settings)
    theta0, m = np.asarray(theta0, float), obj.n_model
    cands = [theta0]
    for i, part in enumerate(obj.parts):
        th = searcher.propose(part, obj.part_theta(theta0, i))
        cands.append(np.concatenate([th[:m], theta0[m:]]))
    return cands[int(np.argmin(obj.energies(cands)))]


def truth_summary(scene: Scene, values: dict[str, float], label_map: np.ndarray) -> dict | None:
    """Parameter errors and segmentation scores against the truth; ``label_map`` may stack every
    view's map, raveled and concatenated in view order (scores pooled over the views), when
    every view has truth labels."""
    truth_labels = scene.truth_labels
    if scene.others:
        views = scene.views
        truth_labels = np.concatenate([v.truth_labels.ravel() for v in views]) \
            if all(v.truth_labels is not None for v in views) else None  # fmt: skip
    if scene.truth_params is None and truth_labels is None:
        return None
    out: dict = {}
    if scene.truth_params:
        out["params"] = scene.truth_params
        out["error_pct"] = {k: abs(values[k] - v) / abs(v) * 100 if v else abs(values[k]) * 100
                            for k, v in scene.truth_params.items() if k in values}  # fmt: skip
        out["max_error_pct"] = max(out["error_pct"].values(), default=0.0)
    if truth_labels is not None and label_map.shape == truth_labels.shape:
        out.update(segmentation_scores(label_map, truth_labels, scene.labels))
    return out


def write_render(scene: Scene, obj: Objective, theta: np.ndarray, out: str | Path) -> tuple[np.ndarray, EnergyReport]:
    """What ``workbench render`` writes, as one result set (:func:`~workbench.io.result_set`):
    ``labels.png``, ``masks/LABEL.png``, ``overlay.png`` (per view under ``NAME/`` in a
    multi-view scene) and ``energy.json`` for θ; returns the first view's label map."""
    with result_set(out) as stage:
        shots, rep = _render_files(scene, obj, theta, stage)
        doc = {**rep.as_dict(), "params": obj.model_params.as_dict(np.asarray(theta)[: obj.n_model])}
        if scene.others:
            doc["views"] = {s.name: s.report.as_dict() for s in shots}
        write_json_atomic(stage / "energy.json", doc)
    return shots[0].label_map, rep


@dataclass(frozen=True, eq=False)
class Shot:
    """One view's outcome at θ: its one-view scene, label map and energy report."""

    name: str
    scene: Scene
    label_map: np.ndarray
    report: EnergyReport


def shots(scene: Scene, obj: Objective | JointObjective, theta: np.ndarray, model=None) -> list[Shot]:
    """Every view's label map and energy at θ (one entry for a one-view scene)."""
    if not isinstance(obj, JointObjective):
        lm = obj.label_map(theta, model)
        return [Shot(scene.name, scene, lm, obj.energy_fn.report(lm))]
    model = model or obj.model(theta)
    return [Shot(name, scene.view(i), lm, p.energy_fn.report(lm))
            for i, (name, p, lm) in enumerate(zip(obj.names, obj.parts, obj.label_maps(theta, model)))]  # fmt: skip


def _render_files(scene: Scene, obj, theta: np.ndarray, out: Path) -> tuple[list[Shot], EnergyReport]:
    found = shots(scene, obj, theta)
    for s in found:
        d = child(out, s.name) if scene.others else out
        write_image_atomic(d / "labels.png", label_image(s.label_map, scene.labels))
        for k, lab in enumerate(scene.labels):
            write_image_atomic(child(d, "masks", f"{lab}.png"), ((s.label_map == k) * 255).astype(np.uint8))
        write_image_atomic(d / "overlay.png", overlay(s.scene.image, s.label_map, scene.labels))
    return found, obj.report(theta)


def write_fit(scene: Scene, obj: Objective, result: FitResult, out: str | Path, *,
              command: str | None = None, extra=None, notes: dict | None = None) -> dict:  # fmt: skip
    """Every file ``workbench fit`` writes, as one result set; returns the ``result.json`` document.

    ``command`` is how the result was made, for the properties header (default: the CLI's
    ``workbench fit --method M``); ``extra(folder)`` writes more files into the same set;
    ``notes``: more keys for ``result.json``."""
    with result_set(out) as stage:
        doc = _fit_files(scene, obj, result, stage, command or f"workbench fit --method {result.method}", notes)
        if extra is not None:
            extra(stage)
        return doc


def _fit_files(scene: Scene, obj: Objective, result: FitResult, out: Path, command: str,
               notes: dict | None = None) -> dict:  # fmt: skip
    from .plots import energy_plot

    ps, n = obj.params, obj.n_model
    values = obj.model_params.as_dict(result.theta[:n])
    found, rep = _render_files(scene, obj, result.theta, out)
    write_properties(out / "params.properties", obj.model_params.with_values(result.theta[:n]),
                     header=f"fitted by {command}\nscene: {scene.path}")  # fmt: skip
    names = ps.names
    # at S > 1 the history holds the area-weighted E_S the search descended: the column says so
    column = "energy" if result.supersample == 1 else f"energy_supersample{result.supersample}"
    rows = [f"iteration,{column},evaluations,renders," + ",".join(names)]
    npix = obj.npix
    for h in result.history:
        rows.append(f"{h.index},{h.energy * npix:.6f},{h.evaluations},{h.renders},"
                    + ",".join(f"{v:.9g}" for v in h.theta))  # fmt: skip
    write_text_atomic(out / "energy.csv", "\n".join(rows) + "\n")
    energy_plot(scene, obj, result.history, out / "energy.png", supersample=result.supersample)
    export(obj.model(result.theta), out / "model.glb")
    doc = {
        "method": result.method,
        "scene": str(scene.path),
        "params": values,
        "initial_params": obj.model_params.as_dict(result.theta0[:n]),
        "energy": result.energy,
        "initial_energy": result.initial_energy,
        "per_label": rep.per_label,
        "iterations": result.iterations,
        "evaluations": result.evaluations,
        "renders": result.renders,
        "seconds": result.seconds,
        "stopped": result.stopped,
        "supersample": result.supersample,
        "history": [
            {"iteration": h.index, "energy": h.energy * npix, "params": ps.as_dict(h.theta)}
            for h in result.history
        ],
    }
    if obj.view is not None:
        _view_files(scene, obj, result.theta, out, doc)
    truth = truth_summary(scene, values, np.concatenate([s.label_map.ravel() for s in found]) if scene.others
                          else found[0].label_map)  # pooled over the views  # fmt: skip
    if truth is not None:
        doc["truth"] = truth
    if scene.others:
        doc["views"] = {s.name: {"energy": s.report.total, "per_label": s.report.per_label,
                                 **_scores(s.scene, s.label_map)} for s in found}  # fmt: skip
    doc.update(notes or {})
    write_json_atomic(out / "result.json", doc)
    return doc
