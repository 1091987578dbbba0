"""PSML expressions: values, names, parameters, functions and operators, for the interpreter.

:class:`Expressions` is the half of a derivation run that evaluates expressions; every node it
visits costs one step of the run's budget (``_steps``/``_checkpoint``, kept by the run).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from . import ast
from .properties import Properties


@dataclass(frozen=True)
class Size:
    """A split size: ``kind`` is "abs", "rel" (fraction of the scope) or "flt" (share of rest)."""

    kind: str
    value: float


@dataclass
class ParamUse:
    """Where a parameter's value came from: its base value and the properties layers to read."""

    value: float
    layers: tuple[Properties, ...]
    anchor: float  # the grammar's own value (defaults for bounds are computed from it)


class _Frame:
    """A method activation: its variables and its rules by symbol."""

    __slots__ = ("method", "rules", "vars")

    def __init__(self, method: ast.Method, variables: dict) -> None:
        self.method, self.vars, self.rules = method, variables, {}


_MATH: dict[str, Callable[..., float]] = {
    "math.min": min, "math.max": max, "math.abs": abs, "math.floor": math.floor,
    "math.ceil": math.ceil, "math.round": lambda v: math.floor(v + 0.5), "math.sqrt": math.sqrt,
    "math.pow": math.pow, "math.sin": math.sin, "math.cos": math.cos, "math.tan": math.tan,
    "math.atan2": math.atan2, "math.exp": math.exp, "math.log": math.log,
    "math.asin": math.asin, "math.acos": math.acos, "math.atan": math.atan,
}  # fmt: skip
_MATH_ARITY = {"math.min": (2, 99), "math.max": (2, 99), "math.pow": (2, 2), "math.atan2": (2, 2)}
_CONSTANTS = {"math.pi": math.pi, "math.e": math.e}


class Scoped(Protocol):
    """What an expression may read of the current shape (the interpreter's ``_Shape``)."""

    size: np.ndarray
    origin: np.ndarray
    attrs: tuple[Properties, str] | None


class Expressions:
    """Expression evaluation of a derivation run (a mixin: the run holds the state it reads)."""

    def _num(self, v, what: str, pos: ast.Pos) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self._raise(f"{what} must be a number, got {_kind(v)}", pos)
        if not math.isfinite(v):
            self._raise(f"{what} is not finite ({v})", pos)
        return float(v)

    def _truth(self, expr: ast.Expr, frame, shape) -> bool:
        v = self._eval(expr, frame, shape)
        if not isinstance(v, bool):
            self._raise(f"condition must be true or false, got {_kind(v)}", expr.pos,
                        hint="compare explicitly, e.g. scope.sx > 2")  # fmt: skip
        return v

    def _eval(self, e: ast.Expr, frame: _Frame | None, shape: Scoped | None):
        self._steps += 1  # _tick, inlined: this is the interpreter's hottest line
        if self._steps >= self._next_check:
            self._checkpoint(e.pos)
        t = type(e)
        if t is ast.Num or t is ast.Str or t is ast.Bool:
            return e.value
        if t is ast.Name:
            return self._lookup(e, frame, shape)
        if t is ast.Param:
            return self._param(e.name, e.pos, shape)
        if t is ast.Binary:
            if e.op in ("&&", "||"):
                left = self._truth(e.left, frame, shape)
                if (e.op == "&&") != left:
                    return left
                return self._truth(e.right, frame, shape)
            return self._arith(e.op, self._eval(e.left, frame, shape),
                               self._eval(e.right, frame, shape), e.pos)  # fmt: skip
        if t is ast.Unary:
            if e.op == "!":
                return not self._truth(e.operand, frame, shape)
            v = self._num(self._eval(e.operand, frame, shape), f"operand of unary {e.op}", e.pos)
            return -v if e.op == "-" else v
        if t is ast.Cond:
            branch = e.then if self._truth(e.test, frame, shape) else e.other
            return self._eval(branch, frame, shape)
        if t is ast.ListExpr:
            out = [self._eval(x, frame, shape) for x in e.items]
            for x, v in zip(e.items, out):
                if isinstance(v, list):  # flat lists only: nested ones could grow exponentially
                    self._raise("a list cannot hold a list", x.pos, hint="lists hold numbers, strings or sizes")
            return out
        return self._call(e, frame, shape)

    def _lookup(self, e: ast.Name, frame: _Frame | None, shape: Scoped | None):
        name = e.name
        if frame is not None:
            if name in frame.method.at_names:
                return self._param(name, e.pos, shape)
            if name in frame.vars:
                return frame.vars[name]
        if name in self._globals:
            return self._globals[name]
        low = name.lower()
        if low.startswith("scope.") and shape is not None:
            attr = low[6:]
            if attr in ("sx", "sy", "sz"):
                return self._coord(shape.size, "xyz".index(attr[1]))
            if attr in ("tx", "ty", "tz"):
                return self._coord(shape.origin, "xyz".index(attr[1]))
        if low in _CONSTANTS:
            return _CONSTANTS[low]
        attrs = shape.attrs if shape is not None else None
        if attrs is not None:  # a property's name without its @
            full = f"{attrs[1]}.{name}" if attrs[1] else name
            if any(full in p for p in (attrs[0], self._overlay) if p is not None):
                self._raise(f"unknown name {name!r}", e.pos, hint=f"write @{name}: a parameter is read with @ (the "
                            f"bare name works only in a method that reads @{name} somewhere)")  # fmt: skip
        known = [*(frame.vars if frame else ()), *self._globals,
                 *(frame.method.at_names if frame else ()),
                 "scope.sx", "scope.sy", "scope.sz", "scope.tx", "scope.ty", "scope.tz"]  # fmt: skip
        close = difflib.get_close_matches(name, known, 3)
        self._raise(f"unknown name {name!r}", e.pos,
                    hint=f"did you mean {', '.join(close)}?" if close else
                    "names are @parameters, locals, method arguments, fields or scope.*")  # fmt: skip

    def _param(self, name: str, pos: ast.Pos, shape: Scoped | None) -> float:
        attrs = shape.attrs if shape is not None else None
        if attrs is None:
            self._raise(
                f"@{name} used but no useattributes() is active for this shape",
                pos,
                hint='call useattributes("file.properties", "prefix") in an earlier rule',
            )
        props, prefix = attrs
        full = f"{prefix}.{name}" if prefix else name
        use = self._params.get(full)
        if use is None:
            layers = tuple(p for p in (self._overlay, props) if p is not None)
            src = next((p for p in layers if full in p), None)
            if src is None:
                close = difflib.get_close_matches(full, list(props.keys()), 3)
                self._raise(f"missing property {full!r} in {Path(props.file).name}", pos,
                            hint=f"closest keys: {', '.join(close)}" if close else
                            f"add a line '{full} = VALUE' to {props.file}")  # fmt: skip
            anchor = props.number(full) if full in props else src.number(full)
            use = ParamUse(src.number(full), layers, anchor)
            self._params[full] = use
        v = self._values.get(full)
        return use.value if v is None else self._real(v)

    def _call(self, e: ast.Call, frame, shape):
        return self._call_with(e, e.name.lower(), [self._eval(a, frame, shape) for a in e.args])

    def _call_with(self, e: ast.Call, low: str, args: list):
        if low in ("rel", "flt"):
            if len(args) != 1:
                self._raise(f"{e.name}() takes 1 argument, got {len(args)}", e.pos)
            return Size(low, self._num(args[0], f"{e.name}() argument", e.pos))
        fn = _MATH.get(low)
        if fn is None:
            close = difflib.get_close_matches(low, [*_MATH, "rel", "flt"], 3)
            self._raise(
                f"unknown function {e.name!r}",
                e.pos,
                hint=f"did you mean {', '.join(close)}?" if close else None,
            )
        lo, hi = _MATH_ARITY.get(low, (1, 1))
        if not lo <= len(args) <= hi:
            self._raise(f"{e.name}() takes {lo if lo == hi else f'{lo}+'} argument(s), "
                        f"got {len(args)}", e.pos)  # fmt: skip
        nums = [self._num(a, f"{e.name}() argument", e.pos) for a in args]
        try:
            out = float(fn(*nums))
        except (ValueError, OverflowError, ZeroDivisionError) as err:
            self._raise(f"{e.name}{tuple(nums)}: {err}", e.pos)
        if not math.isfinite(out):
            self._raise(f"{e.name}{tuple(nums)} is not finite", e.pos)
        return out

    def _arith(self, op: str, a, b, pos: ast.Pos):
        if op == "+" and (isinstance(a, str) or isinstance(b, str)):
            out = _fmt(a) + _fmt(b)
            if len(out) > self.limits.max_string:
                self._raise(f"string longer than {self.limits.max_string:,} characters", pos)
            return out
        if op in ("==", "!="):
            if type(a) is not type(b) and not (_isnum(a) and _isnum(b)):
                self._raise(f"cannot compare {_kind(a)} with {_kind(b)}", pos)
            return (a == b) if op == "==" else (a != b)
        a = self._num(a, f"left operand of {op}", pos)
        b = self._num(b, f"right operand of {op}", pos)
        if op in ("/", "%") and b == 0:
            self._raise(f"division by zero in {op}", pos)
        try:
            r = _BIN[op](a, b)
        except OverflowError:
            self._raise(f"number too large in {op}", pos)
        if isinstance(r, float) and not math.isfinite(r):
            self._raise(f"result of {op} is not finite", pos)
        return r


_BIN = {
    "+": lambda a, b: a + b, "-": lambda a, b: a - b, "*": lambda a, b: a * b,
    "/": lambda a, b: a / b, "%": math.fmod, "<": lambda a, b: a < b, "<=": lambda a, b: a <= b,
    ">": lambda a, b: a > b, ">=": lambda a, b: a >= b,
}  # fmt: skip


def _isnum(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _kind(v) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return f"the string {v!r}"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, Size):
        return f"{v.kind}() size"
    return "a number"


def _fmt(v) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)
