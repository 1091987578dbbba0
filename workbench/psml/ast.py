"""Typed, immutable syntax tree of a PSML program. Every node carries its (line, column)."""

from __future__ import annotations

from dataclasses import dataclass, field

Pos = tuple[int, int]


@dataclass(frozen=True, slots=True)
class Num:
    value: float
    pos: Pos


@dataclass(frozen=True, slots=True)
class Str:
    value: str
    pos: Pos


@dataclass(frozen=True, slots=True)
class Bool:
    value: bool
    pos: Pos


@dataclass(frozen=True, slots=True)
class Name:
    name: str
    pos: Pos


@dataclass(frozen=True, slots=True)
class Param:
    """``@name``: a grammar parameter read from the active attributes."""

    name: str
    pos: Pos


@dataclass(frozen=True, slots=True)
class Call:
    """A function call in an expression, or an operation in a rule's modifier list."""

    name: str
    args: tuple[Expr, ...]
    pos: Pos


@dataclass(frozen=True, slots=True)
class ListExpr:
    items: tuple[Expr, ...]
    pos: Pos


@dataclass(frozen=True, slots=True)
class Unary:
    op: str  # one of "-", "+", "!"
    operand: Expr
    pos: Pos


@dataclass(frozen=True, slots=True)
class Binary:
    op: str  # "+", "-", "*", "/", "%", "<", "<=", ">", ">=", "==", "!=", "&&", "||"
    left: Expr
    right: Expr
    pos: Pos


@dataclass(frozen=True, slots=True)
class Cond:
    test: Expr
    then: Expr
    other: Expr
    pos: Pos


Expr = Num | Str | Bool | Name | Param | Call | ListExpr | Unary | Binary | Cond


@dataclass(frozen=True, slots=True)
class Assign:
    name: str
    expr: Expr
    pos: Pos
    op: str = "="  # "=", "+=", "-=" (``i++`` is ``i += 1``)


@dataclass(frozen=True, slots=True)
class If:
    test: Expr
    then: tuple[Stmt, ...]
    other: tuple[Stmt, ...]
    pos: Pos


@dataclass(frozen=True, slots=True)
class For:
    init: Assign
    test: Expr
    update: Assign
    body: tuple[Stmt, ...]
    pos: Pos


@dataclass(frozen=True, slots=True)
class Successor:
    """One successor: a symbol, a terminal marker, or a method call (``kind``)."""

    kind: str  # "symbol" | "terminal" | "call"
    name: str
    args: tuple[Expr, ...]
    pos: Pos


@dataclass(frozen=True, slots=True)
class Rule:
    symbol: str
    condition: Expr | None
    modifiers: tuple[Call, ...]
    successors: tuple[Successor, ...] | None  # None: no successor block (the shape is terminal)
    pos: Pos


@dataclass(frozen=True, slots=True)
class RulesBlock:
    rules: tuple[Rule, ...]
    pos: Pos


Stmt = Assign | If | For | RulesBlock


@dataclass(frozen=True, slots=True)
class Method:
    name: str
    params: tuple[str, ...]
    body: tuple[Stmt, ...]
    pos: Pos
    at_names: frozenset[str] = field(default_factory=frozenset)  # names bound by @ in this method


@dataclass(frozen=True, slots=True)
class Field:
    name: str
    expr: Expr
    pos: Pos


@dataclass(frozen=True, slots=True)
class Grammar:
    name: str
    fields: tuple[Field, ...]
    methods: tuple[Method, ...]
    pos: Pos


@dataclass(frozen=True, slots=True)
class Program:
    grammars: tuple[Grammar, ...]
    file: str
    source: str = field(repr=False)
