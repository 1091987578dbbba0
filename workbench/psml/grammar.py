"""A loaded grammar: program + interpreter + its parameter set θg. The first pipeline box."""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from pathlib import Path

from ..model import Model
from .errors import PSMLError
from .interp import Derivation, Interpreter, Limits
from .parser import parse
from .properties import ParameterSet, Properties, make_parameter, read_properties


class Grammar:
    """θg → Model. ``derive`` is the only call the rest of the pipeline needs.

    Parameters
    ----------
    program_text : str
        PSML source.
    file : str
        Name used in error messages; relative ``useattributes`` paths resolve beside it.
    properties : Properties, optional
        A layer read before the grammar's own properties files (a scene's θ0).
    """

    def __init__(self, program_text: str, file: str = "<string>", *,
                 properties: Properties | None = None, limits: Limits | None = None,
                 base_dir: str | os.PathLike | None = None) -> None:  # fmt: skip
        self.file = file
        self.source = program_text
        self.program = parse(program_text, file)
        base = base_dir if base_dir is not None else (
            Path(file).resolve().parent if not file.startswith("<") else Path.cwd())  # fmt: skip
        self.interpreter = Interpreter(self.program, limits=limits, base_dir=base)
        self.overlay = properties

    @classmethod
    def from_file(cls, path: str | os.PathLike, properties: str | os.PathLike | Properties | None = None,
                  limits: Limits | None = None) -> Grammar:  # fmt: skip
        path = Path(path)
        try:
            text = path.read_bytes()
        except FileNotFoundError:
            raise PSMLError("grammar file not found", file=str(path)) from None
        except OSError as e:
            raise PSMLError(f"cannot read grammar: {e}", file=str(path)) from None
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as e:
            raise PSMLError(f"not UTF-8 text (byte {e.start})", file=str(path),
                            hint="save the grammar as UTF-8") from None  # fmt: skip
        if properties is not None and not isinstance(properties, Properties):
            properties = read_properties(properties)
        return cls(text, str(path), properties=properties, limits=limits)

    def derivation(self, values: Mapping[str, float] | None = None) -> Derivation:
        """Full derivation (model, parameters read, warnings, trace)."""
        try:
            return self.interpreter.derive(values, self.overlay)
        except RecursionError:
            raise PSMLError("derivation nested too deeply", file=self.file) from None

    def derive(self, values: Mapping[str, float] | None = None) -> Model:
        """θg (full name → value; missing names keep their properties value) → Model."""
        return self.derivation(values).model

    @functools.cached_property
    def parameters(self) -> ParameterSet:
        """θg as read by a derivation at the properties' values, in order of first use."""
        params = self.derivation().params
        return ParameterSet(tuple(
            make_parameter(name, use.value, *use.layers, anchor=use.anchor)
            for name, use in params.items()
        ))  # fmt: skip

    @property
    def labels(self) -> tuple[str, ...]:
        return self.derive().labels


def load_grammar(path: str | os.PathLike, properties=None, limits: Limits | None = None) -> Grammar:
    """Read a ``.psml`` file (and optionally a properties layer over its own files)."""
    return Grammar.from_file(path, properties, limits)
