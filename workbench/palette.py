"""Label colours: one fixed, readable colour per label (background black)."""

from __future__ import annotations

_NAMED = {
    "background": (0.0, 0.0, 0.0), "wall": (0.85, 0.75, 0.55), "window": (0.2, 0.45, 0.85),
    "door": (0.55, 0.27, 0.07), "roof": (0.75, 0.2, 0.15), "sky": (0.55, 0.8, 0.95),
    "balcony": (0.6, 0.3, 0.7), "shop": (0.95, 0.6, 0.1),
}  # fmt: skip
_CYCLE = [
    (0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
    (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
]  # fmt: skip


def label_colors(labels) -> dict[str, tuple[float, float, float]]:
    """Colour (0–1 RGB) per label; known facade labels keep their usual colours."""
    out, k = {}, 0
    for lab in labels:
        if lab in _NAMED:
            out[lab] = _NAMED[lab]
        else:
            out[lab] = _CYCLE[k % len(_CYCLE)]
            k += 1
    return out


def label_palette(labels) -> np.ndarray:  # noqa: F821
    """(256, 3) uint8 palette for a label map (index k → colour of labels[k]; 255 grey)."""
    import numpy as np

    pal = np.full((256, 3), 128, np.uint8)
    for i, c in enumerate(label_colors(labels).values()):
        pal[i] = np.round(np.asarray(c) * 255)
    return pal
