"""The Model: labelled terminal volumes, as data (no meshes until somebody asks).

A terminal's geometry lives in its scope's normalised coordinates u ∈ [0, 1]³: a primitive of
kind ``primitive`` filling the box [prim_lo, prim_hi], clipped to [clip_lo, clip_hi] by the
splits that cut it. World position of u: ``origin + (u * size) @ axes`` (axes are rows).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

PRIMITIVES = ("box", "cylinder", "sphere", "hemisphere", "halfcylinder", "wedge", "cone")
BACKGROUND = "background"
# Upper bounds on the render triangles of one terminal (a clipped curved piece gains cap
# triangles): what the derivation's triangle budget counts. A test checks them against geometry.
TRIANGLE_BOUND = {"box": 12, "wedge": 256, "cone": 1024, "cylinder": 1024, "halfcylinder": 2048,
                  "hemisphere": 4096, "sphere": 4096}  # fmt: skip
_LABEL = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")
MAX_LABELS = 254  # besides background: label maps are 8-bit and 255 means unlabelled


def label_error(name: object) -> str | None:
    """Why ``name`` cannot be a label, or None. Labels become file names (``masks/LABEL.png``),
    so they are identifiers: ``[A-Za-z_][A-Za-z0-9_.-]*`` without ``..``."""
    if not isinstance(name, str) or not _LABEL.fullmatch(name) or ".." in name:
        return (f"label {name!r} is not an identifier: use letters, digits, '_', '.' and '-', "
                "starting with a letter or '_' (no '..')")  # fmt: skip
    if len(name) > 64:
        return f"label {name[:20]!r}… is longer than 64 characters"
    return None


@dataclass(frozen=True, eq=False)
class Terminal:
    """One terminal shape of a derivation.

    Attributes
    ----------
    label : str
        Segmentation label, lower case.
    origin : (3,) float
        World position of the scope's origin corner.
    axes : (3, 3) float
        Rows are the scope's unit x, y, z axes in world space.
    size : (3,) float
        Scope size along its own axes.
    prim_lo, prim_hi, clip_lo, clip_hi : (3,) float
        Primitive box and clip box in normalised scope coordinates.
    """

    label: str
    symbol: str
    primitive: str
    origin: np.ndarray
    axes: np.ndarray
    size: np.ndarray
    prim_lo: np.ndarray
    prim_hi: np.ndarray
    clip_lo: np.ndarray
    clip_hi: np.ndarray
    color: tuple[float, float, float] | None = None
    void: bool = False
    pos: tuple[int, int] = (0, 0)  # the rule (line, column) that made it

    @property
    def is_box(self) -> bool:
        return self.primitive == "box"

    @property
    def is_empty(self) -> bool:
        lo = np.maximum(self.prim_lo, self.clip_lo)
        hi = np.minimum(self.prim_hi, self.clip_hi)
        return bool(np.any(hi - lo <= 1e-12) or np.any(self.size <= 0))

    @property
    def clipped(self) -> bool:
        return bool(np.any(self.clip_lo > self.prim_lo + 1e-9) or np.any(self.clip_hi < self.prim_hi - 1e-9))

    def to_world(self, u: np.ndarray) -> np.ndarray:
        """Normalised scope coordinates (..., 3) → world (..., 3)."""
        return self.origin + (np.asarray(u) * self.size) @ self.axes

    def as_dict(self) -> dict:
        return {
            "label": self.label,
            "symbol": self.symbol,
            "primitive": self.primitive,
            "origin": [float(v) for v in self.origin],
            "axes": [[float(v) for v in row] for row in self.axes],
            "size": [float(v) for v in self.size],
        }


@dataclass(frozen=True, eq=False)
class Model:
    """Every terminal of one derivation, void ones included (the viewer can show them)."""

    terminals: tuple[Terminal, ...]
    parameters: dict[str, float] = field(default_factory=dict)

    @property
    def visible(self) -> tuple[Terminal, ...]:
        return tuple(t for t in self.terminals if not t.void)

    @property
    def labels(self) -> tuple[str, ...]:
        """Labels of the visible terminals in order of first appearance."""
        return tuple(dict.fromkeys(t.label for t in self.terminals if not t.void))

    def bounds(self) -> np.ndarray:
        """(2, 3) world-space box around every visible terminal's scope (zeros if none)."""
        vis = self.visible
        if not vis:
            return np.zeros((2, 3))
        corners = np.concatenate([t.to_world(_UNIT_CORNERS) for t in vis])
        return np.stack([corners.min(0), corners.max(0)])

    @functools.cached_property
    def fingerprint(self) -> bytes:
        """Bytes that change whenever the visible geometry or labels change."""
        parts = [
            np.concatenate([t.origin, t.axes.ravel(), t.size, t.prim_lo, t.prim_hi,
                            t.clip_lo, t.clip_hi]).tobytes() + t.label.encode() + t.primitive.encode()
            for t in self.visible
        ]  # fmt: skip
        return b"|".join(parts)


_UNIT_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)


FIELDS = ("origin", "axes", "size", "prim_lo", "prim_hi", "clip_lo", "clip_hi")  # a terminal's arrays


def terminal_arrays(terminals: Sequence[Terminal]) -> dict[str, np.ndarray]:
    """The terminals' :data:`FIELDS` stacked: (T, 3) each, (T, 3, 3) for ``axes``."""
    shapes = {f: (3, 3) if f == "axes" else (3,) for f in FIELDS}
    return {f: np.stack([getattr(t, f) for t in terminals]) if terminals else np.zeros((0, *shapes[f]))
            for f in FIELDS}  # fmt: skip


class ModelGroup:
    """K models of one terminal structure (labels, primitives, order) as stacked arrays: what a
    batched derivation makes, kept as arrays so a batch reaches the renderer without K × T
    :class:`Terminal` objects. Read-only.

    ``statics``: per terminal (label, symbol, primitive, color, void, pos); ``arrays``: per name
    in :data:`FIELDS`, (K, T, 3) or, for ``axes``, (K, T, 3, 3); ``params``: per model;
    ``present`` (K, T) bool: which terminals each model has (None: all of them).
    """

    def __init__(self, statics: tuple[tuple, ...], arrays: dict[str, np.ndarray],
                 params: tuple[dict[str, float], ...], present: np.ndarray | None = None) -> None:  # fmt: skip
        for a in (*arrays.values(), *(() if present is None else (present,))):
            a.flags.writeable = False
        self.statics, self.arrays, self.params, self.present = statics, arrays, params, present

    @classmethod
    def of(cls, model: Model) -> ModelGroup:
        """One model as a group of one."""
        ts = model.terminals
        statics = tuple((t.label, t.symbol, t.primitive, t.color, t.void, t.pos) for t in ts)
        arrays = {f: a[None] for f, a in terminal_arrays(ts).items()}
        return cls(statics, arrays, (dict(model.parameters),))

    def __len__(self) -> int:
        return len(self.params)

    def terminal(self, k: int, t: int) -> Terminal:
        label, symbol, primitive, color, void, pos = self.statics[t]
        return Terminal(label=label, symbol=symbol, primitive=primitive, color=color, void=void, pos=pos,
                        **{f: self.arrays[f][k, t] for f in FIELDS})  # fmt: skip

    def model(self, k: int) -> Model:
        ts = range(len(self.statics)) if self.present is None else np.flatnonzero(self.present[k])
        return Model(tuple(self.terminal(k, int(t)) for t in ts), dict(self.params[k]))


class ModelBatch(Sequence[Model]):
    """Models 0 … K−1 stored as groups (:class:`ModelGroup`); ``groups`` pairs each group with
    the positions its models take. Indexing builds the :class:`Model` (a new object each time)."""

    def __init__(self, groups: Sequence[tuple[np.ndarray, ModelGroup]]) -> None:
        self.groups = tuple((np.asarray(pos, dtype=np.intp), g) for pos, g in groups)
        n = sum(len(pos) for pos, _ in self.groups)
        self._where = np.full((n, 2), -1, np.intp)  # model → (group, lane)
        for j, (pos, _) in enumerate(self.groups):
            self._where[pos] = np.stack([np.full(len(pos), j), np.arange(len(pos))], axis=1)
        if (self._where < 0).any():
            raise ValueError("the groups must cover positions 0 … K−1 once each")

    def __len__(self) -> int:
        return len(self._where)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        j, lane = self._where[i]
        return self.groups[j][1].model(int(lane))

    def arrays(self, i: int) -> tuple[tuple, dict[str, np.ndarray]]:
        """Model i's :func:`terminal_arrays` without building the model, and a key: two models
        with equal keys have the same terminals in the same order (labels, primitives, voids);
        unequal keys may still (two groups can end alike)."""
        j, lane = (int(x) for x in self._where[i])
        g = self.groups[j][1]
        if g.present is None:
            return (j, None), {f: g.arrays[f][lane] for f in FIELDS}
        keep = g.present[lane]
        return (j, keep.tobytes()), {f: g.arrays[f][lane, keep] for f in FIELDS}

    def distinct(self, extra: Sequence[bytes] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(first, twin): the positions of the first model of each distinct geometry (one group's
        terminals, present and equal bit for bit, and equal ``extra[i]``, e.g. the view) and, per
        position, the index into ``first`` of the model it equals. A sweep over a repeat count
        or a compass move of one makes many such twins: the count is rounded, the θ differ."""
        key_of: dict[tuple, int] = {}
        first: list[int] = []
        twin = np.empty(len(self), np.intp)
        for j, (pos, g) in enumerate(self.groups):
            rows = [np.ascontiguousarray(g.arrays[f]).reshape(len(pos), -1) for f in FIELDS]
            if g.present is not None:
                rows.append(g.present.reshape(len(pos), -1).astype(np.float64))
            flat = np.concatenate(rows, axis=1)
            for lane, i in enumerate(pos):
                key = (j, flat[lane].tobytes(), None if extra is None else extra[i])
                k = key_of.setdefault(key, len(first))
                if k == len(first):
                    first.append(int(i))
                twin[i] = k
        return np.array(first, np.intp), twin

    def take(self, positions: Sequence[int]) -> ModelBatch:
        """The models at ``positions``, in that order, as a batch (their groups' lanes, no copies
        of models)."""
        where = self._where[np.asarray(positions, np.intp)]
        groups = []
        for j in dict.fromkeys(where[:, 0].tolist()):
            at = np.flatnonzero(where[:, 0] == j)
            lanes = where[at, 1]
            g = self.groups[j][1]
            groups.append((at, ModelGroup(g.statics, {f: a[lanes] for f, a in g.arrays.items()},
                                          tuple(g.params[k] for k in lanes),
                                          None if g.present is None else g.present[lanes])))  # fmt: skip
        return ModelBatch(groups)
