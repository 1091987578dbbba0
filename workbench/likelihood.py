"""The likelihood box: per-label images P(D(x,y) | L) → a −log p cost volume (paper III-D1)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from skimage.filters import gaussian
from skimage.transform import resize

from .io import MAX_COST_VALUES, MAX_IMAGE_BYTES, gray01, open_image, read_bytes_limited
from .psml.errors import PSMLError

EPS = 1e-3  # p is clipped below at EPS, so one wrong pixel costs at most −log(EPS) ≈ 6.9


@dataclass(frozen=True, eq=False)
class Likelihood:
    """Cost volume for a label order (``background`` first).

    Attributes
    ----------
    labels : tuple of str
        Label k ↔ ``cost[k]``.
    prob : (L, H, W) float32
        Blurred likelihoods in [EPS, 1].
    cost : (L, H, W) float32
        ``−log(prob)``, what the energy sums.
    """

    labels: tuple[str, ...]
    prob: np.ndarray
    cost: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.cost.shape[1:]

    def argmax(self) -> np.ndarray:
        """Label map (H, W) uint8 of the most likely label per pixel (the classifier alone)."""
        return np.argmax(self.prob, axis=0).astype(np.uint8)

    def reordered(self, labels) -> Likelihood:
        """The same likelihoods with the layers in ``labels`` order (the same label set)."""
        labels = tuple(labels)
        if labels == self.labels:
            return self
        k = [self.labels.index(lab) for lab in labels]
        return Likelihood(labels, self.prob[k], self.cost[k])

    def resized(self, height: int, width: int) -> Likelihood:
        """The same likelihoods at another resolution (area-averaged p, then −log)."""
        if (height, width) == self.shape:
            return self
        p = resize(self.prob, (len(self.labels), height, width), order=1, anti_aliasing=True,
                   preserve_range=True).astype(np.float32)  # fmt: skip
        return from_probabilities(p, self.labels, blur_sigma=0.0)


def from_probabilities(prob: np.ndarray, labels, *, blur_sigma: float = 0.0,
                       eps: float = EPS) -> Likelihood:  # fmt: skip
    """Build a :class:`Likelihood` from probabilities (L, H, W) in [0, 1]."""
    prob = np.asarray(prob, dtype=np.float32)
    labels = tuple(labels)
    if prob.ndim != 3 or prob.shape[0] != len(labels):
        raise ValueError(f"prob must have shape ({len(labels)}, H, W), got {prob.shape}")
    if blur_sigma > 0:
        prob = np.stack([gaussian(p, sigma=blur_sigma, mode="nearest", preserve_range=True)
                         for p in prob]).astype(np.float32)  # fmt: skip
    prob = np.clip(prob, eps, 1.0)
    return Likelihood(labels, prob, -np.log(prob))


def load_likelihoods(paths: Mapping[str, str | os.PathLike], *, width: int, height: int,
                     blur_sigma: float = 0.0, eps: float = EPS) -> Likelihood:  # fmt: skip
    """Read one gray-scale image per label (white = likely; any mode :func:`~workbench.io.gray01`
    reads), check sizes, blur, clip, −log."""
    if width * height * len(paths) > MAX_COST_VALUES:  # before any image is decoded
        first = str(Path(next(iter(paths.values()))))
        raise PSMLError(
            f"{len(paths)} likelihood images of {width}×{height} make a cost volume of "
            f"{width * height * len(paths):,} values, more than the {MAX_COST_VALUES:,} allowed",
            file=first, hint="use a smaller camera (width, height) or fewer labels")  # fmt: skip
    layers = []
    for label, path in paths.items():
        im = open_image(read_bytes_limited(path, MAX_IMAGE_BYTES, "likelihood image"), str(Path(path)))
        if im.size != (width, height):
            raise PSMLError(
                f"likelihood image for {label!r} is {im.size[0]}×{im.size[1]}, "
                f"the camera is {width}×{height}", file=str(Path(path)),
                hint="likelihood images must match the camera's width and height")  # fmt: skip
        layers.append(gray01(im, str(Path(path))))
    return from_probabilities(np.stack(layers), tuple(paths), blur_sigma=blur_sigma, eps=eps)
