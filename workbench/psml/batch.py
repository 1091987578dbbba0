"""Many derivations in one pass: every number a vector of K lanes (one per θ).

A :class:`_BatchRun` walks the grammar once for all K θ. Every decision the interpreter takes on
a number (a condition, a repeat count, a split piece that vanishes) goes through a hook that asks
whether the lanes holding the current shape agree. When they do not, that shape forks: it is
expanded again once per side, each copy present in its lanes only (:meth:`_BatchRun._expand`),
as a SIMD machine runs both sides of a branch under a mask. A piece that vanishes in some lanes
only is kept, absent there. Each terminal and each parameter read remembers its lanes, so lane k
gets exactly its own derivation's terminals, in its order, and the parameters it read. A shape
left in one lane only is handed, with its whole subtree, to a plain derivation of that lane
(:meth:`_BatchRun._solo`): a one-lane walk pays numpy's per-call cost for nothing.

A decision before the first shape (a field) stops the run with :class:`_Split`, and
:func:`derive_models` walks the two halves separately. A run that meets an error (in any lane,
present or not) falls back to deriving each lane alone, so the error is the one that lane's own
derivation raises.

Lanes are bit-for-bit the derivations :meth:`Interpreter.derive` gives (tested on every grammar):
the geometry is computed elementwise in the same order for one lane or many, and functions of
``math`` are applied per lane, as the scalar run applies them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from ..model import FIELDS, ModelBatch, ModelGroup, Terminal
from . import ast
from .errors import PSMLError
from .expr import _MATH, _MATH_ARITY, Size, _Frame, _kind
from .interp import THIN, Derivation, Interpreter, _Run


class _Alone(Exception):
    """Something the batch does not do lane by lane (a lane inside a list printed into a string):
    derive these lanes one by one."""


class _Split(Exception):
    """The lanes disagree on a decision; ``mask`` marks the ones that went the first lane's way."""

    def __init__(self, mask: np.ndarray) -> None:
        self.mask = mask


def _lanes(v) -> bool:
    return isinstance(v, np.ndarray) and v.ndim >= 1


def _has_lanes(v) -> bool:
    if isinstance(v, list):
        return any(_has_lanes(x) for x in v)
    return _lanes(v.value if isinstance(v, Size) else v)


def _lane_kind(v) -> str:
    if isinstance(v, (bool, np.bool_)) or (_lanes(v) and v.dtype == bool):
        return "bool"
    if _lanes(v) or (isinstance(v, (int, float)) and not isinstance(v, bool)):
        return "number"
    return "other"


class _BatchRun(_Run):
    """One walk for K lanes. A decision the lanes that hold the current shape disagree on forks
    that shape (:meth:`_expand`): it is expanded again for each side, each copy present in its
    lanes only, so one walk covers every structure; a piece that vanishes in some lanes only is
    kept, absent there. Terminals and parameter reads carry the lanes they belong to."""

    def __init__(self, interp: Interpreter, values: dict[str, np.ndarray], k: int, overlay) -> None:
        super().__init__(interp, values, overlay, None)
        self.k = k
        self._present: np.ndarray | None = None  # the lanes of the shape being expanded (None: all)
        self._term_lanes: list[np.ndarray | None] = []  # per terminal made, its lanes
        self._readers: dict[str, np.ndarray | None] = {}  # per parameter, the lanes that read it
        self._shape_free = frozenset()  # no memo (_Run._arg): a read records the reading lanes

    def _expand(self, item, stack, terminals, trace, applied, unruled) -> None:
        shape = item[0]
        if shape.present is not None and np.count_nonzero(shape.present) == 1:
            return self._solo(item, int(np.argmax(shape.present)), terminals, trace, applied, unruled)
        self._present = shape.present
        marks = len(stack), len(terminals), len(trace)
        try:
            super()._expand(item, stack, terminals, trace, applied, unruled)
        except _Split as split:  # undo what this shape began, then expand it once per side
            del stack[marks[0]:], terminals[marks[1]:], self._term_lanes[marks[1]:], trace[marks[2]:]
            lanes = np.ones(self.k, bool) if shape.present is None else shape.present
            for side in (lanes & ~split.mask, lanes & split.mask):  # popped in reverse: the first side first
                s = shape.copy()
                s.present = side
                stack.append((s, *item[1:]))

    def _solo(self, item, lane: int, terminals, trace, applied, unruled) -> None:
        """A shape present in one lane only: its whole subtree derived by a plain (scalar) run of
        that lane, whose terminals join the walk's, in the order the walk would make them.
        Numpy's per-call cost makes a one-lane walk slower than one derivation: a batch of far
        apart θ (a CMA-ES generation) forks down to single lanes, and pays that on each."""
        solo = _Run(self.interp, {n: _at(v, lane) for n, v in self._values.items()}, self._overlay, None)
        solo._steps, solo._next_check, solo._shapes, solo._triangles, solo._pos = (
            self._steps, self._next_check, self._shapes, self._triangles, self._pos)  # fmt: skip
        solo._labels_ok, solo._warn, solo._warned = self._labels_ok, self._warn, self._warned
        solo._globals = self._globals  # fields: read before any parameter, so never laned
        solo._deadline = self._deadline
        # what the lane has read keeps the value it first read (a later useattributes file may
        # hold the same key with another value: a derivation reads each parameter once)
        solo._params = {n: use for n, use in self._params.items() if (r := self._readers.get(n)) is None or r[lane]}
        shape, frame, depth, parent = item
        s = shape.copy()
        s.present = None
        for f, base in _GEOMETRY:
            v = getattr(s, f)
            if v.ndim > base:
                setattr(s, f, v[lane])
        own = _Frame(frame.method, {n: _at(v, lane) for n, v in frame.vars.items()})
        own.rules = frame.rules  # filled when the method was entered, read-only since
        stack, mark, only = [(s, own, depth, parent)], len(terminals), np.arange(self.k) == lane
        while stack:
            solo._expand(stack.pop(), stack, terminals, trace, applied, unruled)
        self._term_lanes += [only] * (len(terminals) - mark)
        for name, use in solo._params.items():
            self._params.setdefault(name, use)
            was = self._readers.get(name, False)
            if was is not None:
                self._readers[name] = only if was is False else was | only
        self._steps, self._next_check, self._shapes, self._triangles, self._pos = (
            solo._steps, solo._next_check, solo._shapes, solo._triangles, solo._pos)  # fmt: skip

    def _terminal(self, shape, symbol: str, pos: ast.Pos) -> Terminal:
        t = super()._terminal(shape, symbol, pos)
        self._term_lanes.append(shape.present)
        return t

    def _param(self, name: str, pos: ast.Pos, shape):
        v = super()._param(name, pos, shape)
        prefix = shape.attrs[1]
        full = f"{prefix}.{name}" if prefix else name
        lanes = shape.present
        if full not in self._readers:
            self._readers[full] = lanes
        elif self._readers[full] is not None:
            self._readers[full] = None if lanes is None else self._readers[full] | lanes
        return v

    # -- decisions the lanes of the shape must share -----------------------------------------------
    def _shared(self, v: np.ndarray):
        """The value every present lane of ``v`` (K,) holds, or a :class:`_Split` whose mask marks
        the lanes with the first present lane's value (and the absent ones)."""
        p = self._present
        if p is None or v.shape != p.shape:
            first = v.flat[0]
            same = v == first
        else:
            first = v[int(np.argmax(p))]
            same = (v == first) | ~p
        if not same.all():
            raise _Split(same)
        return first

    def _flag(self, cond) -> bool:
        if not _lanes(cond):
            return bool(cond)
        return bool(self._shared(cond))

    def _piece_end(self, start, size, L):
        end = np.minimum(start + size, L)
        gone = (size <= 0) | (start >= L - THIN) | (end - start <= THIN)
        if not _lanes(gone):
            return end, bool(gone)
        p = self._present
        live = gone if p is None or gone.shape != p.shape else gone[p]
        if live.all() or not live.any():
            return end, bool(live.flat[0])
        return end, gone  # kept, absent in the lanes it vanishes in

    def _slabs(self, s, k: int, bounds: list) -> list:
        if not bounds:
            return []
        laned = s.size.ndim > 1 or any(_lanes(b) for pair in bounds for b in pair)
        shape = (len(bounds), *((self.k,) if laned else ()), 3)  # lanes on axis 1 once one differs
        lo, hi = np.zeros(shape), np.empty(shape)
        hi[...] = s.size
        for i, (start, end) in enumerate(bounds):
            lo[i, ..., k], hi[i, ..., k] = start, end
        return self._pieces(s, lo, hi)

    def _count(self, x) -> int:
        n = np.floor(x)
        return int(self._shared(n) if _lanes(n) else n)

    def _uniform(self, v):
        """One value for all lanes (a colour, a number inside a string), or a split."""
        if isinstance(v, (list, Size)) and _has_lanes(v):
            raise _Alone
        if not _lanes(v):
            return v
        first = self._shared(v)
        return bool(first) if v.dtype == bool else float(first)

    def _one(self, v, pos: ast.Pos) -> float:
        return self._uniform(v)

    def _coord(self, v: np.ndarray, i: int):
        x = v[..., i]
        return float(x) if x.ndim == 0 else x

    def _real(self, v):
        return v if _lanes(v) else float(v)

    def _vector(self, values: list) -> np.ndarray:
        if not any(_lanes(v) for v in values):
            return np.array(values)
        return np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in values)), axis=-1)

    # -- numbers ----------------------------------------------------------------------------------
    def _num(self, v, what: str, pos: ast.Pos):
        if _lanes(v):
            if v.dtype.kind != "f":
                self._raise(f"{what} must be a number, got {_kind(bool(v.flat[0]))}", pos)
            if not np.isfinite(v).all():
                self._raise(f"{what} is not finite", pos)
            return v
        return super()._num(v, what, pos)

    def _truth(self, expr: ast.Expr, frame, shape) -> bool:
        v = self._eval(expr, frame, shape)
        if _lanes(v) and v.dtype == bool:
            return self._flag(v)
        if isinstance(v, np.bool_):
            return bool(v)
        if not isinstance(v, bool):
            self._raise(f"condition must be true or false, got {_kind(v)}", expr.pos)
        return v

    def _call_with(self, e: ast.Call, low: str, args: list):
        lo, hi = _MATH_ARITY.get(low, (1, 1))
        if low not in _MATH or not any(_lanes(a) for a in args) or not lo <= len(args) <= hi:
            return super()._call_with(e, low, args)  # its own checks and messages
        nums = [self._num(a, f"{e.name}() argument", e.pos) for a in args]
        cols = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in nums))
        if low in _EXACT:  # numpy gives these bit for bit what ``math`` and ``min``/``max`` give
            return _EXACT[low](cols)
        fn = _MATH[low]
        try:  # per lane, with the very function one derivation uses
            out = np.array([float(fn(*(float(c[i]) for c in cols))) for i in range(self.k)])
        except (ValueError, OverflowError, ZeroDivisionError, TypeError) as err:
            self._raise(f"{e.name}: {err}", e.pos)
        if not np.isfinite(out).all():
            self._raise(f"{e.name}() is not finite", e.pos)
        return out

    def _arith(self, op: str, a, b, pos: ast.Pos):
        if not (_has_lanes(a) or _has_lanes(b)):
            return super()._arith(op, a, b, pos)
        if op == "+" and (isinstance(a, str) or isinstance(b, str)):
            return super()._arith(op, self._uniform(a) if not isinstance(a, str) else a,
                                  self._uniform(b) if not isinstance(b, str) else b, pos)  # fmt: skip
        if op in ("==", "!="):
            kinds = {_lane_kind(a), _lane_kind(b)}
            if len(kinds) > 1 or kinds & {"other"}:  # the scalar rule: like with like, numbers or booleans
                self._raise(f"cannot compare {_kind(self._uniform(a))} with {_kind(self._uniform(b))}", pos)
            return (a == b) if op == "==" else (a != b)
        a = self._num(a, f"left operand of {op}", pos)
        b = self._num(b, f"right operand of {op}", pos)
        if op in ("/", "%") and np.any(np.asarray(b) == 0):
            self._raise(f"division by zero in {op}", pos)
        with np.errstate(all="ignore"):
            r = np.fmod(a, b) if op == "%" else _OPS[op](a, b)
        if r.dtype.kind == "f" and not np.isfinite(r).all():
            self._raise(f"result of {op} is not finite", pos)
        return r

    # -- the K models -----------------------------------------------------------------------------
    def _finish(self, terminals: list[Terminal], trace: list, applied: dict) -> ModelGroup:
        """The walk's terminals (fields shared, or one row per lane, each with the lanes it is
        in) as one :class:`~workbench.model.ModelGroup`."""
        k, ts = self.k, terminals
        statics = tuple((t.label, t.symbol, t.primitive, t.color, t.void, t.pos) for t in ts)
        arrays = {}
        for f in FIELDS:
            shape = (3, 3) if f == "axes" else (3,)
            a = np.empty((k, len(ts), *shape))
            values = [getattr(t, f) for t in ts]
            laned = np.array([v.ndim > len(shape) for v in values], dtype=bool)
            if laned.any():  # (K, …) per lane
                a[:, laned] = np.stack([v for v, lane in zip(values, laned) if lane], axis=1)
            if not laned.all():  # one value for all lanes
                a[:, ~laned] = np.stack([v for v, lane in zip(values, laned) if not lane])
            arrays[f] = a
        present = np.ones((k, len(ts)), bool)
        for t, lanes in enumerate(self._term_lanes):
            if lanes is not None:
                present[:, t] = lanes
        return ModelGroup(statics, arrays, self._lane_params(), None if present.all() else present)

    def _lane_params(self) -> tuple[dict[str, float], ...]:
        """Per lane, the parameters its own derivation reads, with the values it reads."""
        k = self.k
        cols = {name: [use.value] * k if name not in self._values else
                np.broadcast_to(self._values[name], (k,)).tolist() for name, use in self._params.items()}  # fmt: skip
        readers = [(name, self._readers.get(name)) for name in self._params]
        return tuple({name: cols[name][i] for name, lanes in readers if lanes is None or lanes[i]} for i in range(k))


# a shape's geometry fields and the number of axes each has without lanes
_GEOMETRY = (("origin", 1), ("axes", 2), ("size", 1), ("plo", 1), ("phi", 1), ("clo", 1), ("chi", 1))


def _at(v, lane: int):
    """Lane ``lane`` of a value, as a plain derivation holds it (a float, a bool, …)."""
    if isinstance(v, (np.ndarray, np.generic)):
        return (v[lane] if np.ndim(v) else v).item()
    if isinstance(v, list):
        return [_at(x, lane) for x in v]
    if isinstance(v, Size):
        return Size(v.kind, _at(v.value, lane))
    return v


def _fold(better):
    """Python's ``min``/``max`` over lanes: the first argument, replaced by each later one that
    is strictly ``better`` (so ties and ±0 come out as ``min``/``max`` give them)."""

    def f(cols):
        cur = cols[0]
        for x in cols[1:]:
            cur = np.where(better(x, cur), x, cur)
        return np.array(cur, dtype=np.float64)

    return f


# exact in IEEE arithmetic, so the same bits per lane as one derivation's ``math`` call; + 0.0
# turns numpy's −0.0 (floor(−0.0), ceil(−0.5)) into the +0.0 that float(math.floor(…)) gives
_EXACT = {
    "math.min": _fold(np.less), "math.max": _fold(np.greater), "math.abs": lambda c: np.abs(c[0]),
    "math.floor": lambda c: np.floor(c[0]) + 0.0, "math.ceil": lambda c: np.ceil(c[0]) + 0.0,
    "math.round": lambda c: np.floor(c[0] + 0.5) + 0.0,
}  # fmt: skip

_OPS = {
    "+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide,
    "<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal,
}  # fmt: skip


def derive_models(interp: Interpreter, values: Sequence[Mapping[str, float]], overlay=None) -> ModelBatch:
    """One model per mapping in ``values``, bit for bit what ``interp.derive`` gives, kept as
    arrays per group of lanes: what an energy batch renders without building K × T terminals.

    Lanes share one walk of the grammar, forking where their discrete choices differ
    (:class:`_BatchRun`); a walk that cannot go on for all lanes (an error, a decision taken
    before the first shape) is split, or its lanes are derived alone."""
    return ModelBatch([(idx, done if isinstance(done, ModelGroup) else ModelGroup.of(done.model))
                       for idx, done in _walks(interp, values, overlay)])  # fmt: skip


def _walks(interp: Interpreter, values: Sequence[Mapping[str, float]], overlay
           ) -> list[tuple[np.ndarray, ModelGroup | Derivation]]:  # fmt: skip
    """The lanes of ``values`` in groups, each walked once: (positions, its walk), or
    (a position, its own derivation). Raises the error deriving ``values`` in order would."""
    values = [dict(v) for v in values]
    names = sorted(set().union(*values)) if values else []
    out: list[tuple[np.ndarray, ModelGroup | Derivation]] = []
    errors: dict[int, PSMLError] = {}

    def alone(idx):
        for i in idx:
            try:
                out.append((np.array([i]), interp.derive(values[i], overlay)))
            except PSMLError as err:
                errors[i] = err

    groups = [np.arange(len(values))]
    while groups:
        idx = groups.pop()
        if len(idx) <= 1:
            alone(idx)
            continue
        lanes: dict | None = {}
        for n in names:
            col = np.array([values[i].get(n, math.nan) for i in idx], dtype=np.float64)
            if np.isnan(col).any():  # a name only some θ set: derive those alone
                lanes = None
                break
            lanes[n] = col[0] if (col == col[0]).all() else col
        if lanes is None:
            alone(idx)
            continue
        try:
            walk = _BatchRun(interp, lanes, len(idx), overlay).derive()
        except _Split as split:
            groups += [idx[~split.mask], idx[split.mask]]
            continue
        except Exception:  # an error, or what the batch does not do: each lane's own derivation
            alone(idx)
            continue
        out.append((idx, walk))
    if errors:  # the error deriving them in order would have raised first
        raise errors[min(errors)]
    return out


__all__ = ["derive_models"]
