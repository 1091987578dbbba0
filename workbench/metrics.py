"""Segmentation scores against a ground-truth label map (255 = unlabelled, left out)."""

from __future__ import annotations

import numpy as np


def confusion(pred: np.ndarray, truth: np.ndarray, n: int) -> np.ndarray:
    """(n, n + 1) counts: rows truth, columns prediction; the last column counts pixels the
    prediction leaves without a class (255, or any value ≥ n) — misses, never another class.
    Pixels whose truth is unlabelled (255, or ≥ n) are left out."""
    t = truth.ravel().astype(np.int64)
    p = pred.ravel().astype(np.int64)
    keep = t < n
    p = np.where(p < n, p, n)[keep]
    return np.bincount(t[keep] * (n + 1) + p, minlength=n * (n + 1)).reshape(n, n + 1)


def scores_from_confusion(cm: np.ndarray, labels) -> dict:
    """Pixel accuracy, mean IoU over the classes present in the truth, recall per class."""
    n = cm.shape[0]
    total = cm.sum()
    tp = np.diag(cm[:, :n])
    truth_k = cm.sum(1)
    pred_k = cm[:, :n].sum(0)
    present = truth_k > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        per_acc = tp / truth_k
        iou = tp / (pred_k + truth_k - tp)
    return {
        "pixel_accuracy": float(tp.sum() / total) if total else 0.0,
        "mean_iou": float(np.mean(iou[present])) if present.any() else 0.0,
        "per_class": {lab: float(per_acc[k]) for k, lab in enumerate(labels) if present[k]},
    }


def segmentation_scores(pred: np.ndarray, truth: np.ndarray, labels) -> dict:
    """Pixel accuracy, mean IoU over the classes present, accuracy per class."""
    return scores_from_confusion(confusion(pred, truth, len(labels)), labels)
