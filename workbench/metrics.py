"""Segmentation scores against a ground-truth label map (255 = unlabelled, left out)."""

from __future__ import annotations

import numpy as np


def confusion(pred: np.ndarray, truth: np.ndarray, n: int) -> np.ndarray:
    """(n, n) counts: rows truth, columns prediction, unlabelled pixels (255) left out."""
    keep = truth != 255
    t = truth[keep].astype(np.int64)
    p = np.minimum(pred[keep].astype(np.int64), n - 1)
    ok = t < n
    return np.bincount(t[ok] * n + p[ok], minlength=n * n).reshape(n, n)


def scores_from_confusion(cm: np.ndarray, labels) -> dict:
    total = cm.sum()
    tp = np.diag(cm)
    present = cm.sum(1) > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        per_acc = tp / cm.sum(1)
        iou = tp / (cm.sum(0) + cm.sum(1) - tp)
    return {
        "pixel_accuracy": float(tp.sum() / total) if total else 0.0,
        "mean_iou": float(np.nanmean(iou[present])) if present.any() else 0.0,
        "per_class": {lab: float(per_acc[k]) for k, lab in enumerate(labels) if present[k]},
    }


def segmentation_scores(pred: np.ndarray, truth: np.ndarray, labels) -> dict:
    """Pixel accuracy, mean IoU over the classes present, accuracy per class."""
    return scores_from_confusion(confusion(pred, truth, len(labels)), labels)
