"""The rendering box: (Model, Camera) → label map, one pass for all labels with occlusion.

Any object with :class:`LabelRenderer`'s ``render`` signature can replace the pyrender backend
(an EGL context on a GPU, a CPU rasteriser, …).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..camera import Camera
from ..model import Model


class LabelRenderer(Protocol):
    """What the objective needs. A renderer may also offer ``render_models(models, cameras,
    label_ids) -> (K, H, W)`` (a batch in one pass; :class:`Objective` uses it for
    ``energies``) and ``render_ids`` (terminal ids and depth, for the exact gradient)."""

    def render(self, model: Model, camera: Camera, label_ids: dict[str, int]) -> np.ndarray:
        """Label map (H, W) uint8: ``label_ids[label]`` where a visible terminal is nearest,
        0 (background) where none is. Void terminals are never drawn."""
        ...


def masks(label_map: np.ndarray, labels: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Per-label boolean masks (H, W) from a label map (index k ↔ ``labels[k]``)."""
    return {lab: label_map == k for k, lab in enumerate(labels)}


BACKENDS = ("gl", "pyrender")


def default_renderer(backend: str = "gl") -> LabelRenderer:
    """A fresh renderer: ``"gl"`` (one draw call a frame, batches in one pass; the default, ~3× faster)
    or ``"pyrender"`` (a pyrender scene render, the reference it is tested against)."""
    if backend == "gl":
        from .gl_backend import GLLabelRenderer

        return GLLabelRenderer()
    if backend == "pyrender":
        from .pyrender_backend import PyrenderLabelRenderer

        return PyrenderLabelRenderer()
    raise ValueError(f"unknown renderer {backend!r}; choose one of {', '.join(BACKENDS)}")


__all__ = ["BACKENDS", "LabelRenderer", "default_renderer", "masks"]
