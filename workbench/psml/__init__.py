"""PSML: parse a grammar, derive a labelled Model (PSML.md is the contract)."""

from .errors import PSMLError, PSMLWarning
from .grammar import Grammar, load_grammar
from .interp import Derivation, DerivationCancelled, Limits
from .parser import parse
from .properties import (
    Parameter,
    ParameterSet,
    Properties,
    format_properties,
    parse_properties,
    read_properties,
    write_properties,
)

__all__ = [
    "Derivation", "DerivationCancelled", "Grammar", "Limits", "PSMLError", "PSMLWarning", "Parameter", "ParameterSet",
    "Properties", "format_properties", "load_grammar", "parse", "parse_properties",
    "read_properties", "write_properties",
]  # fmt: skip
