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
from .metrics import segmentation_scores
from .objective import Objective
from .optimize import Iteration, make_optimizer
from .overlay import label_image, overlay
from .psml import ParameterSet, write_properties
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


def objective_for(scene: Scene, renderer=None, *, fit_view: bool | Sequence[str] = False,
                  fixed: Collection[str] = ()) -> Objective:  # fmt: skip
    """The scene's E(θ); with ``fit_view`` θ also carries the view θv (:mod:`workbench.view`):
    ``True`` for its orbit (yaw, pitch), or the names of those to estimate. ``fixed`` names
    parameters that stay where θ0 puts them (as ``KEY.fixed = true`` in a properties file)."""
    params = scene.parameters
    if fixed:
        unknown = set(fixed) - set(params.names)
        if unknown:
            raise KeyError(f"unknown parameter(s) to fix: {', '.join(sorted(unknown))}")
        params = ParameterSet(tuple(replace(p, fixed=p.fixed or p.name in fixed) for p in params.params))
    view = None
    if fit_view:
        from .view import DEFAULT_FREE, OrbitView

        free = DEFAULT_FREE if fit_view is True else tuple(fit_view)
        view = OrbitView.around(scene.camera, scene.grammar.derive(scene.parameters.as_dict()), free=free)
    return Objective(scene.grammar, scene.camera, scene.likelihood, params, renderer, view=view)


def fit(scene: Scene, method: str = "robust", *, theta0: np.ndarray | None = None,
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
    theta = best.theta if method != "gd" else history[-1].theta  # gd reports where it stopped
    return FitResult(method, theta0, theta, obj.report(theta).total, obj.report(theta0).total,
                     history, obj.evaluations - ev0, obj.renders - r0,
                     time.perf_counter() - t0, stopped)  # fmt: skip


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


def truth_summary(scene: Scene, values: dict[str, float], label_map: np.ndarray) -> dict | None:
    if scene.truth_params is None and scene.truth_labels is None:
        return None
    out: dict = {}
    if scene.truth_params:
        out["params"] = scene.truth_params
        out["error_pct"] = {k: abs(values[k] - v) / abs(v) * 100 if v else abs(values[k]) * 100
                            for k, v in scene.truth_params.items() if k in values}  # fmt: skip
        out["max_error_pct"] = max(out["error_pct"].values(), default=0.0)
    if scene.truth_labels is not None:
        out.update(segmentation_scores(label_map, scene.truth_labels, scene.labels))
    return out


def write_render(scene: Scene, obj: Objective, theta: np.ndarray, out: str | Path) -> tuple[np.ndarray, EnergyReport]:
    """What ``workbench render`` writes, as one result set (:func:`~workbench.io.result_set`):
    ``labels.png``, ``masks/LABEL.png``, ``overlay.png`` and ``energy.json`` for θ."""
    with result_set(out) as stage:
        lm, rep = _render_files(scene, obj, theta, stage)
        doc = {**rep.as_dict(), "params": obj.model_params.as_dict(np.asarray(theta)[: obj.n_model])}
        write_json_atomic(stage / "energy.json", doc)
    return lm, rep


def _render_files(scene: Scene, obj: Objective, theta: np.ndarray, out: Path) -> tuple[np.ndarray, EnergyReport]:
    lm = obj.label_map(theta)
    rep = obj.report(theta)
    write_image_atomic(out / "labels.png", label_image(lm, scene.labels))
    for k, lab in enumerate(scene.labels):
        write_image_atomic(child(out, "masks", f"{lab}.png"), ((lm == k) * 255).astype(np.uint8))
    write_image_atomic(out / "overlay.png", overlay(scene.image, lm, scene.labels))
    return lm, rep


def write_fit(scene: Scene, obj: Objective, result: FitResult, out: str | Path, *,
              command: str | None = None) -> dict:  # fmt: skip
    """Every file ``workbench fit`` writes, as one result set; returns the ``result.json`` document.

    ``command`` is how the result was made, for the properties header (default: the CLI's
    ``workbench fit --method M``)."""
    with result_set(out) as stage:
        return _fit_files(scene, obj, result, stage, command or f"workbench fit --method {result.method}")


def _fit_files(scene: Scene, obj: Objective, result: FitResult, out: Path, command: str) -> dict:
    from .plots import energy_plot

    ps, n = obj.params, obj.n_model
    values = obj.model_params.as_dict(result.theta[:n])
    lm, rep = _render_files(scene, obj, result.theta, out)
    write_properties(out / "params.properties", obj.model_params.with_values(result.theta[:n]),
                     header=f"fitted by {command}\nscene: {scene.path}")  # fmt: skip
    names = ps.names
    rows = ["iteration,energy,evaluations,renders," + ",".join(names)]
    npix = obj.npix
    for h in result.history:
        rows.append(f"{h.index},{h.energy * npix:.6f},{h.evaluations},{h.renders},"
                    + ",".join(f"{v:.9g}" for v in h.theta))  # fmt: skip
    write_text_atomic(out / "energy.csv", "\n".join(rows) + "\n")
    energy_plot(scene, obj, result.history, out / "energy.png")
    export(obj.model(result.theta), out / "model.glb")
    doc = {
        "method": result.method,
        "scene": str(scene.path),
        "params": values,
        "initial_params": obj.model_params.as_dict(result.theta0[:n]),
        "energy": result.energy,
        "initial_energy": result.initial_energy,
        "per_label": rep.per_label,
        "iterations": len(result.history) - 1,
        "evaluations": result.evaluations,
        "renders": result.renders,
        "seconds": result.seconds,
        "stopped": result.stopped,
        "history": [
            {"iteration": h.index, "energy": h.energy * npix, "params": ps.as_dict(h.theta)}
            for h in result.history
        ],
    }
    if obj.view is not None:
        from .synth import camera_toml

        table = obj.view.table(result.theta[n:])
        doc["view"] = {"params": dict(zip(ps.names[n:], map(float, result.theta[n:]))), "camera": table}
        write_text_atomic(out / "camera.toml", f"# the view fitted by workbench fit --fit-view\n"
                                               f"{camera_toml(table)}\n")  # fmt: skip
    truth = truth_summary(scene, values, lm)
    if truth is not None:
        doc["truth"] = truth
    write_json_atomic(out / "result.json", doc)
    return doc
