"""``workbench bench suite``: how often, how well and how fast each searcher recovers θg.

Each scene is fitted from ``trials`` starts drawn uniformly inside the parameter bounds (fixed
seeds, the same starts for every method). A fit succeeds when every parameter with a truth
value lies within 2 % of it. Trials run in worker processes, one OSMesa context each.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .cluster import engine, n_workers

SUCCESS_PCT = 2.0
SUITE_SCENES = ("three_blocks", "facade", "house", "silo", "mug")


def starts(params, trials: int, seed: int) -> np.ndarray:
    """(trials, n) starting vectors: free parameters uniform in their bounds, fixed ones as given."""
    rng = np.random.default_rng(seed)
    u = rng.random((trials, len(params.names)))
    th = np.array([params.from_unit(row) for row in u])
    return np.where(params.free, th, params.values)


def worst_error_pct(params, theta: np.ndarray, truth: dict[str, float]) -> float:
    vals = params.as_dict(theta)
    return max((abs(vals[k] - v) / abs(v) * 100 if v else abs(vals[k]) * 100
                for k, v in truth.items() if k in vals), default=0.0)  # fmt: skip


_SCENES: dict = {}  # per worker process: scene path → (scene, objective)


def view_offsets(names: tuple[str, ...], trials: int, offset: float, seed: int, views: int = 1) -> np.ndarray:
    """(trials, views, 4) θv offsets (yaw°, pitch°, distance factor − 1, yfov°) drawn in
    [−offset, offset] (distance: offset %), zero where not estimated."""
    from .view import VIEW_NAMES

    d = np.stack([np.random.default_rng(seed + 1 + v).uniform(-offset, offset, (trials, 4)) for v in range(views)], 1)
    return d * np.array([0.01 if n == "view.distance" else 1.0 for n in VIEW_NAMES]) \
        * np.array([n[5:] in names for n in VIEW_NAMES])  # fmt: skip


# a suite method is a searcher's name, or one of these: a searcher with settings
VARIANTS = {"gd-fd": ("gd", {"gradient": "fd"}),  # the paper's descent, one-sided differences
            "robust-lbfgs": ("robust", {"polish": "lbfgs"}),  # L-BFGS-B before each compass search
            "robust-sweep": ("robust", {"sweeps": 1})}  # one coordinate sweep first (repeat counts)


def method_spec(name: str) -> tuple[str, dict]:
    """(searcher, settings) of a suite method name."""
    from .optimize import METHODS

    if name in VARIANTS:
        return VARIANTS[name]
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}: choose from {', '.join([*METHODS, *VARIANTS])}")
    return name, {}


def _trial(job: tuple) -> dict:
    from dataclasses import replace

    from .fit import fit, objective_for
    from .joint import JointObjective
    from .scene import load_scene
    from .view import view_error

    path, method, theta0, view, offset = job
    if path not in _SCENES:
        scene = load_scene(path)
        _SCENES[path] = (scene, objective_for(scene))
    scene, obj = _SCENES[path]
    out = {}
    if view:  # every view's camera moved by its offset, where its θv is estimated
        ref = objective_for(scene, obj.renderer, fit_view=view).view
        orbits = ref if scene.others else (ref,)
        truth_cams = [v.camera for v in scene.views]
        wrong = [o.camera(o.parameters.values + np.asarray(off) * o.parameters.free)
                 for o, off in zip(orbits, offset)]  # fmt: skip
        for i, cam in enumerate(wrong):
            scene = scene.with_view(i, replace(scene.view(i), camera=cam))
        obj = objective_for(scene, obj.renderer, fit_view=view)
    t = time.perf_counter()
    searcher, settings = method_spec(method)
    res = fit(scene, searcher, theta0=np.asarray(theta0), objective=obj, **settings)
    err = worst_error_pct(obj.model_params, res.theta[: obj.n_model], scene.truth_params)
    if view:  # the worst view
        fitted = obj.cameras_at(res.theta) if isinstance(obj, JointObjective) else [obj.camera_at(res.theta)]
        errs = [view_error(f, t) for f, t in zip(fitted, truth_cams)]
        out = {"view_" + k: max(e[k] for e in errs) for k in errs[0]}
        out["view_start_axis_deg"] = max(view_error(w, t)["axis_deg"] for w, t in zip(wrong, truth_cams))
    return {"error_pct": err, "seconds": time.perf_counter() - t, "renders": res.renders,
            "evaluations": res.evaluations, "success": err <= SUCCESS_PCT, **out}  # fmt: skip


def summarize(trials: list[dict]) -> dict:
    med = {k: float(np.median([t[k] for t in trials])) for k in trials[0] if k.startswith("view_")}
    return {
        "success_rate": float(np.mean([t["success"] for t in trials])),
        "median_error_pct": float(np.median([t["error_pct"] for t in trials])),
        "median_seconds": float(np.median([t["seconds"] for t in trials])),
        "median_renders": float(np.median([t["renders"] for t in trials])),
        "trials": len(trials),
        **{"median_" + k: v for k, v in med.items()},
    }


def run(scene_paths: dict[str, Path], *, trials: int = 20, methods=("robust", "gd", "gd-fd"), seed: int = 0,
        workers: int | None = None, speed_repeat: int = 20, fit_view: tuple[str, ...] = (),
        view_offset: float = 3.0, scheduler: str | None = None, log=print) -> dict:  # fmt: skip
    """The suite document: ``scenes`` (first method), ``baseline`` (the others), ``speed``, ``machine``."""
    from . import bench
    from .scene import load_scene

    for m in methods:
        method_spec(m)  # an unknown name fails here, not in a worker
    jobs, keys = [], []
    for name, path in scene_paths.items():
        scene = load_scene(path)
        if not scene.truth_params:
            raise ValueError(f"{path}: the suite needs a scene with [truth] properties")
        offsets = view_offsets(fit_view, trials, view_offset, seed, len(scene.views))
        for method in methods:
            for k, th in enumerate(starts(scene.parameters, trials, seed)):
                jobs.append((str(path), method, th.tolist(), tuple(fit_view), offsets[k].tolist()))
                keys.append((name, method, k))
    workers = workers or min(os.cpu_count() or 1, 4)
    results: dict[tuple[str, str], list[dict]] = {}
    t0 = time.perf_counter()
    with engine(scheduler, workers) as client:  # one task per trial, on Dask (cluster.py)
        workers = n_workers(client)
        for (name, method, k), fut in zip(keys, client.map(_trial, jobs, pure=False)):
            r = fut.result()
            results.setdefault((name, method), []).append(r)
            log(f"{name:>13} {method:>7} trial {k + 1:>2}/{trials}: worst error {r['error_pct']:7.3f} %  "
                f"{r['seconds']:6.1f} s  {r['renders']:5d} renders")  # fmt: skip
    doc: dict = {"scenes": {}, "baseline": {m: {} for m in methods[1:]}, "speed": {},
                 "settings": {"trials": trials, "seed": seed, "workers": workers, "methods": list(methods),
                              "success_pct": SUCCESS_PCT, "wall_seconds": time.perf_counter() - t0,
                              "fit_view": list(fit_view), "view_offset": view_offset if fit_view else 0.0}}  # fmt: skip
    for (name, method), rs in results.items():
        (doc["scenes"] if method == methods[0] else doc["baseline"][method])[name] = summarize(rs)
    for name, path in scene_paths.items():
        doc["speed"][name] = bench.speed(path, speed_repeat)
    doc["machine"] = bench.machine()
    return doc


def table(doc: dict) -> str:
    methods = doc["settings"]["methods"]
    view = bool(doc["settings"].get("fit_view"))
    lines = ["| scene | method | success | median worst error % | median s | median renders |"
             + (" median start axis ° | median view axis ° | median eye offset | median yfov ° |" if view else ""),
             "|---|---|---|---|---|---|" + ("---|---|---|---|" if view else "")]  # fmt: skip
    for name in doc["scenes"]:
        for m in methods:
            row = doc["scenes"][name] if m == methods[0] else doc["baseline"][m].get(name)
            if row:
                lines.append(f"| {name} | {m} | {row['success_rate'] * 100:.0f} % | {row['median_error_pct']:.3f} "
                             f"| {row['median_seconds']:.1f} | {row['median_renders']:.0f} |"
                             + (f" {row['median_view_start_axis_deg']:.2f} | {row['median_view_axis_deg']:.3f} "
                                f"| {row['median_view_eye']:.3f} "
                                f"| {row['median_view_yfov_deg']:.3f} |" if view else ""))  # fmt: skip
    return "\n".join(lines)
