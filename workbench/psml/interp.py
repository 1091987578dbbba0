"""PSML derivation: an AST walker over shapes. No ``eval``/``exec`` of grammar text, ever.

Derivation is iterative (an explicit stack of shapes), so neither deep grammars nor runaway
recursion can overflow Python's stack. Every evaluation step (statement, rule tried, expression
node) counts against one budget, and depth, shapes, string lengths and triangles are bounded, so
any program ends with a model or a positioned error.

An :class:`Interpreter` is immutable once built; each :meth:`Interpreter.derive` call keeps its
state in a :class:`_Run` of its own, so one grammar derives from many threads at once.
"""

from __future__ import annotations

import difflib
import itertools
import math
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model import PRIMITIVES, TRIANGLE_BOUND, Model, Terminal, label_error
from . import ast
from .errors import PSMLError, PSMLWarning
from .expr import Expressions, ParamUse, Size, _fmt, _Frame
from .properties import Properties, read_properties
from .vec import _axis_rotation, _matmul, _max0, _vecmat

BIG = 1e9  # "unclipped" in normalised scope coordinates
THIN = 1e-12  # a split piece or a comp() face slab this thin or thinner (scope units) is not made
MAX_COORD = 1e12  # the largest size or offset a grammar may give (in its own units)
_AXES = {"x": 0, "y": 1, "z": 2}
_COMP_FACES = ("front", "back", "left", "right", "top", "bottom")


@dataclass(frozen=True)
class Limits:
    """Bounds that keep any program finite and small.

    ``max_steps`` counts every statement, every rule tried and every expression node evaluated;
    ``max_seconds`` (None: no clock) is a wall-clock budget, what the browser's Apply uses.
    """

    max_depth: int = 64
    max_shapes: int = 100_000
    max_steps: int = 1_000_000
    max_string: int = 10_000  # characters in one string value
    max_triangles: int = 4_000_000  # render triangles of the model (TRIANGLE_BOUND per terminal)
    max_seconds: float | None = None


class DerivationCancelled(PSMLError):
    """The derivation was cancelled from outside (a newer Apply, a Cancel button)."""


_CHECK_EVERY = 4096  # steps between checks of the clock and the cancel flag


@dataclass
class Derivation:
    """The result of one derivation: the model, the parameters it read, warnings and a trace."""

    model: Model
    params: dict[str, ParamUse]
    warnings: list[PSMLWarning] = field(default_factory=list)
    # one entry per rule application: (parent entry index or -1, symbol, rule line or 0)
    trace: list[tuple[int, str, int]] = field(default_factory=list)
    rules_applied: dict[tuple[int, int], int] = field(default_factory=dict)


class _Shape:
    # ``present``: in a batch (psml/batch.py), the lanes this shape exists in (None: all)
    __slots__ = ("attrs", "axes", "chi", "clo", "color", "kind", "label", "origin",
                 "phi", "plo", "present", "size", "symbol", "void")  # fmt: skip

    def copy(self) -> _Shape:
        """Shallow: operations replace a shape's arrays and never write into them."""
        s = _Shape.__new__(_Shape)
        (s.attrs, s.axes, s.chi, s.clo, s.color, s.kind, s.label, s.origin, s.phi, s.plo, s.present, s.size,
         s.symbol, s.void) = (self.attrs, self.axes, self.chi, self.clo, self.color, self.kind, self.label,
                              self.origin, self.phi, self.plo, self.present, self.size, self.symbol,
                              self.void)  # fmt: skip
        return s


def _error(program: ast.Program, msg: str, pos: ast.Pos, hint: str | None = None,
           cls: type[PSMLError] = PSMLError) -> PSMLError:  # fmt: skip
    return cls(msg, file=program.file, line=pos[0], column=pos[1], source=program.source, hint=hint)


class Interpreter:
    """A parsed program ready to derive: its methods, fields, limits and where its attribute files
    may come from. Immutable after construction (the attribute-file cache is locked).

    ``roots``: folders a ``useattributes`` file may resolve into (default: ``base_dir``); paths
    are resolved relative to ``base_dir`` and must not leave every root.
    """

    def __init__(self, program: ast.Program, *, limits: Limits | None = None,
                 base_dir: str | os.PathLike | None = None,
                 roots: tuple[str | os.PathLike, ...] = ()) -> None:  # fmt: skip
        self.program = program
        self.limits = limits or Limits()
        self.base_dir = Path(base_dir) if base_dir else Path(program.file).resolve().parent
        self.roots = tuple(Path(r).resolve() for r in (self.base_dir, *roots))
        self._files: dict[str, Properties] = {}
        self._files_lock = threading.Lock()
        self._uses: dict[str, tuple] = {}  # symbol → where it is first named (a warning's place)
        methods: dict[str, ast.Method] = {}
        fields: list[ast.Field] = []
        for g in program.grammars:
            fields.extend(g.fields)
            for m in g.methods:
                key = m.name.lower()
                if key in methods:
                    first = methods[key].pos
                    raise _error(program, f"method {m.name!r} defined twice (first at line {first[0]})", m.pos)
                methods[key] = m
        if "main" not in methods:
            raise _error(program, "no main() method: derivation starts from main()", program.grammars[0].pos)
        self.methods: Mapping[str, ast.Method] = methods
        self.fields: tuple[ast.Field, ...] = tuple(fields)
        self.shape_free: frozenset[int] = frozenset(
            id(a) for m in methods.values() for st in _statements(m.body) if isinstance(st, ast.RulesBlock)
            for r in st.rules for c in r.modifiers for a in c.args if not _reads_scope(a))  # fmt: skip

    def derive(self, values: Mapping[str, float] | None = None, overlay: Properties | None = None, *,
               cancel: threading.Event | None = None) -> Derivation:  # fmt: skip
        """Run ``main()`` from the ``Axiom`` unit scope.

        ``values`` overrides parameters by full name (θg); ``overlay`` is a properties layer read
        before every ``useattributes`` file (a scene's starting guess, say); a set ``cancel``
        event stops the derivation with :class:`DerivationCancelled`.
        """
        return _Run(self, values, overlay, cancel).derive()

    def first_use(self, symbol: str) -> tuple[int | None, int | None]:
        """(line, column) of the first successor naming ``symbol``; found once (a plain dict:
        every thread that fills it writes the same value)."""
        if symbol not in self._uses:
            self._uses[symbol] = _first_use(self.program, symbol)
        return self._uses[symbol]

    def load(self, name: str, pos: ast.Pos) -> Properties:
        """An attribute file by the name a grammar gives it, confined to :attr:`roots`.

        An absolute path or one that leaves every root is refused without being opened, so the
        error can never quote another file's contents.
        """
        if os.path.isabs(name) or name.startswith(("~", "\\")):
            raise _error(self.program, f"properties path {name!r} is absolute", pos,
                         hint="name attribute files relative to the grammar's folder")  # fmt: skip
        path = (self.base_dir / name).resolve()
        if not any(path.is_relative_to(r) for r in self.roots):
            raise _error(self.program, f"properties path {name!r} leaves the grammar's folder", pos,
                         hint="keep attribute files in the grammar's folder (or the scene's)")  # fmt: skip
        # only .properties files: typed grammar text (the page's editor) must not read any text
        # file in the grammar's folder and quote it in an error or show its numbers on sliders
        if not name.lower().endswith(".properties") or Path(name).name.startswith("."):
            raise _error(self.program, f"useattributes() reads .properties files, not {name!r}", pos,
                         hint="name a .properties file (key = value lines) in the grammar's folder")  # fmt: skip
        key = str(path)
        with self._files_lock:
            cached = self._files.get(key)
        if cached is None:
            if not path.is_file():
                raise _error(self.program, f"properties file {name!r} not found (looked in {self.base_dir})", pos,
                             hint=f"copy {name} into that folder (the shipped grammars' files are in grammars/); "
                             "--properties adds a layer over it, it does not replace it")  # fmt: skip
            cached = read_properties(path)
            with self._files_lock:
                cached = self._files.setdefault(key, cached)
        return cached


def _first_use(program: ast.Program, symbol: str) -> tuple[int | None, int | None]:
    """(line, column) of the first successor in the text that names ``symbol`` (where a warning
    about it points), or (None, None)."""
    import dataclasses

    found, todo = [], [program]
    while todo:
        node = todo.pop()
        if isinstance(node, tuple):
            todo += node
        elif isinstance(node, ast.Successor):
            if node.kind == "symbol" and node.name == symbol:
                found.append(node.pos)
            todo += node.args
        elif dataclasses.is_dataclass(node):
            todo += [getattr(node, f.name) for f in dataclasses.fields(node) if f.name != "source"]
    return min(found) if found else (None, None)


def _statements(body: tuple) -> list:
    """Every statement of a method body, those inside ``if`` and ``for`` too."""
    out = []
    for st in body:
        out.append(st)
        if isinstance(st, ast.If):
            out += _statements(st.then) + _statements(st.other)
        elif isinstance(st, ast.For):
            out += _statements(st.body)
    return out


def _reads_scope(e) -> bool:
    """Whether an expression may read the shape's scope (``scope.*``): the only part of its value
    that differs between the shapes of one method activation with the same attributes. A node
    type not listed here counts as reading it."""
    if isinstance(e, (ast.Num, ast.Str, ast.Bool, ast.Param)):
        return False
    if isinstance(e, ast.Name):
        return e.name.lower().startswith("scope.")
    if isinstance(e, ast.Binary):
        return _reads_scope(e.left) or _reads_scope(e.right)
    if isinstance(e, ast.Unary):
        return _reads_scope(e.operand)
    if isinstance(e, ast.Cond):
        return _reads_scope(e.test) or _reads_scope(e.then) or _reads_scope(e.other)
    if isinstance(e, ast.Call):
        return any(_reads_scope(x) for x in e.args)
    if isinstance(e, ast.ListExpr):
        return any(_reads_scope(x) for x in e.items)
    return True


class _Run(Expressions):
    """The state of one derivation: values, parameters read, warnings, the step budget."""

    def __init__(self, interp: Interpreter, values: Mapping[str, float] | None,
                 overlay: Properties | None, cancel: threading.Event | None) -> None:  # fmt: skip
        self.interp = interp
        self.program, self.limits, self.methods = interp.program, interp.limits, interp.methods
        self._values = dict(values or {})
        self._overlay = overlay
        self._params: dict[str, ParamUse] = {}
        self._steps = 0
        self._next_check = min(_CHECK_EVERY, self.limits.max_steps + 1)
        self._cancel = cancel
        self._deadline = (time.monotonic() + self.limits.max_seconds
                          if self.limits.max_seconds is not None else None)  # fmt: skip
        self._triangles = 0
        self._shapes = 1  # every shape made, the terminals (void ones too) included
        self._labels_ok: set[str] = set()
        self._warn: list[PSMLWarning] = []
        self._warned: set[tuple] = set()
        self._globals: dict = {}
        self._pos: ast.Pos = (1, 1)  # the rule being applied, for errors without a node
        self._shape_free = interp.shape_free  # operation arguments whose value _memo may keep
        self._memo: dict[int, tuple] = {}  # id(argument) → (frame, attrs, value, steps)

    # -- errors and budget ----------------------------------------------------------------------
    def _raise(self, msg: str, pos: ast.Pos, hint: str | None = None):
        raise _error(self.program, msg, pos, hint)

    def _warn_once(self, key: tuple, msg: str, pos: ast.Pos) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self._warn.append(PSMLWarning(msg, self.program.file, *pos))

    def _tick(self, pos: ast.Pos) -> None:
        self._steps += 1
        if self._steps >= self._next_check:
            self._checkpoint(pos)

    def _made(self, n: int) -> None:
        """``n`` more shapes: each costs a step and counts towards ``max_shapes``."""
        self._shapes += n
        if self._shapes > self.limits.max_shapes:
            self._raise(f"derivation made more than {self.limits.max_shapes:,} shapes", self._pos,
                        hint="check repeat() sizes and recursive rules")  # fmt: skip
        self._steps += n
        if self._steps >= self._next_check:
            self._checkpoint(self._pos)

    def _checkpoint(self, pos: ast.Pos) -> None:
        lim = self.limits
        if self._steps > lim.max_steps:
            self._raise(f"derivation took more than {lim.max_steps:,} evaluation steps", pos,
                        hint="a loop or a rule set that never ends, or far too many shapes; "
                             "raise Limits.max_steps if the work is intended")  # fmt: skip
        if self._cancel is not None and self._cancel.is_set():
            raise _error(self.program, "derivation cancelled", pos, cls=DerivationCancelled)
        if self._deadline is not None and time.monotonic() > self._deadline:
            self._raise(f"derivation took longer than {lim.max_seconds:g} s", pos,
                        hint="simplify the grammar, or raise Limits.max_seconds")  # fmt: skip
        self._next_check = min(self._steps + _CHECK_EVERY, lim.max_steps + 1)

    # -- entry ----------------------------------------------------------------------------------
    def derive(self) -> Derivation:
        try:
            return self._derive()
        except MemoryError:
            pass
        except SystemError as e:  # numpy, when an allocation fails, sometimes returns NULL unset
            if "without setting an exception" not in str(e):
                raise
        # raised outside the except block, whose traceback keeps the derivation's shapes alive
        self._raise("derivation ran out of memory", self._pos,
                    hint="check repeat() sizes, recursive rules and growing strings")  # fmt: skip

    def _derive(self) -> Derivation:
        main = self.methods["main"]
        for f in self.interp.fields:
            self._globals[f.name] = self._eval(f.expr, None, None)
        axiom = _Shape()
        axiom.symbol, axiom.kind, axiom.color, axiom.attrs, axiom.label, axiom.void, axiom.present = (
            "Axiom", "box", None, None, None, False, None,
        )  # fmt: skip
        axiom.origin, axiom.axes, axiom.size = np.zeros(3), np.eye(3), np.ones(3)
        axiom.plo, axiom.phi = np.zeros(3), np.ones(3)
        axiom.clo, axiom.chi = np.full(3, -BIG), np.full(3, BIG)
        frame = self._enter(main, (), axiom, main.pos)
        terminals: list[Terminal] = []
        trace: list[tuple[int, str, int]] = []
        applied: dict[tuple[int, int], int] = {}
        stack = [(axiom, frame, 0, -1)]
        unruled: set[str] = set()
        while stack:
            self._expand(stack.pop(), stack, terminals, trace, applied, unruled)
        return self._finish(terminals, trace, applied)

    def _expand(self, item: tuple, stack: list, terminals: list[Terminal], trace: list, applied: dict,
                unruled: set[str]) -> None:  # fmt: skip
        """One shape off the stack: its rule applied, its children pushed (or it is a terminal)."""
        shape, frame, depth, parent = item
        rule = self._select(frame, shape)
        if rule is None:
            if shape.symbol not in unruled and shape.symbol != "parent":
                unruled.add(shape.symbol)
                self._warn.append(PSMLWarning(
                    f"symbol {shape.symbol!r} has no applicable rule: it becomes a terminal",
                    self.program.file, *self.interp.first_use(shape.symbol)))  # fmt: skip
            terminals.append(self._terminal(shape, shape.symbol, frame.method.pos))
            return
        self._pos = rule.pos
        if depth >= self.limits.max_depth:
            self._raise(f"derivation deeper than {self.limits.max_depth} rules "
                        f"(at symbol {shape.symbol!r})", rule.pos,
                        hint="a rule probably rewrites its own symbol forever; "
                             "raise Limits.max_depth if the depth is intended")  # fmt: skip
        node = len(trace)
        trace.append((parent, shape.symbol, rule.pos[0]))
        applied[rule.pos] = applied.get(rule.pos, 0) + 1
        children = self._apply(rule, shape, frame, terminals)
        for child, child_frame in reversed(children):
            stack.append((child, child_frame, depth + 1, node))

    def _finish(self, terminals: list[Terminal], trace: list, applied: dict) -> Derivation:
        model = Model(tuple(terminals), {k: v.value for k, v in self._params.items()})
        for k in model.parameters:
            if k in self._values:
                model.parameters[k] = float(self._values[k])
        return Derivation(model, self._params, self._warn, trace, applied)

    # -- decisions on numbers: one derivation takes them as they come; a batch (psml/batch.py)
    # needs every lane to agree, and splits when they do not -----------------------------------
    def _flag(self, cond) -> bool:
        return bool(cond)

    def _piece_end(self, start: float, size: float, L: float) -> tuple[float, bool]:
        """Where a split piece ends, and whether it vanishes (no room, or no size); a batch may
        answer with the lanes it vanishes in."""
        end = min(start + size, L)
        return end, size <= 0 or start >= L - THIN or end - start <= THIN

    def _count(self, x) -> int:
        return int(math.floor(x))

    def _coord(self, v: np.ndarray, i: int):
        return float(v[i])

    def _real(self, v):
        return float(v)

    def _one(self, v, pos: ast.Pos) -> float:
        return v

    def _vector(self, values: list) -> np.ndarray:
        return np.array(values)

    # -- methods and rules ----------------------------------------------------------------------
    def _enter(self, method: ast.Method, args: tuple, shape: _Shape, pos: ast.Pos) -> _Frame:
        if len(args) != len(method.params):
            self._raise(f"{method.name}() takes {len(method.params)} argument(s), "
                        f"got {len(args)}", pos)  # fmt: skip
        frame = _Frame(method, dict(zip(method.params, args)))
        self._exec(method.body, frame, shape)
        return frame

    def _exec(self, body: tuple, frame: _Frame, shape: _Shape) -> None:
        for stmt in body:
            self._tick(stmt.pos)
            if isinstance(stmt, ast.RulesBlock):
                for r in stmt.rules:  # a step each: a method of many rules called per shape costs that
                    self._tick(r.pos)
                    frame.rules.setdefault(r.symbol, []).append(r)
            elif isinstance(stmt, ast.Assign):
                self._assign(stmt, frame, shape)
            elif isinstance(stmt, ast.If):
                test = self._truth(stmt.test, frame, shape)
                self._exec(stmt.then if test else stmt.other, frame, shape)
            elif isinstance(stmt, ast.For):
                self._assign(stmt.init, frame, shape)
                while self._truth(stmt.test, frame, shape):
                    self._exec(stmt.body, frame, shape)
                    self._assign(stmt.update, frame, shape)
                    self._tick(stmt.pos)

    def _assign(self, stmt: ast.Assign, frame: _Frame, shape: _Shape) -> None:
        value = self._eval(stmt.expr, frame, shape)
        if stmt.op != "=":
            old = frame.vars.get(stmt.name)
            if old is None:
                self._raise(f"{stmt.name!r} is not defined before {stmt.op}", stmt.pos)
            value = self._arith("+" if stmt.op == "+=" else "-", old, value, stmt.pos)
        frame.vars[stmt.name] = value

    def _select(self, frame: _Frame, shape: _Shape) -> ast.Rule | None:
        for rule in frame.rules.get(shape.symbol, ()):
            self._steps += 1  # _tick, inlined (a rule tried per shape)
            if self._steps >= self._next_check:
                self._checkpoint(rule.pos)
            if rule.condition is None or self._truth(rule.condition, frame, shape):
                return rule
        return None

    def _terminal(self, shape: _Shape, symbol: str, pos: ast.Pos) -> Terminal:
        label = (shape.label or symbol).lower()
        if label not in self._labels_ok:  # a symbol is a label too: it names files as well
            if err := label_error(label):
                self._raise(err, pos, hint="rename the symbol, or give it a label(\"…\")")
            self._labels_ok.add(label)
        if not shape.void:
            self._triangles += TRIANGLE_BOUND[shape.kind]
            if self._triangles > self.limits.max_triangles:
                self._raise(f"the model would have more than {self.limits.max_triangles:,} triangles", pos,
                            hint="fewer or simpler terminals (curved primitives cost up to "
                                 f"{max(TRIANGLE_BOUND.values())} triangles each)")  # fmt: skip
        return Terminal(
            label=label, symbol=symbol, primitive=shape.kind,
            origin=shape.origin, axes=shape.axes, size=shape.size, prim_lo=shape.plo,
            prim_hi=shape.phi, clip_lo=shape.clo, clip_hi=shape.chi, color=shape.color,
            void=shape.void, pos=pos,
        )  # fmt: skip

    def _apply(self, rule: ast.Rule, shape: _Shape, frame: _Frame,
               terminals: list[Terminal]) -> list[tuple[_Shape, _Frame]]:  # fmt: skip
        s = shape.copy()
        s.label = None
        pieces: list[_Shape | None] | None = None
        split_kind = ""
        for call in rule.modifiers:
            if pieces is not None:
                self._raise(f"{split_kind}() must be the last operation of a rule", call.pos)
            op = call.name.lower()
            if op in ("split", "repeat", "comp"):
                split_kind = op
                pieces = getattr(self, "_op_" + op)(call, s, frame)
            elif op in _OPS:
                _OPS[op](self, call, s, frame)
            else:
                close = difflib.get_close_matches(op, [*_OPS, "split", "repeat", "comp"], 3)
                self._raise(f"unknown operation {call.name!r}", call.pos,
                            hint=f"did you mean {', '.join(close)}?" if close else
                            "operations: " + ", ".join([*_OPS, "split", "repeat", "comp"]))  # fmt: skip
        succs = rule.successors
        if succs is None:
            terminals.append(self._terminal(s, rule.symbol, rule.pos))
            return []
        if pieces is None:
            self._made(len(succs) - 1)
            targets = [s.copy() if i else s for i in range(len(succs))]
        elif split_kind == "split":
            if len(pieces) != len(succs):
                self._raise(f"split has {len(pieces)} size(s) but {len(succs)} successor(s)",
                            rule.pos)  # fmt: skip
            targets = pieces
        elif split_kind == "repeat":
            if len(succs) != 1:
                self._raise(f"repeat() takes exactly one successor, got {len(succs)}", rule.pos)
            targets, succs = pieces, succs * len(pieces)
        else:  # comp
            if len(succs) > len(_COMP_FACES):
                self._raise(f'comp("faces") has 6 faces, got {len(succs)} successors', rule.pos)
            targets = pieces[: len(succs)]
        out: list[tuple[_Shape, _Frame]] = []
        for target, succ in zip(targets, succs):
            if target is None:
                continue
            if succ.kind == "terminal":
                terminals.append(self._terminal(target, rule.symbol, rule.pos))
            elif succ.kind == "symbol":
                target.label = None
                target.symbol = succ.name
                out.append((target, frame))
            else:
                method = self.methods.get(succ.name.lower())
                if method is None:
                    close = difflib.get_close_matches(succ.name.lower(), list(self.methods), 3)
                    self._raise(
                        f"unknown method {succ.name!r}",
                        succ.pos,
                        hint=f"did you mean {', '.join(close)}?" if close else None,
                    )
                args = tuple(self._eval(a, frame, target) for a in succ.args)
                target.label = None
                target.symbol = "parent"
                out.append((target, self._enter(method, args, target, succ.pos)))
        return out

    # -- operations -----------------------------------------------------------------------------
    def _args(self, call: ast.Call, frame: _Frame, shape: _Shape, lo: int, hi: int) -> list:
        if not lo <= len(call.args) <= hi:
            want = str(lo) if lo == hi else f"{lo} to {hi}"
            self._raise(f"{call.name}() takes {want} argument(s), got {len(call.args)}", call.pos)
        return [self._arg(a, frame, shape) for a in call.args]

    def _arg(self, a: ast.Expr, frame: _Frame, shape: _Shape):
        """An operation's argument. One that does not read the scope has one value per method
        activation and attribute file (a method's locals are set before any of its rules runs),
        so its last value is kept per argument: the pieces of one split or repeat evaluate it
        once. Keeping only the last one holds at most one frame per argument alive. A kept value
        still costs the steps its evaluation cost; when a check of the budget, clock or cancel
        flag would fall due within them, the argument is evaluated again, so that the check
        comes where it always did."""
        if id(a) not in self._shape_free:
            return self._eval(a, frame, shape)
        attrs = shape.attrs
        hit = self._memo.get(id(a))
        if hit is not None and hit[0] is frame and hit[1] is attrs and self._steps + hit[3] < self._next_check:
            self._steps += hit[3]
            return list(hit[2]) if type(hit[2]) is list else hit[2]
        before = self._steps
        v = self._eval(a, frame, shape)
        self._memo[id(a)] = (frame, attrs, list(v) if type(v) is list else v, self._steps - before)
        return v

    def _vec3(self, v, what: str, pos: ast.Pos) -> np.ndarray:
        if not isinstance(v, list) or len(v) != 3:
            self._raise(f"{what} must be a list of 3 numbers like {{1, 2, 3}}", pos)
        return self._coords(v, what, pos)

    def _coords(self, values, what: str, pos: ast.Pos) -> np.ndarray:
        """Sizes and offsets within ±MAX_COORD: positions, sums of a few of them, can then never
        overflow (split pieces only shrink a scope, rotations keep lengths)."""
        out = self._vector([self._num(x, what, pos) for x in values])
        if np.any(np.abs(out) > MAX_COORD):
            self._raise(f"{what} {out.tolist()} is beyond ±{MAX_COORD:.0e}", pos)
        return out

    def _axis(self, v, pos: ast.Pos) -> int:
        if not isinstance(v, str) or v.lower() not in _AXES:
            self._raise(f'bad axis {v!r}: use "x", "y" or "z"', pos)
        return _AXES[v.lower()]

    def _op_i(self, call, s, frame):
        args = self._args(call, frame, s, 1, 2)
        kind = args[0]
        if not isinstance(kind, str) or kind.lower() not in PRIMITIVES:
            self._raise(f"unknown primitive {kind!r}", call.args[0].pos,
                        hint="primitives: " + ", ".join(PRIMITIVES))  # fmt: skip
        if len(args) == 2:
            size = self._vec3(args[1], "i() size", call.args[1].pos)
            if np.any(size < 0):
                self._raise(f"i() size must not be negative, got {size.tolist()}", call.args[1].pos)
            s.size = size
        s.kind = kind.lower()
        s.plo, s.phi = np.zeros(3), np.ones(3)
        s.clo, s.chi = np.full(3, -BIG), np.full(3, BIG)

    def _op_t(self, call, s, frame):
        d = self._coords(self._args(call, frame, s, 3, 3), "t() offset", call.pos)
        s.origin = s.origin + _vecmat(d, s.axes)

    def _op_s(self, call, s, frame):
        size = self._coords(self._args(call, frame, s, 3, 3), "s() size", call.pos)
        if np.any(size < 0):
            self._raise(f"s() size must not be negative, got {size.tolist()}", call.pos)
        s.size = size

    def _op_r(self, call, s, frame):
        axis_name, deg = self._args(call, frame, s, 2, 2)
        k = self._axis(axis_name, call.args[0].pos)
        deg = self._num(deg, "r() angle", call.args[1].pos)
        centre = s.origin + _vecmat(s.size / 2, s.axes)
        rot = _axis_rotation(s.axes[..., k, :], deg)
        s.axes = _matmul(s.axes, np.swapaxes(rot, -1, -2))
        s.origin = centre - _vecmat(s.size / 2, s.axes)

    def _op_void(self, call, s, frame):
        self._args(call, frame, s, 0, 0)
        s.void = True

    def _op_label(self, call, s, frame):
        (name,) = self._args(call, frame, s, 1, 1)
        if not isinstance(name, str) or not name.strip():
            self._raise('label() takes a non-empty string, like label("window")', call.pos)
        if err := label_error(name.strip()):
            self._raise(err, call.args[0].pos, hint="labels name files (masks/LABEL.png): keep them plain")
        s.label = name.strip()

    def _op_color(self, call, s, frame):
        args = self._args(call, frame, s, 1, 3)
        if len(args) == 1 and isinstance(args[0], str):
            h = args[0].lstrip("#")
            try:
                rgb = tuple(int(h[i : i + 2], 16) / 255 for i in (0, 2, 4)) if len(h) == 6 else None
            except ValueError:
                rgb = None
            if rgb is None:
                self._raise(f'bad colour {args[0]!r}: use "#rrggbb" or color(r, g, b)', call.pos)
        elif len(args) == 3:
            rgb = tuple(min(1.0, max(0.0, self._one(self._num(v, "color()", call.pos), call.pos))) for v in args)
        else:
            self._raise('color() takes (r, g, b) in 0..1 or a "#rrggbb" string', call.pos)
        s.color = rgb

    def _op_useattributes(self, call, s, frame):
        args = self._args(call, frame, s, 1, 2)
        name, prefix = args[0], args[1] if len(args) == 2 else ""
        if not isinstance(name, str) or not isinstance(prefix, str):
            self._raise("useattributes() takes (file, prefix) strings", call.pos)
        s.attrs = (self.interp.load(name, call.args[0].pos), prefix)

    def _split_sizes(self, v, L: float, pos: ast.Pos) -> list[float]:
        """Piece sizes. A negative size yields no piece and takes no room (PSML.md: "a piece
        of size ≤ 0 yields no shape"), so it never lends its length to a ``flt`` piece."""
        items = v if isinstance(v, list) else [v]
        fixed, weights = 0.0, 0.0
        for it in items:
            value = it.value if isinstance(it, Size) else self._num(it, "split size", pos)
            if self._flag(value < 0):
                self._warn_once(("negative", pos), f"split size {_fmt(self._one(value, pos))} is negative: "
                                "its piece yields no shape", pos)  # fmt: skip
            if isinstance(it, Size) and it.kind == "flt":
                weights += _max0(value)
            else:
                fixed += _max0(value * L if isinstance(it, Size) else value)
        if not np.all(np.isfinite(weights)):  # flt(1e308) twice: rest · w / ∞ would be NaN
            self._raise("the flt() sizes of this split add up beyond the largest number", pos,
                        hint="flt() sizes are shares: keep them small, e.g. flt(1), flt(2)")  # fmt: skip
        rest = _max0(L - fixed)
        out = []
        for it in items:
            if isinstance(it, Size):
                out.append(rest * _max0(it.value) / weights if it.kind == "flt" and self._flag(weights > 0)
                           else 0.0 if it.kind == "flt" else it.value * L)  # fmt: skip
            else:
                out.append(self._real(it))
        return out

    def _pieces(self, s: _Shape, lo: np.ndarray, hi: np.ndarray) -> list[_Shape]:
        """The sub-boxes [lo_i, hi_i] (scope units, (n, 3)) of ``s``, geometry carried and clipped.

        Batched: one set of numpy operations for all pieces, since splits make most shapes.
        """
        self._made(len(lo))
        length = hi - lo
        safe = np.where(s.size > 0, s.size, 1.0)
        scale = np.where(length > 0, safe / np.where(length > 0, length, 1.0), 1.0)
        shift = lo / safe
        origin = s.origin + _vecmat(lo, s.axes)
        plo, phi = (s.plo - shift) * scale, (s.phi - shift) * scale
        clo, chi = np.maximum((s.clo - shift) * scale, 0.0), np.minimum((s.chi - shift) * scale, 1.0)
        out = []
        for i in range(len(lo)):
            p = s.copy()
            p.origin, p.size, p.plo, p.phi, p.clo, p.chi = origin[i], length[i], plo[i], phi[i], clo[i], chi[i]
            out.append(p)
        return out

    def _slabs(self, s: _Shape, k: int, bounds: list[tuple[float, float]]) -> list[_Shape]:
        """Pieces of ``s`` between ``bounds`` along axis ``k``, full size on the other axes.

        :meth:`_pieces` in plain floats: a split makes a few pieces, and numpy's per-call cost
        was most of it. The same operations in the same order, numpy's ``maximum``/``minimum``
        included (the second operand when equal, NaN kept), so a batch gets the same bits.
        """
        if not bounds:
            return []
        self._made(len(bounds))
        size, o, (a0, a1, a2) = s.size.tolist(), s.origin.tolist(), s.axes.tolist()
        plo, phi, clo, chi = s.plo.tolist(), s.phi.tolist(), s.clo.tolist(), s.chi.tolist()
        # the other axes: length = size, scale 1, shift 0, so only the clip box changes there
        clo = [c if c > 0.0 or c != c else 0.0 for c in clo]
        chi = [c if c < 1.0 or c != c else 1.0 for c in chi]
        safe = size[k] if size[k] > 0 else 1.0
        pk, qk, ck, dk = s.plo.item(k), s.phi.item(k), s.clo.item(k), s.chi.item(k)
        rows: list[list[float]] = []
        lo = [0.0, 0.0, 0.0]
        for start, end in bounds:
            length = end - start
            scale = safe / length if length > 0 else 1.0
            shift = start / safe
            lo[k] = start
            sz, pl, ph, cl, ch = size.copy(), plo.copy(), phi.copy(), clo.copy(), chi.copy()
            sz[k] = length
            pl[k], ph[k] = (pk - shift) * scale, (qk - shift) * scale
            c, d = (ck - shift) * scale, (dk - shift) * scale
            cl[k], ch[k] = c if c > 0.0 or c != c else 0.0, d if d < 1.0 or d != d else 1.0
            org = [o[j] + ((lo[0] * a0[j] + lo[1] * a1[j]) + lo[2] * a2[j]) for j in range(3)]
            rows += (org, sz, pl, ph, cl, ch)
        v = np.array(rows)
        out = []
        for i in range(0, len(rows), 6):
            p = s.copy()
            p.origin, p.size, p.plo, p.phi, p.clo, p.chi = v[i], v[i + 1], v[i + 2], v[i + 3], v[i + 4], v[i + 5]
            out.append(p)
        return out

    def _op_split(self, call, s, frame):
        axis_v, sizes_v = self._args(call, frame, s, 2, 2)
        k = self._axis(axis_v, call.args[0].pos)
        L = self._coord(s.size, k)
        sizes = self._split_sizes(sizes_v, L, call.args[1].pos)
        keep: list[int] = []
        bounds: list[tuple[float, float]] = []
        gone_in: list[np.ndarray | None] = []  # the lanes a kept piece vanishes in (a batch's)
        start = 0.0
        for i, size in enumerate(sizes):
            end, gone = self._piece_end(start, size, L)
            if isinstance(gone, np.ndarray):
                keep.append(i), bounds.append((start, end)), gone_in.append(gone)
                start = np.where(gone, start + _max0(size), end)
                continue
            if gone:
                start = start + _max0(size)  # a new value: a batch's `end` arrays are in `bounds`
                continue
            keep.append(i), bounds.append((start, end)), gone_in.append(None)
            start = end
        pieces: list[_Shape | None] = [None] * len(sizes)
        for i, p, gone in zip(keep, self._slabs(s, k, bounds), gone_in):
            if gone is not None:
                p.present = ~gone if s.present is None else s.present & ~gone
            pieces[i] = p
        return pieces

    def _op_repeat(self, call, s, frame):
        axis_v, size_v = self._args(call, frame, s, 2, 2)
        k = self._axis(axis_v, call.args[0].pos)
        size = self._num(size_v, "repeat size", call.args[1].pos)
        if self._flag(size <= 0):
            self._raise(f"repeat size must be > 0, got {size}", call.args[1].pos)
        L = self._coord(s.size, k)
        n_f = L / size
        if self._flag(n_f > self.limits.max_shapes):
            many = f"{n_f:,.0f}" if n_f < 1e12 else f"{n_f:.3g}"
            self._raise(f"repeat would make {many} tiles (limit {self.limits.max_shapes:,})",
                        call.pos)  # fmt: skip
        n = max(1, self._count(n_f + 0.5))
        if self._flag(L <= 0):
            return []
        edges = np.linspace(0.0, L, n + 1)  # (n + 1, K) for a batch's laned L
        edges = edges.tolist() if edges.ndim == 1 else list(edges)
        return self._slabs(s, k, list(itertools.pairwise(edges)))

    def _op_comp(self, call, s, frame):
        mode, t = self._args(call, frame, s, 2, 2)
        if not isinstance(mode, str) or mode.lower() not in ("faces", "f"):
            self._raise(f'comp() supports "faces", got {mode!r}', call.pos)
        t = self._num(t, "comp thickness", call.args[1].pos)
        if self._flag(t <= 0):
            self._raise(f"comp thickness must be > 0, got {t}", call.args[1].pos)
        S = s.size
        th = np.minimum(np.asarray(t)[..., None], S)  # a batch's lanes run down the first axis
        faces = []
        for axis, side in ((2, 1), (2, 0), (0, 0), (0, 1), (1, 1), (1, 0)):
            lo, hi = np.zeros_like(th), np.array(np.broadcast_to(S, th.shape))
            if side:
                lo[..., axis] = S[..., axis] - th[..., axis]
            else:
                hi[..., axis] = th[..., axis]
            # no slab where the thickness is below THIN, as a split makes no piece there (a
            # thinner slab's scale, size / thickness, can overflow to ∞ and its bounds to NaN)
            faces.append(self._pieces(s, lo[None], hi[None])[0] if self._flag(th[..., axis] > THIN) else None)
        return faces

    # -- expressions ----------------------------------------------------------------------------
_OPS = {
    "i": _Run._op_i, "t": _Run._op_t, "s": _Run._op_s, "r": _Run._op_r, "void": _Run._op_void,
    "label": _Run._op_label, "color": _Run._op_color, "useattributes": _Run._op_useattributes,
}  # fmt: skip
