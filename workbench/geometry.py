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
    rows, where = [], []  # per group: its (K·n, …) arrays; per row: (group, lane, terminal)
    for j, (pos, g) in enumerate(batch.groups):
        vis = np.array([t for t, st in enumerate(g.statics) if not st[4]], dtype=np.intp)
        k, n = len(g), len(vis)
        if not n:
            continue
        arrays = [g.arrays[f][:, vis].reshape(k * n, *g.arrays[f].shape[2:]) for f in FIELDS]
        rows.append((*arrays, np.tile([g.statics[t][2] == "box" for t in vis], k),
                     np.tile([label_ids.get(g.statics[t][0], 0) for t in vis], k), np.tile(vis, k),
                     np.repeat(pos, n)))  # fmt: skip
        where.append((j, k, n, vis))
    if not rows:
        return (*_EMPTY, [0] * len(batch))
    starts = np.cumsum([0] + [k * n for _, k, n, _ in where])

    def terminal(i: int) -> Terminal:
        b = int(np.searchsorted(starts, i, side="right")) - 1
        j, _, n, vis = where[b]
        lane, t = divmod(i - int(starts[b]), n)
        return batch.groups[j][1].terminal(lane, vis[t])

    O, A, S, plo, phi, clo, chi, box, lab, index, owner = (np.concatenate(c) for c in zip(*rows))
    *out, counts = _triangles(O, A, S, np.maximum(plo, clo), np.minimum(phi, chi), box, lab, index, owner,
                              len(batch), terminal)  # fmt: skip
    return (*out, counts.tolist())


def _triangles(O, A, S, lo, hi, box, lab, index, owner, n_models: int, terminal) -> tuple:
    """The triangles of visible terminals given as stacked arrays (one row each, ``owner`` its
    model, ``index`` its place there); ``terminal(i)`` gives row i as a Terminal when it must be
    meshed alone (a curved primitive)."""
    keep = (hi - lo > 1e-12).all(1) & (S > 0).all(1)  # Terminal.is_empty, for all at once
    box = keep & box
    w = np.zeros((len(O), 12, 3, 3))
    if box.any():
        u = lo[box, None, None] + _BOX[None] * (hi - lo)[box, None, None]  # (b, 12, 3, 3)
        w[box] = O[box, None, None] + np.einsum("btvk,bkj->btvj", u * S[box, None, None], A[box])
    # per model its boxes, then its other primitives (meshed one by one): the draw order, which
    # settles ties in depth, is the one a model rendered alone gets
    kept = np.flatnonzero(keep)
    kept = kept[np.lexsort((~box[kept], owner[kept]))]
    if box[kept].all():
        tris, n = w[kept].reshape(-1, 3, 3), np.full(len(kept), 12)
    else:
        parts = [w[i] if box[i] else terminal_triangles(terminal(i)) for i in kept]
        tris, n = (np.concatenate(parts) if parts else np.zeros((0, 3, 3))), np.array([len(p) for p in parts], int)
    counts = np.bincount(owner[kept], weights=n, minlength=n_models).astype(int)
    return (tris.astype(np.float32), np.repeat(lab[kept], n).astype(np.int32),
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
        raise ValueError(f"unsupported model format {path.suffix!r}: use .glb, .obj, .ply or .stl")
    scene = to_scene(model, include_void=include_void)
    if fmt in ("ply", "stl"):
        data = scene.to_mesh().export(file_type=fmt) if len(scene.geometry) else b""
    else:
        data = scene.export(file_type=fmt)
    write_bytes_atomic(path, data if isinstance(data, bytes) else data.encode())
