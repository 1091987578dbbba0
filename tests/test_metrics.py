"""Segmentation scores, worked out by hand."""

import numpy as np
import pytest

from workbench.metrics import confusion, segmentation_scores


def test_an_unlabelled_prediction_is_a_miss_never_the_last_class():
    truth = np.array([[0, 0, 1, 2], [2, 2, 255, 1]], np.uint8)
    pred = np.array([[0, 255, 1, 255], [2, 1, 2, 1]], np.uint8)
    cm = confusion(pred, truth, 3)
    # rows truth 0..2, columns prediction 0..2 and "none"; the 255-truth pixel is left out
    np.testing.assert_array_equal(cm, [[1, 0, 0, 1], [0, 2, 0, 0], [0, 1, 1, 1]])
    s = segmentation_scores(pred, truth, ("a", "b", "c"))
    assert s["pixel_accuracy"] == pytest.approx(4 / 7)
    assert s["per_class"] == pytest.approx({"a": 1 / 2, "b": 1.0, "c": 1 / 3})
    # IoU: a 1/(1+2-1), b 2/(3+2-2), c 1/(1+3-1)
    assert s["mean_iou"] == pytest.approx(np.mean([1 / 2, 2 / 3, 1 / 3]))
