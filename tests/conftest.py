import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

ROOT = Path(__file__).resolve().parent.parent
GRAMMARS = ROOT / "grammars"
DATASETS = ROOT / "datasets"
