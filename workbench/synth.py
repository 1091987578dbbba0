"""Synthetic scenes (paper IV): a shaded rendering of a truth model and simulated user labelling.

The painted likelihoods are deliberately inaccurate, as the paper's were: each label's region is
shifted, eroded or dilated, and splashed with blobs of wrong paint. They are written unblurred;
the scene's ``blur_sigma`` blurs them when the scene loads.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .camera import Camera
from .io import child, result_set, write_image_atomic, write_text_atomic
from .model import BACKGROUND, MAX_LABELS, Model
from .overlay import label_image
from .palette import label_colors
from .psml import Grammar, ParameterSet, PSMLError, format_properties
from .render.contexts import import_pyrender as _import_pyrender
from .render.contexts import offscreen
from .scene import VIEW_NAME_RULE, is_view_name


@dataclass(frozen=True)
class Noise:
    """Simulated painting errors (pixels are at the camera's resolution)."""

    shift: float = 3.0  # max |dx|, |dy| of each label's painted region
    morph: int = 3  # max erosion/dilation radius
    blobs: int = 4  # wrong-paint blobs per label
    blob_radius: float = 10.0


def shaded_image(model: Model, camera: Camera, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 rendering: label colours, a sun and a fill light, texture noise."""
    pyrender = _import_pyrender()
    import trimesh

    from .geometry import terminal_mesh

    colors = label_colors(model.labels)
    scene = pyrender.Scene(bg_color=[0.62, 0.74, 0.86, 1.0], ambient_light=[0.25, 0.25, 0.25])
    for t in model.visible:
        if t.is_empty:
            continue
        mesh = terminal_mesh(t)
        c = np.clip(np.asarray(t.color or colors[t.label]) * 0.8 + 0.1, 0, 1)
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*c, 1.0], metallicFactor=0.0,
                                                 roughnessFactor=0.9)  # fmt: skip
        scene.add(pyrender.Mesh.from_trimesh(mesh, material=mat, smooth=False))
    cam = pyrender.IntrinsicsCamera(camera.fx, camera.fy, camera.cx, camera.cy,
                                    znear=camera.znear, zfar=camera.zfar)  # fmt: skip
    scene.add(cam, pose=camera.pose)
    sun = trimesh.transformations.rotation_matrix(np.radians(-50), [1, 0.3, 0])
    scene.add(pyrender.DirectionalLight(intensity=3.5), pose=sun)
    scene.add(pyrender.DirectionalLight(intensity=1.2), pose=camera.pose)
    with offscreen(camera.width, camera.height) as r:
        color, _ = r.render(scene)
    img = color.astype(np.float32)
    grain = ndimage.gaussian_filter(rng.normal(0, 1, img.shape[:2]), 1.2)[..., None] * 18
    img = img + grain + rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def paint(truth: np.ndarray, n_labels: int, noise: Noise, rng: np.random.Generator) -> np.ndarray:
    """Simulated user painting: (L, H, W) uint8 images, 255 where the user painted label k."""
    H, W = truth.shape
    yy, xx = np.mgrid[0:H, 0:W]
    out = np.zeros((n_labels, H, W), np.uint8)
    for k in range(n_labels):
        m = truth == k
        dx, dy = rng.uniform(-noise.shift, noise.shift, 2)
        m = ndimage.shift(m.astype(np.uint8), (dy, dx), order=0, mode="nearest").astype(bool)
        r = int(rng.integers(-noise.morph, noise.morph + 1))
        if r:
            st = ndimage.generate_binary_structure(2, 1)
            op = ndimage.binary_dilation if r > 0 else ndimage.binary_erosion
            m = op(m, st, iterations=abs(r))
        for _ in range(noise.blobs):
            cy, cx = rng.uniform(0, H), rng.uniform(0, W)
            rad = min(rng.uniform(0.4, 1.0) * noise.blob_radius, float(H + W))  # larger covers all the same
            blob = (yy - cy) ** 2 + (xx - cx) ** 2 < rad**2
            m = (m | blob) if rng.random() < 0.5 else (m & ~blob)
        out[k] = m * 255
    return out


def camera_toml(camera_table: dict) -> str:
    """The ``[camera]`` table as TOML: keys and strings quoted where they must be (a camera file's
    extra ``note = "…"`` comes back as that string, not as TOML of its own)."""
    import json

    def key(k: str) -> str:
        return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)

    def value(k: str, v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, str):
            # JSON's escapes are TOML's basic-string ones, but TOML forbids DEL too
            return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"
        raise PSMLError(f"[camera] {k} = {v!r}: not a number, string or list of numbers", file="<synth>")

    lines = ["[camera]"]
    for k, v in camera_table.items():
        lines.append(f"{key(str(k))} = {value(str(k), v)}")
    return "\n".join(lines) + "\n"


def synthesize(grammar_path: str | os.PathLike, truth: dict[str, float], camera_table,
               out: str | os.PathLike, *, init: dict[str, float] | None = None,
               blur_sigma: float = 3.0, noise: Noise = Noise(), seed: int = 0,
               grammar_properties=None) -> Path:  # fmt: skip
    """Write a scene folder (scene.toml, input.png, likelihood/, truth.*, init.properties).

    ``camera_table`` is a ``[camera]`` table, or a list of (view name, table) for a multi-view
    scene: each view's image, truth labels and likelihoods go to ``out/NAME/``."""
    from .camera import camera_from_dict
    from .render.pyrender_backend import PyrenderLabelRenderer

    final = Path(out)
    rng = np.random.default_rng(seed)
    g = Grammar.from_file(grammar_path, grammar_properties)
    ps: ParameterSet = g.parameters
    views = [("", camera_table)] if isinstance(camera_table, dict) else list(camera_table)
    names = [n.lower() for n, _ in views]
    if len(views) > 1 and (len(set(names)) < len(names) or "" in names):
        raise PSMLError(f"views need different, non-empty names; got {', '.join(map(repr, names))}", file="<synth>")
    if len(views) > 1 and (bad := next((n for n, _ in views if not is_view_name(n)), None)) is not None:
        raise PSMLError(f"the view's name {bad!r} is not one a scene takes ({VIEW_NAME_RULE})", file="<synth>")
    cameras = [camera_from_dict(t, str(final / "scene.toml")) for _, t in views]
    shortest = min(min(c.width, c.height) for c in cameras)
    if not 0 <= blur_sigma <= shortest / 4:  # what load_scene will accept
        raise PSMLError(f"blur_sigma {blur_sigma:g} is outside [0, {shortest / 4:g}] "
                        "(a quarter of the image's shorter side)", file="<synth>")  # fmt: skip
    model = g.derive(truth)
    labels = (BACKGROUND, *model.labels)
    if len(labels) > MAX_LABELS + 1:  # label maps are 8-bit, 255 unlabelled: load_scene would refuse it
        raise PSMLError(f"the truth's model has {len(labels) - 1} labels besides background; a scene holds at most "
                        f"{MAX_LABELS}", file=str(grammar_path), hint="merge labels in the grammar")  # fmt: skip
    ids = {lab: k for k, lab in enumerate(labels)}
    renderer = PyrenderLabelRenderer()
    truth_maps = [renderer.render(model, c, ids) for c in cameras]
    renderer.close()
    with result_set(final) as out:
        for (name, _), camera, truth_map in zip(views, cameras, truth_maps):
            d = child(out, name) if name else out
            write_image_atomic(d / "input.png", shaded_image(model, camera, rng))
            write_image_atomic(d / "truth_labels.png", label_image(truth_map, labels))
            for k, img in enumerate(paint(truth_map, len(labels), noise, rng)):
                write_image_atomic(child(d, "likelihood", f"{labels[k]}.png"), img)
        write_text_atomic(out / "truth.properties",
                          format_properties(ps.with_values(truth), "truth θg"))  # fmt: skip
        if init is None:
            u = ps.to_unit(ps.with_values(truth).values)
            init_v = ps.from_unit(np.clip(u + rng.uniform(-0.2, 0.2, len(u)), 0.02, 0.98))
            init = ps.as_dict(np.where(ps.free, init_v, ps.values))
        write_text_atomic(out / "init.properties", format_properties(ps.with_values(init), "θ0"))
        write_text_atomic(out / "scene.toml", _scene_toml(grammar_path, final, labels, views, blur_sigma, seed))
    return final / "scene.toml"


def _scene_toml(grammar_path, final: Path, labels, views: list[tuple[str, dict]], blur_sigma: float, seed: int) -> str:
    rel = os.path.relpath(Path(grammar_path).resolve(), final.resolve())
    head = f'''# synthetic scene made by `workbench synth` (seed {seed})
grammar = "{rel}"
properties = "init.properties"
blur_sigma = {blur_sigma}
'''
    truth = '''
[truth]
properties = "truth.properties"
'''
    if len(views) == 1:
        lik = "\n".join(f'{lab} = "likelihood/{lab}.png"' for lab in labels)
        return (f'{head}image = "input.png"\n\n{camera_toml(views[0][1])}\n[likelihoods]\n{lik}\n{truth}'
                'labels = "truth_labels.png"\n')  # fmt: skip
    parts = [head]
    for name, table in views:
        lik = "\n".join(f'{lab} = "{name}/likelihood/{lab}.png"' for lab in labels)
        cam = camera_toml(table).replace("[camera]", "[views.camera]", 1)
        parts.append(f'\n[[views]]\nname = "{name}"\nimage = "{name}/input.png"\n{cam}'
                     f'[views.likelihoods]\n{lik}\n[views.truth]\nlabels = "{name}/truth_labels.png"\n')  # fmt: skip
    return "".join(parts) + truth
