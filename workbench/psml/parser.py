"""PSML text → typed AST (``ast.Program``), with positioned errors for every bad input."""

from __future__ import annotations

import functools
import re

from lark import Lark, Token, Transformer_NonRecursive, v_args
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken

from . import ast
from .errors import PSMLError

MAX_NESTING = 200  # expression/statement nesting; deeper programs are rejected, never recursed into

_BINOPS = {
    "add": "+", "sub": "-", "mul": "*", "div": "/", "mod": "%", "lt": "<", "le": "<=",
    "gt": ">", "ge": ">=", "eq": "==", "ne": "!=", "and_": "&&", "or_": "||",
}  # fmt: skip


@functools.lru_cache(maxsize=1)
def _lark() -> Lark:
    return Lark.open(
        "psml.lark",
        rel_to=__file__,
        parser="lalr",
        propagate_positions=True,
        maybe_placeholders=True,
    )


def _pos(meta_or_tok) -> ast.Pos:
    line = getattr(meta_or_tok, "line", None)
    col = getattr(meta_or_tok, "column", None)
    return (line or 1, col or 1)


def _unescape(raw: str) -> str:
    body, out, i = raw[1:-1], [], 0
    while i < len(body):
        ch = body[i]
        if ch == "\\" and i + 1 < len(body):
            nxt = body[i + 1]
            out.append({"n": "\n", "t": "\t", '"': '"', "\\": "\\"}.get(nxt, nxt))
            i += 2
        else:
            out.append(ch)
            i += 1
    return "".join(out)


@v_args(meta=True)
class _ToAst(Transformer_NonRecursive):
    """Parse tree → ast nodes. Non-recursive, so 20,000-deep input cannot overflow the stack."""

    def start(self, meta, items):
        return tuple(items)

    def grammar(self, meta, items):
        name, *members = items
        fields = tuple(m for m in members if isinstance(m, ast.Field))
        methods = tuple(m for m in members if isinstance(m, ast.Method))
        return ast.Grammar(str(name), fields, methods, _pos(name))

    def field(self, meta, items):
        _type, name, expr = items
        return ast.Field(str(name), expr, _pos(name))

    def method(self, meta, items):
        name, *params, body = items
        names = tuple(p for p in params if p is not None)
        return ast.Method(str(name), names, body, _pos(name))

    def param(self, meta, items):
        return str(items[1])

    def block(self, meta, items):
        return tuple(items)

    def assign(self, meta, items):
        _type, name, expr = items
        return ast.Assign(str(name), expr, _pos(name))

    assign_nosemi = assign

    def upd_set(self, meta, items):
        return ast.Assign(str(items[0]), items[1], _pos(items[0]))

    def upd_add(self, meta, items):
        return ast.Assign(str(items[0]), items[1], _pos(items[0]), "+=")

    def upd_sub(self, meta, items):
        return ast.Assign(str(items[0]), items[1], _pos(items[0]), "-=")

    def upd_inc(self, meta, items):
        return ast.Assign(str(items[0]), ast.Num(1.0, _pos(items[0])), _pos(items[0]), "+=")

    def upd_dec(self, meta, items):
        return ast.Assign(str(items[0]), ast.Num(1.0, _pos(items[0])), _pos(items[0]), "-=")

    def if_stmt(self, meta, items):
        test, then, other = items
        if other is None:
            other = ()
        elif isinstance(other, ast.If):
            other = (other,)
        return ast.If(test, then, other, _pos(meta))

    def for_stmt(self, meta, items):
        init, test, update, body = items
        return ast.For(init, test, update, body, _pos(meta))

    def rules_block(self, meta, items):
        return ast.RulesBlock(tuple(items), _pos(meta))

    def rule(self, meta, items):
        symbol, condition, mods, succs = items
        return ast.Rule(str(symbol), condition, mods, succs, _pos(symbol))

    def mods(self, meta, items):
        return tuple(c for c in items if c is not None)

    def call(self, meta, items):
        name, args = items
        return ast.Call(str(name), args or (), _pos(name))

    def args(self, meta, items):
        return tuple(items)

    def successors(self, meta, items):
        return tuple(s for s in items if s is not None)

    def succ_symbol(self, meta, items):
        name = str(items[0])
        kind = "terminal" if name.lower() in ("j3d.terminal", "terminal") else "symbol"
        return ast.Successor(kind, name, (), _pos(items[0]))

    def succ_call(self, meta, items):
        name, args = items
        return ast.Successor("call", str(name), args or (), _pos(name))

    def cond(self, meta, items):
        return ast.Cond(items[0], items[1], items[2], _pos(meta))

    def neg(self, meta, items):
        return ast.Unary("-", items[0], _pos(meta))

    def pos(self, meta, items):
        return ast.Unary("+", items[0], _pos(meta))

    def not_(self, meta, items):
        return ast.Unary("!", items[0], _pos(meta))

    def number(self, meta, items):
        return ast.Num(float(items[0]), _pos(items[0]))

    def string(self, meta, items):
        return ast.Str(_unescape(str(items[0])), _pos(items[0]))

    def true(self, meta, items):
        return ast.Bool(True, _pos(meta))

    def false(self, meta, items):
        return ast.Bool(False, _pos(meta))

    def name(self, meta, items):
        return ast.Name(str(items[0]), _pos(items[0]))

    def param_ref(self, meta, items):
        return ast.Param(str(items[0]), _pos(meta))

    def funcall(self, meta, items):
        name, args = items
        return ast.Call(str(name), args or (), _pos(name))

    def list(self, meta, items):
        return ast.ListExpr(items[0] or (), _pos(meta))


def _binop(op: str):
    def build(self, meta, items):
        return ast.Binary(op, items[0], items[1], _pos(meta))

    return build


for _rule, _op in _BINOPS.items():
    setattr(_ToAst, _rule, v_args(meta=True)(_binop(_op)))


def _display(term: str, parser: Lark) -> str:
    for t in parser.terminals:
        if t.name == term:
            if t.pattern.type == "str":
                return f"'{t.pattern.value}'"
            return {"NAME": "a name", "NUMBER": "a number", "STRING": "a string"}.get(term, term.lower())
    return "end of input" if term == "$END" else term


def _syntax_error(err: UnexpectedInput, text: str, file: str) -> PSMLError:
    parser = _lark()
    if isinstance(err, UnexpectedCharacters):
        ch = text[err.pos_in_stream] if err.pos_in_stream < len(text) else ""
        msg = f"unexpected character {ch!r}"
        if ch == "/" and text.startswith("/*", err.pos_in_stream):
            msg = "unterminated /* comment"
        elif ch == '"':
            msg = 'unterminated string (strings end on the same line with ")'
        return PSMLError(msg, file=file, line=err.line, column=err.column, source=text)
    expected = sorted({_display(t, parser) for t in getattr(err, "expected", ()) or ()})
    exp = ", ".join(expected[:8]) + (" …" if len(expected) > 8 else "")
    if isinstance(err, UnexpectedToken) and err.token.type != "$END":
        tok = err.token
        end = _previous_line_end(text, tok.line, tok.column)
        if "';'" in expected and end is not None:  # the usual cause: a statement left open above
            return PSMLError(f"missing ';' at the end of line {end[0]}", file=file, line=end[0], column=end[1],
                             source=text, hint=f"line {tok.line} starts a new statement")  # fmt: skip
        shown = _display(tok.type, parser)
        msg = f"unexpected {shown}" if shown.startswith("'") else f"unexpected {shown} {str(tok)!r}"
        if str(tok) == "/" and text.startswith("/*", tok.start_pos or 0):
            msg, exp = "unterminated /* comment", ""
        if exp:
            msg += f"; expected {exp}"
        return PSMLError(msg, file=file, line=tok.line, column=tok.column, source=text)
    lines = text.splitlines() or [""]
    msg = "unexpected end of input" + (f"; expected {exp}" if exp else "")
    open_at = _unclosed_brace(text)
    hint = f"the '{{' at line {open_at[0]}, column {open_at[1]} is never closed" if open_at else None
    return PSMLError(msg, file=file, line=len(lines), column=len(lines[-1]) + 1, source=text, hint=hint)


def _unclosed_brace(text: str) -> tuple[int, int] | None:
    """(line, column) of the last ``{`` no ``}`` closes (strings and comments skipped), or None."""
    stack: list[tuple[int, int]] = []
    line, line_start, last = 1, 0, 0  # counted on from the last match: linear in the text
    for m in re.finditer(r'//[^\n]*|/\*.*?(?:\*/|$)|"[^"\n]*"?|[{}]', text, re.S):
        s = m.start()
        if k := text.count("\n", last, s):
            line, line_start = line + k, text.rfind("\n", last, s) + 1
        last = s
        if m.group() == "{":
            stack.append((line, s - line_start + 1))
        elif m.group() == "}" and stack:
            stack.pop()
    return stack[-1] if stack else None


def _previous_line_end(text: str, line: int, column: int) -> tuple[int, int] | None:
    """(line, column) just past the last code before the token at (``line``, ``column``) when it is
    the first on its line (a ``//`` comment left out); None if code comes before it there."""
    lines = text.splitlines()
    if not 1 <= line <= len(lines) or lines[line - 1][: max(column - 1, 0)].strip():
        return None
    for n in range(line - 1, 0, -1):
        code = re.sub(r"//.*", "", lines[n - 1]).rstrip()
        if code.strip():
            return n, len(code) + 1
    return None


def _check_nesting(text: str, file: str) -> None:
    """Reject absurd bracket nesting before the parser sees it (cheap, positioned)."""
    depth, line, col = 0, 1, 0
    for ch in text:
        col += 1
        if ch == "\n":
            line, col = line + 1, 0
        elif ch in "({[":
            depth += 1
            if depth > MAX_NESTING:
                raise PSMLError(
                    f"nesting deeper than {MAX_NESTING} brackets",
                    file=file, line=line, column=col, source=text,
                    hint="split the expression into local variables",
                )  # fmt: skip
        elif ch in ")}]":
            depth = max(0, depth - 1)


def _children(node) -> tuple:
    if isinstance(node, (ast.Unary,)):
        return (node.operand,)
    if isinstance(node, ast.Binary):
        return (node.left, node.right)
    if isinstance(node, ast.Cond):
        return (node.test, node.then, node.other)
    if isinstance(node, (ast.Call, ast.Successor)):
        return node.args
    if isinstance(node, ast.ListExpr):
        return node.items
    if isinstance(node, ast.Assign):
        return (node.expr,)
    if isinstance(node, ast.If):
        return (node.test, *node.then, *node.other)
    if isinstance(node, ast.For):
        return (node.init, node.test, node.update, *node.body)
    if isinstance(node, ast.RulesBlock):
        return node.rules
    if isinstance(node, ast.Rule):
        cond = () if node.condition is None else (node.condition,)
        return (*cond, *node.modifiers, *(node.successors or ()))
    return ()


def _scan_method(method: ast.Method, text: str, file: str) -> ast.Method:
    """Collect the @-bound names of a method and bound its nesting depth (iteratively)."""
    names: set[str] = set()
    stack = [(s, 1) for s in method.body]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_NESTING:
            line, col = node.pos
            raise PSMLError(
                f"expression or statement nested deeper than {MAX_NESTING} levels",
                file=file, line=line, column=col, source=text,
                hint="split it into local variables or smaller methods",
            )  # fmt: skip
        if isinstance(node, ast.Param):
            names.add(node.name)
        stack.extend((c, depth + 1) for c in _children(node))
    return ast.Method(method.name, method.params, method.body, method.pos, frozenset(names))


def param_refs(program: ast.Program) -> list[ast.Param]:
    """Every ``@name`` in the program's methods, in source order (iteratively, as the scan)."""
    stack = [s for g in program.grammars for m in g.methods for s in m.body]
    out = []
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Param):
            out.append(node)
        stack.extend(_children(node))
    return sorted(out, key=lambda p: p.pos)


def normalize_source(text: str) -> str:
    """Drop a UTF-8 byte-order mark and make every line end "\\n" (CR LF and a lone CR, as old
    Mac editors write, included), so that line and column numbers match what an editor shows."""
    return text.removeprefix("\ufeff").replace("\r\n", "\n").replace("\r", "\n")


def parse(text: str | bytes, file: str = "<string>") -> ast.Program:
    """Parse PSML source into an :class:`ast.Program`.

    Raises
    ------
    PSMLError
        For any text that is not a valid program, with file, line, column and a caret.
    """
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as e:
            raise PSMLError(
                f"not UTF-8 text (byte {e.start})", file=file, hint="save the grammar as UTF-8"
            ) from None
    text = normalize_source(text)
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise PSMLError("NUL byte in source", file=file, line=line, column=1, source=text)
    _check_nesting(text, file)
    try:
        tree = _lark().parse(text)
    except UnexpectedEOF as e:
        raise _syntax_error(e, text, file) from None
    except UnexpectedInput as e:
        raise _syntax_error(e, text, file) from None
    except RecursionError:
        raise PSMLError("program nested too deeply to parse", file=file) from None
    try:
        grammars = _ToAst().transform(tree)
    except RecursionError:
        raise PSMLError("program nested too deeply to parse", file=file) from None
    out = []
    for g in grammars:
        methods = tuple(_scan_method(m, text, file) for m in g.methods)
        out.append(ast.Grammar(g.name, g.fields, methods, g.pos))
    return ast.Program(tuple(out), file, text)


__all__ = ["Token", "parse"]
