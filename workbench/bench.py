"""``workbench bench``: speed of each box on the shipped scenes (numbers for the README)."""

from __future__ import annotations

import platform
import time

import numpy as np

from .fit import objective_for
from .scene import load_scene


def _per_call(fn, n: int) -> float:
    fn(0)
    t = time.perf_counter()
    for i in range(n):
        fn(i + 1)
    return (time.perf_counter() - t) / n * 1e3


def paper_way_energy(scene, theta, renderer_factory) -> float:
    """The paper's cost model: a fresh scene with one node per terminal, one pass per label."""
    import pyrender

    from .geometry import terminal_triangles

    model = scene.grammar.derive(scene.parameters.as_dict(theta))
    cam = scene.camera
    total = 0.0
    r = renderer_factory()
    cost = scene.likelihood.cost
    covered = np.zeros((cam.height, cam.width), bool)
    for k, lab in enumerate(scene.labels[1:], start=1):
        ps = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1, 1, 1])
        for t in model.visible:
            tri = terminal_triangles(t).reshape(-1, 3).astype(np.float32)
            if not len(tri):
                continue
            col = np.zeros((len(tri), 4), np.float32)
            col[:, 0] = 1.0 if t.label == lab else 0.0
            col[:, 3] = 1
            ps.add(pyrender.Mesh([pyrender.Primitive(positions=tri, color_0=col, mode=4)]))
        ps.add(pyrender.IntrinsicsCamera(cam.fx, cam.fy, cam.cx, cam.cy, znear=cam.znear,
                                         zfar=cam.zfar), pose=cam.pose)  # fmt: skip
        color, depth = r.render(ps, flags=pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SKIP_CULL_FACES)
        mask = color[..., 0] > 127
        covered |= depth > 0
        total += float(cost[k][mask].sum())
    total += float(cost[0][~covered].sum())
    return total


def speed(scene_path, n: int = 30) -> dict:
    import pyrender

    scene = load_scene(scene_path)
    obj = objective_for(scene)
    ps = scene.parameters
    theta = ps.values
    jitter = lambda i: ps.clip(theta * (1 + 0.002 * np.sin(i)))  # noqa: E731
    derive_ms = _per_call(lambda i: scene.grammar.derive(ps.as_dict(jitter(i))), n)
    model = obj.model(theta)
    tris_ms = _per_call(lambda i: model.triangles(obj.label_ids), n)
    lm = obj.label_map(theta)
    render_ms = (
        _per_call(lambda i: obj.renderer.render(obj.model(jitter(i)), scene.camera, obj.label_ids), n)
        - derive_ms
    )
    energy_ms = _per_call(lambda i: obj.energy_fn.total(lm), n)
    eval_ms = _per_call(lambda i: obj.energy(jitter(i)), n)
    r = pyrender.OffscreenRenderer(scene.camera.width, scene.camera.height)
    paper_ms = _per_call(lambda i: paper_way_energy(scene, jitter(i), lambda: r), max(3, n // 5))
    r.delete()
    return {"terminals": len(model.visible), "ms_per_derive": derive_ms, "ms_per_triangles": tris_ms,
            "ms_per_render": render_ms, "ms_per_energy": energy_ms, "ms_per_eval": eval_ms,
            "evals_per_s": 1e3 / eval_ms, "paper_way_ms_per_eval": paper_ms,
            "speedup_vs_paper_way": paper_ms / eval_ms}  # fmt: skip


def run(scenes, n: int = 30) -> dict:
    out = {"speed": {}, "machine": {"python": platform.python_version(), "cpu": platform.processor()
                                    or platform.machine(), "cores": __import__("os").cpu_count()}}  # fmt: skip
    for s in scenes:
        out["speed"][s.parent.name if s.name == "scene.toml" else s.name] = speed(s, n)
    return out


def table(doc: dict) -> str:
    cols = ["terminals", "ms_per_derive", "ms_per_render", "ms_per_energy", "ms_per_eval",
            "evals_per_s", "paper_way_ms_per_eval", "speedup_vs_paper_way"]  # fmt: skip
    lines = ["| scene | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in doc["speed"].items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.2f}" if isinstance(row[c], float) else str(row[c])
                                                 for c in cols) + " |")  # fmt: skip
    return "\n".join(lines)
