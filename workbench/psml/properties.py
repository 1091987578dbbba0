"""Java ``.properties`` files and the parameter vector θg they define.

A parameter ``K`` may carry metadata as plain keys: ``K.min``, ``K.max`` (default ``[v/2, 2v]``
for v > 0, else ``[v-1, v+1]``), ``K.step`` (default (max-min)/1000) and ``K.fixed = true``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import PSMLError

META_SUFFIXES = (".min", ".max", ".step", ".fixed")


@dataclass(frozen=True)
class Properties:
    """Key → string value, with the (line, column) each value came from."""

    values: dict[str, str]
    positions: dict[str, tuple[int, int]] = field(default_factory=dict)
    file: str = "<properties>"
    source: str = field(default="", repr=False)

    def __contains__(self, key: str) -> bool:
        return key in self.values

    def keys(self) -> Iterable[str]:
        return self.values.keys()

    def number(self, key: str) -> float:
        """The value of ``key`` as a float, or a positioned error."""
        raw = self.values[key]
        # Python's float() also takes 1_0 and non-ASCII digits; a properties number is plain ASCII
        value = float(raw) if _NUMBER.fullmatch(raw.strip()) else float("nan")
        if not np.isfinite(value):
            raise self.error(key, f"value of {key!r} is not a finite number: {raw!r}")
        return value

    def boolean(self, key: str) -> bool:
        """``true`` or ``false`` (any case), or a positioned error: PSML names only ``true``, and a
        ``yes`` read as true would fix a parameter the author may have meant otherwise."""
        raw = self.values[key].strip().lower()
        if raw in ("true", "false"):
            return raw == "true"
        raise self.error(key, f"value of {key!r} must be true or false, got {self.values[key]!r}")

    def error(self, key: str, message: str, hint: str | None = None) -> PSMLError:
        """A :class:`PSMLError` at ``key``'s line in this file."""
        line, col = self.positions.get(key, (None, None))
        return PSMLError(message, file=self.file, line=line, column=col, source=self.source, hint=hint)


_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


_ESCAPES = {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}


def _logical_lines(text: str):
    """Yield (line_no, text) of logical lines, joining ``\\`` continuations."""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        start, buf = i + 1, lines[i].lstrip()
        while _continues(buf) and i + 1 < len(lines):
            i += 1
            buf = buf[:-1] + lines[i].lstrip()
        if _continues(buf):
            buf = buf[:-1]
        yield start, buf, len(lines[start - 1]) - len(lines[start - 1].lstrip())
        i += 1


def _continues(s: str) -> bool:
    n = len(s) - len(s.rstrip("\\"))
    return n % 2 == 1


def _unescape(s: str) -> str:
    out, i = [], 0
    while i < len(s):
        ch = s[i]
        if ch == "\\" and i + 1 < len(s):
            nxt = s[i + 1]
            if nxt == "u" and i + 6 <= len(s):
                try:
                    out.append(chr(int(s[i + 2 : i + 6], 16)))
                    i += 6
                    continue
                except ValueError:
                    pass
            out.append(_ESCAPES.get(nxt, nxt))
            i += 2
        else:
            out.append(ch)
            i += 1
    return "".join(out)


def _split_key(line: str) -> tuple[str, str, int]:
    """Split a logical line into (raw key, raw value, value offset)."""
    i = 0
    while i < len(line):
        ch = line[i]
        if ch == "\\":
            i += 2
            continue
        if ch in "=: \t\f":
            break
        i += 1
    key = line[:i]
    j = i
    while j < len(line) and line[j] in " \t\f":
        j += 1
    if j < len(line) and line[j] in "=:":
        j += 1
        while j < len(line) and line[j] in " \t\f":
            j += 1
    return key, line[j:], j


def parse_properties(text: str, file: str = "<properties>") -> Properties:
    """Parse Java ``.properties`` text (``=``, ``:`` or space separators; ``#``/``!`` comments)."""
    text = text.removeprefix("\ufeff")
    values: dict[str, str] = {}
    positions: dict[str, tuple[int, int]] = {}
    for line_no, line, indent in _logical_lines(text):
        if not line or line[0] in "#!":
            continue
        raw_key, raw_value, offset = _split_key(line)
        key = _unescape(raw_key)
        if key in values:  # Java keeps the last silently; a repeated θ is more often a mistake
            raise PSMLError(f"key {key!r} is defined twice (first at line {positions[key][0]})",
                            file=file, line=line_no, column=indent + 1, source=text,
                            hint="keep one line per key")  # fmt: skip
        values[key] = _unescape(raw_value).rstrip()
        positions[key] = (line_no, indent + offset + 1)
    return Properties(values, positions, file, text)


def read_properties(path: str | os.PathLike) -> Properties:
    """Read a ``.properties`` file (UTF-8, at most 1 MiB); any problem is a :class:`PSMLError`."""
    from ..io import MAX_TEXT_BYTES, read_bytes_limited

    data = read_bytes_limited(path, MAX_TEXT_BYTES, "properties")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise PSMLError(f"not UTF-8 text (byte {e.start})", file=str(path),
                        hint="save the properties file as UTF-8") from None  # fmt: skip
    return parse_properties(text, str(path))


def _escape_key(key: str) -> str:
    out = []
    for c in key:
        if c in "=: \\#!":
            out.append("\\" + c)
        elif c in "\t\n\r\f":  # a key may hold them (``\n`` in the file): write them back escaped
            out.append({"\t": "\\t", "\n": "\\n", "\r": "\\r", "\f": "\\f"}[c])
        else:
            out.append(c)
    return "".join(out)


def format_number(v: float) -> str:
    return repr(float(v)) if not float(v).is_integer() else str(int(v)) if abs(v) < 1e15 else repr(v)


@dataclass(frozen=True)
class Parameter:
    """One grammar parameter: full name, value, bounds, slider step and whether it is fixed."""

    name: str
    value: float
    min: float
    max: float
    step: float
    fixed: bool = False

    def as_dict(self) -> dict:
        return {
            "name": self.name, "value": self.value, "min": self.min, "max": self.max,
            "step": self.step, "fixed": self.fixed,
        }  # fmt: skip


def make_parameter(name: str, value: float, *layers: Properties, anchor: float | None = None) -> Parameter:
    """Build a :class:`Parameter` from metadata keys found in ``layers`` (first wins).

    Default bounds are computed from ``anchor`` (the grammar's own value) when given, so a
    scene's starting guess and its truth share one parameter space.
    """
    a = value if anchor is None else anchor

    def meta(suffix: str):
        for props in layers:
            if name + suffix in props:
                return props, name + suffix
        return None

    lo = hi = None
    if m := meta(".min"):
        lo = m[0].number(m[1])
    if m := meta(".max"):
        hi = m[0].number(m[1])
    if lo is None:
        lo = min(a / 2 if a > 0 else a - 1, value)
    if hi is None:
        hi = max(a * 2 if a > 0 else a + 1, value)
    if hi < lo:
        props, key = meta(".max") or meta(".min")
        raise props.error(key, f"{name}: max {hi} is below min {lo}")
    if not np.isfinite(hi - lo) or max(abs(lo), abs(hi)) > 1e12:
        msg = f"{name}: bounds [{format_number(lo)}, {format_number(hi)}] are beyond ±1e12"
        src = next((p for p in layers if name in p), None)
        raise src.error(name, msg) if src else PSMLError(msg)
    if not lo <= value <= hi:  # only explicit bounds can miss: default ones take the value in
        msg = (f"{name} = {format_number(value)} lies outside its own bounds "
               f"[{format_number(lo)}, {format_number(hi)}]")
        hint = f"move the value inside, or widen {name}.min / {name}.max"
        src = next((p for p in layers if name in p), None)
        raise src.error(name, msg, hint) if src else PSMLError(msg, file="<properties>", hint=hint)
    # the default step to 12 digits: (2.6 − 0.5) / 1000 is 0.0021000000000000003, which a
    # written properties file kept as is
    step = float(f"{(hi - lo) / 1000:.12g}") if not (m := meta(".step")) else m[0].number(m[1])
    if m and step <= 0:
        raise m[0].error(m[1], f"{m[1]} must be > 0, got {format_number(step)}")
    step = step or 1e-3
    fixed = m[0].boolean(m[1]) if (m := meta(".fixed")) else False
    return Parameter(name, float(value), float(lo), float(hi), float(step), fixed)


@dataclass(frozen=True)
class ParameterSet:
    """θg as vectors: names, values, bounds, steps and the fixed mask, in a stable order."""

    params: tuple[Parameter, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def values(self) -> np.ndarray:
        return np.array([p.value for p in self.params], dtype=np.float64)

    @property
    def lower(self) -> np.ndarray:
        return np.array([p.min for p in self.params], dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return np.array([p.max for p in self.params], dtype=np.float64)

    @property
    def steps(self) -> np.ndarray:
        return np.array([p.step for p in self.params], dtype=np.float64)

    @property
    def free(self) -> np.ndarray:
        """Boolean mask of the parameters an optimizer may move."""
        return np.array([not p.fixed for p in self.params], dtype=bool)

    def __len__(self) -> int:
        return len(self.params)

    def __getitem__(self, name: str) -> Parameter:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)

    def as_dict(self, values: np.ndarray | None = None) -> dict[str, float]:
        vals = self.values if values is None else np.asarray(values, dtype=np.float64)
        return {p.name: float(v) for p, v in zip(self.params, vals)}

    def holding(self, names: Collection[str]) -> ParameterSet:
        """A copy with the parameters ``names`` fixed too (as ``KEY.fixed = true`` fixes one)."""
        unknown = set(names) - set(self.names)
        if unknown:
            raise KeyError(f"unknown parameter(s) to fix: {', '.join(sorted(unknown))}")
        return ParameterSet(tuple(replace(p, fixed=p.fixed or p.name in names) for p in self.params))

    def with_values(self, values: np.ndarray | Mapping[str, float]) -> ParameterSet:
        """A copy with new values (a vector in order, or a name → value mapping)."""
        if isinstance(values, Mapping):
            unknown = set(values) - set(self.names)
            if unknown:
                raise KeyError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
            vals = [values.get(p.name, p.value) for p in self.params]
        else:
            vals = np.asarray(values, dtype=np.float64).reshape(-1)
            if vals.shape != (len(self),):
                raise ValueError(f"values must have shape ({len(self)},), got {vals.shape}")
        return ParameterSet(
            tuple(
                Parameter(p.name, float(v), p.min, p.max, p.step, p.fixed) for p, v in zip(self.params, vals)
            )
        )

    def clip(self, values: np.ndarray) -> np.ndarray:
        return np.clip(values, self.lower, self.upper)

    def to_unit(self, values: np.ndarray) -> np.ndarray:
        """Map values to [0, 1] by the bounds (the scale every optimizer works in)."""
        span = np.where(self.upper > self.lower, self.upper - self.lower, 1.0)
        return (np.asarray(values) - self.lower) / span

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        span = np.where(self.upper > self.lower, self.upper - self.lower, 1.0)
        return self.lower + np.asarray(u) * span


def format_properties(params: ParameterSet, header: str | None = None) -> str:
    """Properties text with every parameter's value and metadata (readable back exactly)."""
    from ..io import printable  # a path in the header may hold bytes that are not UTF-8

    lines = [f"# {h}" for h in printable(header or "").splitlines()]
    for p in params.params:
        key = _escape_key(p.name)
        lines.append(f"{key} = {format_number(p.value)}")
        lines.append(f"{key}.min = {format_number(p.min)}")
        lines.append(f"{key}.max = {format_number(p.max)}")
        lines.append(f"{key}.step = {format_number(p.step)}")
        if p.fixed:
            lines.append(f"{key}.fixed = true")
    return "\n".join(lines) + "\n"


def write_properties(path: str | os.PathLike, params: ParameterSet, header: str | None = None):
    """Write ``params`` as a properties file atomically (a partial file never appears)."""
    from ..io import write_text_atomic

    write_text_atomic(path, format_properties(params, header))
