"""``workbench bench``: speed of each box on the shipped scenes (numbers for docs/results.md)."""

from __future__ import annotations

import time

import numpy as np

from .camera import Camera
from .fit import objective_for
from .geometry import model_triangles
from .joint import JointObjective
from .objective import Objective
from .scene import load_scene


def _per_call(fn, n: int) -> float:
    fn(0)
    t = time.perf_counter()
    for i in range(n):
        fn(i + 1)
    return (time.perf_counter() - t) / n * 1e3


def paper_way_energy(scene, theta, renderer) -> float:
    """The paper's cost model, made fair: one derivation and one pyrender scene per θ (a node
    per terminal, meshed once), then one flat render pass per label, each colouring that label's
    terminals white and the rest black so occlusion holds; background is what no pass covers."""
    import pyrender

    from .geometry import terminal_triangles

    model = scene.grammar.derive(scene.parameters.as_dict(theta))
    cam = scene.camera
    ps = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1, 1, 1])
    materials: list[tuple[str, pyrender.Material]] = []
    for t in model.visible:
        tri = terminal_triangles(t).reshape(-1, 3).astype(np.float32)
        if len(tri):
            mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.0, 0.0, 0.0, 1.0])
            ps.add(pyrender.Mesh([pyrender.Primitive(positions=tri, material=mat, mode=4)]))
            materials.append((t.label, mat))
    ps.add(pyrender.IntrinsicsCamera(cam.fx, cam.fy, cam.cx, cam.cy, znear=cam.znear, zfar=cam.zfar),
           pose=cam.pose)  # fmt: skip
    cost = scene.likelihood.cost
    total = 0.0
    covered = np.zeros((cam.height, cam.width), bool)
    flags = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SKIP_CULL_FACES
    for k, lab in enumerate(scene.labels[1:], start=1):
        for label, mat in materials:
            mat.baseColorFactor = [1.0, 1.0, 1.0, 1.0] if label == lab else [0.0, 0.0, 0.0, 1.0]
        color, depth = renderer.render(ps, flags=flags)
        mask = color[..., 0] > 127
        covered |= depth > 0
        total += float(cost[k][mask].sum())
    total += float(cost[0][~covered].sum())
    return total


def _jitter(theta: np.ndarray, i: int) -> np.ndarray:
    """θ moved by ≤ 0.2 % (unclipped: the scaling grids leave the bounds on purpose)."""
    return theta * (1 + 0.002 * np.sin(i))


def _box_costs(obj: Objective, theta: np.ndarray, n: int) -> dict:
    """ms per derive / triangles / render / energy / whole evaluation around θ (jittered, so
    every call derives and renders anew)."""
    ps, g = obj.params, obj.grammar
    jitter = lambda i: _jitter(theta, i)  # noqa: E731
    derive_ms = _per_call(lambda i: g.derive(ps.as_dict(jitter(i))), n)
    model = obj.model(theta)
    tris_ms = _per_call(lambda i: model_triangles(model, obj.label_ids), n)
    tris, ids = model_triangles(model, obj.label_ids)
    render_ms = _per_call(lambda i: obj.renderer.render_triangles(tris, ids, obj.camera), n)
    lm = obj.label_map(theta)
    energy_ms = _per_call(lambda i: obj.energy_fn.total(lm), n)
    eval_ms = _per_call(lambda i: obj.energy(jitter(i)), n)
    return {"terminals": len(model.visible), "triangles": len(tris), "ms_per_derive": derive_ms,
            "ms_per_triangles": tris_ms, "ms_per_render": render_ms, "ms_per_energy": energy_ms,
            "ms_per_eval": eval_ms, "evals_per_s": 1e3 / eval_ms}  # fmt: skip


def speed(scene_path, n: int = 30) -> dict:
    """Box costs on a scene at its θ0, beside the paper's way of evaluating the same energy."""
    from .render.contexts import offscreen

    scene = load_scene(scene_path)
    obj = objective_for(scene)
    theta = scene.parameters.values
    jitter = lambda i: _jitter(theta, i)  # noqa: E731
    if isinstance(obj, JointObjective):  # the boxes of one view; then the whole problem's evaluation
        out = _box_costs(obj.parts[0], theta, n)
        out.update(_views_cost(obj, jitter, n))
    else:
        out = _box_costs(obj, theta, n)
    views = [scene.view(i) for i in range(len(scene.views))]
    with offscreen(scene.camera.width, scene.camera.height) as r:
        paper_ms = _per_call(lambda i: sum(paper_way_energy(v, jitter(i), r) for v in views), max(3, n // 5))
    out["paper_way_ms_per_eval"] = paper_ms
    out["speedup_vs_paper_way"] = paper_ms / out["ms_per_eval"]
    # θ0 often sits on a repeat-count jump (17.5 / 3.5 floors) that a proportional jitter keeps:
    # move each parameter its own way, so no gradient needs the finite-difference fallback
    m, span = max(3, n // 3), obj.params.upper - obj.params.lower
    off = lambda i: theta + 0.003 * span * np.sin(i + 1 + np.arange(len(theta)))  # noqa: E731
    out["ms_per_gradient"] = _per_call(lambda i: obj.energy_and_gradient(off(i)), m)
    out["ms_per_fd_gradient"] = _per_call(lambda i: obj.fd_gradient(off(i)), m)
    out["gradient_speedup"] = out["ms_per_fd_gradient"] / out["ms_per_gradient"]
    # the area-weighted energy's gradient from a render at 4 × 4 the resolution (the accurate one)
    # (None where a render 4 × the image's longer side would pass the renderer's limit)
    try:
        obj.check_supersample(4)
        out["ms_per_gradient_supersample4"] = _per_call(lambda i: obj.energy_and_gradient(off(i), 4), m)
    except ValueError:
        out["ms_per_gradient_supersample4"] = None
    out.update(_batched(obj, off, m))
    out["speedup_vs_paper_way_k32"] = paper_ms * out["evals_per_s_k32"] / 1e3
    quarter = obj.scaled(0.25)
    out["quarter"] = {"ms_per_eval": _per_call(lambda i: quarter.energy(off(i)), n),
                      **_batched(quarter, off, m)}  # fmt: skip
    out["quarter"]["evals_per_s"] = 1e3 / out["quarter"]["ms_per_eval"]
    return out


def _views_cost(obj: JointObjective, jitter, n: int) -> dict:
    """ms per evaluation of the first k views, k = 1 … V (θg derived once per evaluation)."""
    by = {"1": _per_call(lambda i: obj.parts[0].energy(jitter(i)), n)}
    for k in range(2, len(obj.parts) + 1):
        sub = JointObjective(obj.names[:k], obj.parts[:k])
        by[str(k)] = _per_call(lambda i, sub=sub: sub.energy(jitter(i)), n)
    return {"views": len(obj.parts), "ms_per_eval_by_views": by, "ms_per_eval": by[str(len(obj.parts))],
            "evals_per_s": 1e3 / by[str(len(obj.parts))]}  # fmt: skip


def _batched(obj: Objective, off, n: int) -> dict:
    """Energy evaluations per second when K θ come at once (a CMA-ES generation, a gradient's
    stencil): one batched derivation (Grammar.derive_many), then a render and a gather each."""
    out = {}
    for k in (8, 32):
        ms = _per_call(lambda i, k=k: obj.energies([off(k * i + j) for j in range(k)]), max(2, n // 2)) / k
        out[f"evals_per_s_k{k}"] = 1e3 / ms
    return out


def scaling(scene_path, n: int = 10, sizes=(0.25, 0.5, 1.0, 2.0),
            grids=((1, 2), (3, 4), (6, 8), (9, 12), (13, 16))) -> dict:  # fmt: skip
    """How the box costs grow with image size (the scene's camera scaled) and with terminal count
    (a facade grammar's floors × bays, framed by a camera at the scene's resolution)."""
    scene = load_scene(scene_path)
    obj = objective_for(scene)
    theta = scene.parameters.values
    by_size = {}
    for f in sizes:
        o = obj.scaled(f)
        by_size[f"{o.camera.width}x{o.camera.height}"] = _box_costs(o, theta, n)
    by_terminals = {}
    ps = scene.parameters
    for floors, bays in grids:
        v = ps.as_dict(theta)
        bay = v["window.width"] + v["window.wallpane"]
        v.update({"facade.width": bays * bay, "facade.height": floors * v["floor.height"]})
        th = ps.with_values(v).values  # outside the fitting bounds on purpose: only timed
        lo, hi = obj.grammar.derive(v).bounds()
        centre, extent = (lo + hi) / 2, float(np.max(hi - lo))
        cam = Camera.look_at(centre + np.array([0.6, 0.2, 1.6]) * extent, centre, width=obj.camera.width,
                             height=obj.camera.height, yfov_deg=40.0, zfar=100 * extent)  # fmt: skip
        o = Objective(obj.grammar, cam, obj.likelihood, ps, obj.renderer)
        row = _box_costs(o, th, n)
        by_terminals[str(row["terminals"])] = row
    return {"image_size": by_size, "terminals": by_terminals}


def run(scenes, n: int = 30) -> dict:
    return {"speed": {_name(s): speed(s, n) for s in scenes}, "machine": machine()}


def machine() -> dict:
    import os
    import platform

    return {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "system": platform.platform()}  # fmt: skip


def _name(path) -> str:
    from pathlib import Path

    p = Path(path)
    return p.parent.name if p.name == "scene.toml" else p.stem


def _table(rows: dict[str, dict], cols: list[str], first: str) -> str:
    lines = [f"| {first} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.2f}" if isinstance(row[c], float) else str(row[c])
                                                 for c in cols) + " |")  # fmt: skip
    return "\n".join(lines)


def scaling_tables(doc: dict) -> str:
    cols = ["terminals", "ms_per_derive", "ms_per_triangles", "ms_per_render", "ms_per_energy", "ms_per_eval"]
    return (_table(doc["image_size"], cols, "image") + "\n\n" + _table(doc["terminals"], cols[1:], "terminals"))


def table(doc: dict) -> str:
    cols = ["terminals", "ms_per_derive", "ms_per_triangles", "ms_per_render", "ms_per_energy", "ms_per_eval",
            "evals_per_s", "evals_per_s_k8", "evals_per_s_k32", "paper_way_ms_per_eval", "speedup_vs_paper_way",
            "speedup_vs_paper_way_k32", "ms_per_gradient", "ms_per_fd_gradient", "gradient_speedup",
            "ms_per_gradient_supersample4"]  # fmt: skip
    return _table(doc["speed"], cols, "scene")
