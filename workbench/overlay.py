"""Images for people: coloured label maps, overlays on the photograph, cost heat maps."""

from __future__ import annotations

import numpy as np
from PIL import Image

from .palette import label_palette


def colorize(label_map: np.ndarray, labels) -> np.ndarray:
    """(H, W, 3) uint8 colours of a label map."""
    return label_palette(labels)[label_map]


def label_image(label_map: np.ndarray, labels) -> Image.Image:
    """A palette PNG: pixel values stay label indices (DESIGN.md), viewers show colours."""
    im = Image.fromarray(label_map.astype(np.uint8), mode="P")
    im.putpalette(label_palette(labels).ravel().tolist())
    return im


def overlay(image: np.ndarray, label_map: np.ndarray, labels, alpha: float = 0.5) -> np.ndarray:
    """The label map's colours blended over the photograph (background left untinted)."""
    col = colorize(label_map, labels).astype(np.float32)
    img = image[..., :3].astype(np.float32)
    a = np.where(label_map[..., None] == 0, 0.0, alpha)
    return np.clip(img * (1 - a) + col * a, 0, 255).astype(np.uint8)


def mask_overlay(image: np.ndarray, mask: np.ndarray, color=(255, 60, 60), alpha=0.6) -> np.ndarray:
    img = image[..., :3].astype(np.float32)
    a = mask[..., None] * alpha
    return np.clip(img * (1 - a) + np.asarray(color, np.float32) * a, 0, 255).astype(np.uint8)


def heat(cost: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 heat map of a per-pixel cost (black = 0, yellow = high)."""
    vmax = float(vmax if vmax is not None else max(float(cost.max()), 1e-9))
    t = np.clip(cost / vmax, 0, 1)
    rgb = np.stack([np.clip(3 * t, 0, 1), np.clip(3 * t - 1, 0, 1), np.clip(3 * t - 2, 0, 1)], -1)
    return (rgb * 255).astype(np.uint8)
