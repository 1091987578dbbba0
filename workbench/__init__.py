"""PSML shape-grammar workbench: grammar → model → render → energy → optimizer.

The Python API mirrors the command line::

    from workbench import load_grammar
    model = load_grammar("grammars/building_mass.psml").derive({"building.width": 12})
"""

import os

# pyrender picks its GL platform at import: OSMesa renders without a display (DESIGN.md).
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from .model import Model, Terminal
from .psml import Grammar, Limits, ParameterSet, PSMLError, load_grammar

__all__ = ["Grammar", "Limits", "Model", "PSMLError", "ParameterSet", "Terminal", "load_grammar"]
__version__ = "0.1.0"
