import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
GRAMMARS = ROOT / "grammars"
DATASETS = ROOT / "datasets"


def scribbles_from(truth: np.ndarray, labels, step: int = 9) -> np.ndarray:
    """RGBA strokes: every ``step``-th row of each label's eroded region, in the label's colour."""
    from scipy import ndimage

    from workbench.classify import scribble_palette

    out = np.zeros((*truth.shape, 4), np.uint8)
    pal = scribble_palette(labels)
    rows = np.zeros(truth.shape, bool)
    rows[::step] = True
    for k in range(len(labels)):
        m = ndimage.binary_erosion(truth == k, iterations=3) & rows
        out[m, :3], out[m, 3] = pal[k], 255
    return out
