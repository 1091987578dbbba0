"""The energy box, paper eq. (3)–(5): E(θg) = Σ_L Σ_{(x,y) ∈ R_L} −log p(x, y | L).

Pure array functions. One gather over the pixels scores every label at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .likelihood import Likelihood


@dataclass(frozen=True)
class EnergyReport:
    """Total energy, its part per label and the pixel count per label."""

    total: float
    per_label: dict[str, float]
    pixels: dict[str, int]

    @property
    def mean(self) -> float:
        n = sum(self.pixels.values())
        return self.total / n if n else 0.0

    def as_dict(self) -> dict:
        return {"energy": self.total, "per_label": self.per_label, "pixels": self.pixels}


class EnergyFunction:
    """Scores label maps against one cost volume; keeps the gather indices between calls."""

    def __init__(self, likelihood: Likelihood) -> None:
        self.likelihood = likelihood
        L, H, W = likelihood.cost.shape
        # pixel-major (H·W, L): a pixel's L costs sit side by side, so the gather reads memory
        # almost in order (2× faster than indexing the label-major volume)
        self._flat = np.ascontiguousarray(likelihood.cost.reshape(L, H * W).T).ravel()
        self._base = np.arange(H * W, dtype=np.int32 if H * W * L < 2**31 else np.int64) * L

    def gather(self, label_map: np.ndarray) -> np.ndarray:
        """Per-pixel cost (H·W,) under ``label_map`` (H, W) of label indices."""
        if label_map.shape != self.likelihood.shape:
            raise ValueError(f"label map {label_map.shape} != likelihood {self.likelihood.shape}")
        return np.take(self._flat, self._base + label_map.ravel())

    def total(self, label_map: np.ndarray) -> float:
        return float(self.gather(label_map).sum(dtype=np.float64))

    def total_supersampled(self, label_map: np.ndarray, factor: int) -> float:
        """The area-weighted E of a label map rendered at ``factor`` × ``factor`` the resolution:
        each sub-pixel scored with its pixel's cost, divided by factor² (so 1× pixels' units)."""
        H, W = self.likelihood.shape
        if label_map.shape != (H * factor, W * factor):
            raise ValueError(f"label map {label_map.shape} != {factor}× likelihood {self.likelihood.shape}")
        # a sub-pixel's index is its pixel's base plus its label: one broadcast, no index table
        idx = self._base.reshape(H, 1, W, 1) + label_map.reshape(H, factor, W, factor)
        return float(np.take(self._flat, idx).sum(dtype=np.float64)) / factor**2

    def report(self, label_map: np.ndarray) -> EnergyReport:
        vals = self.gather(label_map)
        idx = label_map.ravel()
        n = len(self.likelihood.labels)
        per = np.bincount(idx, weights=vals, minlength=n)[:n]
        cnt = np.bincount(idx, minlength=n)[:n]
        labels = self.likelihood.labels
        return EnergyReport(float(vals.sum(dtype=np.float64)),
                            {lab: float(per[k]) for k, lab in enumerate(labels)},
                            {lab: int(cnt[k]) for k, lab in enumerate(labels)})  # fmt: skip

    def cost_image(self, label_map: np.ndarray) -> np.ndarray:
        """(H, W) float32 cost of each pixel under ``label_map`` (for display)."""
        return self.gather(label_map).reshape(label_map.shape)


def energy(label_map: np.ndarray, likelihood: Likelihood) -> EnergyReport:
    """Convenience: :meth:`EnergyFunction.report` for one call."""
    return EnergyFunction(likelihood).report(label_map)
