"""A loaded grammar: program + interpreter + its parameter set θg. The first pipeline box."""

from __future__ import annotations

import difflib
import os
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..io import MAX_TEXT_BYTES, read_bytes_limited
from ..model import MAX_LABELS, Model, ModelBatch
from . import ast
from .errors import PSMLError, PSMLWarning
from .interp import Derivation, Interpreter, Limits
from .parser import param_refs, parse
from .properties import META_SUFFIXES, ParameterSet, Properties, make_parameter, read_properties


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
    roots : tuple of paths
        Folders besides the grammar's own that ``useattributes`` files may come from (a scene's).

    A Grammar is immutable: ``derive`` may be called from several threads at once.
    """

    def __init__(self, program_text: str, file: str = "<string>", *,
                 properties: Properties | None = None, limits: Limits | None = None,
                 base_dir: str | os.PathLike | None = None, roots: tuple = ()) -> None:  # fmt: skip
        self.file = file
        self.program = parse(program_text, file)
        self.source = self.program.source  # BOM dropped, line endings made "\n"
        base = base_dir if base_dir is not None else (
            Path(file).resolve().parent if not file.startswith("<") else Path.cwd())  # fmt: skip
        self.interpreter = Interpreter(self.program, limits=limits, base_dir=base, roots=roots)
        self.overlay = properties
        self.roots = tuple(roots)
        self._parameters_lock = threading.Lock()
        self._parameters: ParameterSet | None = None

    def __reduce__(self):  # to worker processes: the text and its settings, parsed again there
        kw = {"properties": self.overlay, "limits": self.interpreter.limits,
              "base_dir": self.interpreter.base_dir, "roots": self.roots}  # fmt: skip
        return _rebuild, (self.source, self.file, kw)

    def with_source(self, program_text: str, *, limits: Limits | None = None) -> Grammar:
        """The same file, properties layer and folders with new PSML text (the browser's Apply)."""
        return Grammar(program_text, self.file, properties=self.overlay, limits=limits,
                       base_dir=self.interpreter.base_dir, roots=self.roots)  # fmt: skip

    @classmethod
    def from_file(cls, path: str | os.PathLike, properties: str | os.PathLike | Properties | None = None,
                  limits: Limits | None = None, roots: tuple = ()) -> Grammar:  # fmt: skip
        path = Path(path)
        text = read_bytes_limited(path, MAX_TEXT_BYTES, "grammar")
        if properties is not None and not isinstance(properties, Properties):
            properties = read_properties(properties)
        return cls(text, str(path), properties=properties, limits=limits, roots=roots)

    def derivation(self, values: Mapping[str, float] | None = None, *,
                   cancel: threading.Event | None = None) -> Derivation:  # fmt: skip
        """Full derivation (model, parameters read, warnings, trace); a set ``cancel`` event
        stops it with :class:`~workbench.psml.interp.DerivationCancelled`."""
        try:
            return self.interpreter.derive(values, self.overlay, cancel=cancel)
        except RecursionError:
            raise PSMLError("derivation nested too deeply", file=self.file) from None

    def derive(self, values: Mapping[str, float] | None = None) -> Model:
        """θg (full name → value; missing names keep their properties value) → Model."""
        return self.derivation(values).model

    def derive_many(self, values: np.ndarray | Sequence[Mapping[str, float]]) -> list[Model]:
        """Many θg at once: a (K, M) array in :attr:`parameters` order, or K mappings → K models,
        each bit-for-bit what :meth:`derive` gives. All θ share one walk of the grammar with
        vectorised numbers (:mod:`workbench.psml.batch`); where their discrete choices (repeat
        counts, conditions, vanishing pieces) differ, the walk forks at that shape."""
        if isinstance(values, np.ndarray) or (len(values) and not isinstance(values[0], Mapping)):
            arr = np.atleast_2d(np.asarray(values, dtype=np.float64))
            values = [self.parameters.as_dict(row) for row in arr]
        return list(self.derive_models(values))

    def derive_models(self, values: Sequence[Mapping[str, float]]) -> ModelBatch:
        """:meth:`derive_many` as a :class:`~workbench.model.ModelBatch`: the same numbers kept
        as arrays per group of θ, which the renderer draws without building the models."""
        from .batch import derive_models

        try:
            return derive_models(self.interpreter, values, self.overlay)
        except RecursionError:
            raise PSMLError("derivation nested too deeply", file=self.file) from None

    def check(self, *, cancel: threading.Event | None = None) -> Derivation:
        """Derive at the properties' values and read θg's bounds (any error surfaces here, at
        once): what ``workbench check`` and the browser's Apply do first."""
        d = self.derivation(cancel=cancel)
        d.warnings.extend(_unread(self.program, d.params))
        if len(d.model.labels) > MAX_LABELS:  # a grammar may, but no scene, render or synth can hold it
            d.warnings.append(PSMLWarning(
                f"the model at the properties' values has {len(d.model.labels)} labels; a scene, a render and "
                f"synth hold at most {MAX_LABELS} besides background (label maps are 8-bit, 255 is "
                "unlabelled): merge labels to use it in one", self.file, None, None))  # fmt: skip
        if self.overlay is not None:
            d.warnings.extend(unused_keys(self.overlay, d.params))
        params = ParameterSet(tuple(
            make_parameter(name, use.value, *use.layers, anchor=use.anchor) for name, use in d.params.items()
        ))  # fmt: skip
        with self._parameters_lock:
            if self._parameters is None:
                self._parameters = params
        return d

    @property
    def parameters(self) -> ParameterSet:
        """θg as read by a derivation at the properties' values, in order of first use."""
        if self._parameters is None:  # computed once; two threads asking first both get equal sets
            self.check()
        return self._parameters

    @property
    def labels(self) -> tuple[str, ...]:
        return self.derive().labels


def _unread(program: ast.Program, read) -> list[PSMLWarning]:
    """A warning at each ``@name`` the derivation at the properties' values never read: θg is what
    that derivation reads, so such a name is no parameter (read only in a branch the defaults do
    not take), and neither a fit nor a slider can move it."""
    out, seen = [], set()
    for node in param_refs(program):
        if (node.name not in seen
                and not any(full == node.name or full.endswith("." + node.name) for full in read)):  # fmt: skip
            seen.add(node.name)
            out.append(PSMLWarning(f"@{node.name} is not read at the properties' values (its rule or branch does "
                                   "not apply there), so it is not a parameter: no fit or slider can move it; read "
                                   "it where every derivation passes (e.g. a local of the method) or change the "
                                   "defaults", program.file, *node.pos))  # fmt: skip
    return out


def unused_keys(layer: Properties, read) -> list[PSMLWarning]:
    """A warning at each key of a properties layer (``--properties``, a truth file) that no
    parameter the derivation read is named by: a misspelt name would otherwise change nothing,
    silently."""
    out = []
    for key in layer.keys():  # noqa: SIM118 (a Properties, not a dict)
        suffix = next((m for m in META_SUFFIXES if key.endswith(m)), "")
        name = key[: len(key) - len(suffix)]
        if name not in read:
            close = difflib.get_close_matches(name, list(read), 1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            out.append(PSMLWarning(f"{key!r} is no parameter this grammar reads, so it changes nothing{hint}",
                                   layer.file, *layer.positions.get(key, (None, None))))  # fmt: skip
    return out


def _rebuild(source: str, file: str, kw: dict) -> Grammar:
    return Grammar(source, file, **kw)


def load_grammar(path: str | os.PathLike, properties=None, limits: Limits | None = None,
                 roots: tuple = ()) -> Grammar:  # fmt: skip
    """Read a ``.psml`` file (and optionally a properties layer over its own files)."""
    return Grammar.from_file(path, properties, limits, roots)
