"""Terminal geometry as triangles: unit primitives in [0, 1]³, clipped by capped plane slices.

Boxes (the common case) are built for all terminals at once with numpy; curved pieces come from
a cached, clipped unit mesh per primitive kind.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence

import numpy as np
import trimesh

from .model import FIELDS, Model, ModelBatch, Terminal

SECTIONS = 32  # segments around curved primitives


def _centred(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.apply_translation([0.5, 0.5, 0.5])
    return mesh


@functools.cache
def unit_mesh(kind: str) -> trimesh.Trimesh:
    """The primitive ``kind`` filling the unit cube [0, 1]³ (y up), watertight."""
    rot_z_to_y = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
    if kind == "box":
        return _centred(trimesh.creation.box(extents=(1, 1, 1)))
    if kind == "cylinder":
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=SECTIONS)
        m.apply_transform(rot_z_to_y)
        return _centred(m)
    if kind == "cone":
        m = trimesh.creation.cone(radius=0.5, height=1.0, sections=SECTIONS)
        m.apply_transform(rot_z_to_y)  # base at y=0, apex at y=1
        m.apply_translation([0.5, 0.0, 0.5])
        return m
    if kind == "sphere":
        m = trimesh.creation.uv_sphere(radius=0.5, count=[SECTIONS // 2, SECTIONS])
        m.apply_transform(rot_z_to_y)
        return _centred(m)
    if kind == "hemisphere":
        m = trimesh.creation.uv_sphere(radius=0.5, count=[SECTIONS // 2, SECTIONS])
        m.apply_transform(rot_z_to_y)
        m = m.slice_plane([0, 0, 0], [0, 1, 0], cap=True)
        m.apply_scale([1, 2, 1])
        m.apply_translation([0.5, 0.0, 0.5])
        return m
    if kind == "halfcylinder":
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=SECTIONS)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        m = m.slice_plane([0, 0, 0], [0, 1, 0], cap=True)  # axis x, keep the upper half
        m.apply_scale([1, 2, 1])
        m.apply_translation([0.5, 0.0, 0.5])
        return m
    if kind == "wedge":
        v = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0.5], [1, 0, 0], [1, 0, 1], [1, 1, 0.5]], float)
        f = np.array([[0, 2, 1], [3, 4, 5], [0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4],
                      [0, 3, 5], [0, 5, 2]])  # fmt: skip
        m = trimesh.Trimesh(v, f, process=True)
        m.fix_normals()
        return m
    raise ValueError(f"unknown primitive {kind!r}")


def _box_tris() -> np.ndarray:
    m = unit_mesh("box")
    return m.vertices[m.faces]  # (12, 3, 3) in [0, 1]


_BOX = _box_tris()
_CORNERS, _CORNER_OF = np.unique(_BOX.reshape(-1, 3), axis=0, return_inverse=True)  # (8, 3); (36,) into them
_CORNER_OF = _CORNER_OF.reshape(12, 3)
_MESH_LOCK = threading.Lock()  # trimesh fills caches inside a shared mesh while it slices


@functools.lru_cache(maxsize=4096)
def _clipped_unit(kind: str, lo: tuple, hi: tuple) -> np.ndarray:
    """Triangles (n, 3, 3) of the unit primitive clipped to the box [lo, hi] (primitive coords),
    read-only: the cache hands the same array to every caller and thread."""
    with _MESH_LOCK:
        tris = _slice_unit(kind, lo, hi)
    tris.flags.writeable = False
    return tris


def _slice_unit(kind: str, lo: tuple, hi: tuple) -> np.ndarray:
    mesh = unit_mesh(kind)
    for axis in range(3):
        for bound, sign in ((lo[axis], 1.0), (hi[axis], -1.0)):
            if (sign > 0 and bound <= 1e-9) or (sign < 0 and bound >= 1 - 1e-9):
                continue
            normal = np.zeros(3)
            normal[axis] = sign
            origin = np.zeros(3)
            origin[axis] = bound
            mesh = mesh.slice_plane(origin, normal, cap=True)
            if len(mesh.faces) == 0:
                return np.zeros((0, 3, 3))
    return mesh.vertices[mesh.faces]


def terminal_triangles(t: Terminal) -> np.ndarray:
    """World-space triangles (n, 3, 3) of one terminal (empty if it has no volume)."""
    if t.is_empty:
        return np.zeros((0, 3, 3))
    span = t.prim_hi - t.prim_lo
    if t.is_box:
        lo = np.maximum(t.prim_lo, t.clip_lo)
        hi = np.minimum(t.prim_hi, t.clip_hi)
        u = lo + _BOX * (hi - lo)
    else:
        lo = np.clip((t.clip_lo - t.prim_lo) / span, 0, 1)
        hi = np.clip((t.clip_hi - t.prim_lo) / span, 0, 1)
        key = (tuple(np.round(lo, 6)), tuple(np.round(hi, 6)))
        u = t.prim_lo + _clipped_unit(t.primitive, *key) * span
    return t.to_world(u)


def model_triangles(model: Model, label_ids: dict[str, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All visible terminals' triangles, the renderer's fast path.

    Boxes (most terminals) go through one batched transform; other primitives are meshed one by one.

    Returns
    -------
    tris : (n, 3, 3) float32
        World-space triangle corners.
    ids : (n,) int32
        ``label_ids[label]`` per triangle (default: index in ``model.labels`` plus one; 0 for a
        label missing from ``label_ids``).
    """
    tris, ids, _ = indexed_triangles(model, label_ids)
    return tris, ids


def indexed_triangles(model: Model, label_ids: dict[str, int] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """:func:`model_triangles` and, per triangle, the index of its terminal in
    ``model.terminals`` (int32): what the exact gradient needs to know which terminal a pixel
    shows."""
    if label_ids is None:
        label_ids = {lab: i + 1 for i, lab in enumerate(model.labels)}
    return indexed_triangles_many([model], label_ids)[:3]


def indexed_triangles_many(models: Sequence[Model], label_ids: dict[str, int]
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:  # fmt: skip
    """:func:`indexed_triangles` of many models in one batched transform: the triangles of
    model 0, then model 1 …, and how many each has. A :class:`~workbench.model.ModelBatch`
    goes from its arrays, without building its models."""
    if isinstance(models, ModelBatch):
        return _batch_triangles(models, label_ids)
    index, vis, owner = [], [], []
    for m, model in enumerate(models):
        for k, t in enumerate(model.terminals):
            if not t.void:
                index.append(k), vis.append(t), owner.append(m)
    if not vis:
        return (*_EMPTY, [0] * len(models))
    O, A, S, plo, phi, clo, chi = (np.stack([getattr(t, f) for t in vis]) for f in FIELDS)
    *out, counts = _triangles(O, A, S, np.maximum(plo, clo), np.minimum(phi, chi), np.array([t.is_box for t in vis]),
                              np.array([label_ids.get(t.label, 0) for t in vis]), np.array(index), np.array(owner),
                              len(models), vis.__getitem__)  # fmt: skip
    return (*out, counts.tolist())


_EMPTY = np.zeros((0, 3, 3), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32)


def _batch_triangles(batch: ModelBatch, label_ids: dict[str, int]) -> tuple:
    """Every group's rows at once, each owned by its model's position: sorting by owner (as
    :func:`_triangles` does) puts the models back in order."""
    rows = []
    for j, (pos, g) in enumerate(batch.groups):
        k, n = len(g), len(g.statics)
        lane, term = np.repeat(np.arange(k), n), np.tile(np.arange(n), k)
        sel = ~np.tile([st[4] for st in g.statics], k).astype(bool)  # not void, and in the model
        if g.present is not None:
            sel &= g.present.reshape(-1)
        if not sel.any():
            continue
        lane, term = lane[sel], term[sel]
        # a terminal's place in its own model, which lacks the group's terminals absent from it
        index = term if g.present is None else (np.cumsum(g.present, axis=1) - 1)[lane, term]
        rows.append((*(g.arrays[f][lane, term] for f in FIELDS),
                     np.array([st[2] == "box" for st in g.statics], bool)[term],
                     np.array([label_ids.get(st[0], 0) for st in g.statics], int)[term], index, pos[lane],
                     np.full(len(lane), j), lane, term))  # fmt: skip
    if not rows:
        return (*_EMPTY, [0] * len(batch))
    O, A, S, plo, phi, clo, chi, box, lab, index, owner, group, lane, term = (np.concatenate(c) for c in zip(*rows))
    *out, counts = _triangles(O, A, S, np.maximum(plo, clo), np.minimum(phi, chi), box, lab, index, owner,
                              len(batch), lambda i: batch.groups[group[i]][1].terminal(lane[i], term[i]))  # fmt: skip
    return (*out, counts.tolist())


def _triangles(O, A, S, lo, hi, box, lab, index, owner, n_models: int, terminal) -> tuple:
    """The triangles of visible terminals given as stacked arrays (one row each, ``owner`` its
    model, ``index`` its place there); ``terminal(i)`` gives row i as a Terminal when it must be
    meshed alone (a curved primitive)."""
    keep = (hi - lo > 1e-12).all(1) & (S > 0).all(1)  # Terminal.is_empty, for all at once
    box = keep & box
    # a box's 8 corners, transformed once, then its 12 triangles picked from them
    at = np.cumsum(box) - 1  # row → its place among the boxes
    b = np.flatnonzero(box)
    u = lo[b, None] + _CORNERS[None] * (hi - lo)[b, None]  # (b, 8, 3)
    w = (O[b, None] + np.einsum("bvk,bkj->bvj", u * S[b, None], A[b])).astype(np.float32)[:, _CORNER_OF]
    # per model its boxes, then its other primitives (meshed one by one): the draw order, which
    # settles ties in depth, is the one a model rendered alone gets
    kept = np.flatnonzero(keep)
    kept = kept[np.lexsort((~box[kept], owner[kept]))]
    if box[kept].all():
        tris, n = w[at[kept]].reshape(-1, 3, 3), np.full(len(kept), 12)
    else:
        parts = [w[at[i]] if box[i] else terminal_triangles(terminal(i)).astype(np.float32) for i in kept]
        tris = np.concatenate(parts) if parts else np.zeros((0, 3, 3), np.float32)
        n = np.array([len(p) for p in parts], int)
    counts = np.bincount(owner[kept], weights=n, minlength=n_models).astype(int)
    return (tris, np.repeat(lab[kept], n).astype(np.int32),
            np.repeat(index[kept], n).astype(np.int32), counts)  # fmt: skip


def terminal_mesh(t: Terminal, color=None) -> trimesh.Trimesh:
    """A merged, watertight-where-possible trimesh of one terminal."""
    tri = terminal_triangles(t)
    mesh = trimesh.Trimesh(tri.reshape(-1, 3), np.arange(len(tri) * 3).reshape(-1, 3),
                           process=True)  # fmt: skip
    if color is not None:
        mesh.visual.face_colors = np.array([*(np.asarray(color) * 255), 255], np.uint8)
    return mesh


def to_scene(model: Model, colors: dict[str, tuple[float, float, float]] | None = None,
             *, include_void: bool = False) -> trimesh.Scene:  # fmt: skip
    """A trimesh Scene, one node per terminal named ``LABEL_i``, for GLB/OBJ export."""
    from .palette import label_colors

    colors = colors or label_colors(model.labels)
    scene = trimesh.Scene()
    for i, t in enumerate(model.terminals):
        if (t.void and not include_void) or t.is_empty:
            continue
        col = t.color or colors.get(t.label, (0.7, 0.7, 0.7))
        scene.add_geometry(terminal_mesh(t, col), node_name=f"{t.label}_{i}",
                           geom_name=f"{t.label}_{i}")  # fmt: skip
    return scene


def export(model: Model, path, *, include_void: bool = False) -> None:
    """Write the model as ``.glb``, ``.gltf``, ``.obj``, ``.ply`` or ``.stl`` (atomically)."""
    from pathlib import Path

    from .io import write_bytes_atomic

    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in {"glb", "gltf", "obj", "ply", "stl"}:
        raise ValueError(f"{path}: unsupported model format {path.suffix!r}: name it .glb, .gltf, .obj, .ply or .stl")
    scene = to_scene(model, include_void=include_void)
    if fmt in ("ply", "stl"):
        data = scene.to_mesh().export(file_type=fmt) if len(scene.geometry) else b""
    else:
        data = scene.export(file_type=fmt)
    write_bytes_atomic(path, data if isinstance(data, bytes) else data.encode())
