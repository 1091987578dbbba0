"""Per-instance refinement (workbench/instances.py), checked against boxes drawn by hand and
against direct loops over every box."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from workbench.instances import best_box, refine_instances

LABELS = ("background", "door", "shop", "balcony", "window", "wall", "sky", "roof")
WALL, WINDOW, BALCONY = LABELS.index("wall"), LABELS.index("window"), LABELS.index("balcony")


def likelihood_of(truth: np.ndarray, right: float = 0.8) -> np.ndarray:
    """p(x | L): ``right`` for the label drawn, the rest shared by the others."""
    p = np.full((len(LABELS), *truth.shape), (1 - right) / (len(LABELS) - 1))
    np.put_along_axis(p, truth[None].astype(np.int64), right, 0)
    return p


def box_sum(G, b) -> float:
    r0, r1, c0, c1 = b
    return float(sum(G[r, c] for r in range(r0, r1) for c in range(c0, c1)))  # a direct loop, no integral image


def boxes_within(box, reach, shape):
    h, w = shape
    r0, r1, c0, c1 = box
    d = range(-reach, reach + 1)
    for a, b, c, e in itertools.product(d, d, d, d):
        bx = (r0 + a, r1 + b, c0 + c, c1 + e)
        if 0 <= bx[0] < bx[1] <= h and 0 <= bx[2] < bx[3] <= w:
            yield bx


def test_best_box_finds_a_planted_box_that_a_direct_loop_finds():
    rng = np.random.default_rng(3)
    for trial in range(6):
        G = rng.normal(0.3, 0.4, (14, 16))  # mostly positive: a box costs, except where planted
        top, left = rng.integers(3, 6), rng.integers(3, 7)
        G[top:top + 5, left:left + 6] -= 2.0
        start = (4, 9, 5, 11)  # near the planted box, each edge within 2 of it
        got = best_box(G, start, 2)
        brute = min(boxes_within(start, 2, G.shape), key=lambda b: box_sum(G, b))
        assert box_sum(G, got) == pytest.approx(box_sum(G, brute)), (trial, got, brute)


def test_best_box_on_noise_is_never_worse_and_no_pair_of_edges_improves_it():
    rng = np.random.default_rng(7)
    for _ in range(5):
        G = rng.normal(0.0, 1.0, (12, 12))
        start, reach = (3, 8, 4, 9), 2
        got = best_box(G, start, reach)
        assert box_sum(G, got) <= box_sum(G, start) + 1e-9
        assert all(abs(g - s) <= reach for g, s in zip(got, start))
        # a pair search ended there: moving the top and bottom (or left and right) edges anywhere
        # within reach of the start, the other pair held, is no lower (direct loops)
        d = range(-reach, reach + 1)
        for a, b in itertools.product(d, d):
            for bx in ((start[0] + a, start[1] + b, got[2], got[3]), (got[0], got[1], start[2] + a, start[3] + b)):
                if 0 <= bx[0] < bx[1] <= 12 and 0 <= bx[2] < bx[3] <= 12:
                    assert box_sum(G, bx) >= box_sum(G, got) - 1e-9, (bx, got)


def test_each_window_moves_to_its_own_evidence():
    # the grammar's three windows share a size and a row; in the "photo" one sits 2 px lower, one
    # 3 px to the left and one is 2 px taller at the top: each moves on its own, exactly there
    fitted = np.full((60, 80), WALL, np.uint8)
    truth = fitted.copy()
    for x in (10, 35, 60):
        fitted[20:30, x:x + 8] = WINDOW
    truth[22:32, 10:18] = WINDOW
    truth[20:30, 32:40] = WINDOW
    truth[18:30, 60:68] = WINDOW
    got = refine_instances(fitted, likelihood_of(truth), LABELS, classes=("window",), reach=4 / 60)
    np.testing.assert_array_equal(got, truth)
    # the fitted map is left as it was, and a reach of 0 moves nothing
    assert (fitted == WINDOW).sum() == 3 * 80
    np.testing.assert_array_equal(refine_instances(fitted, likelihood_of(truth), LABELS, reach=0.0), fitted)


def test_an_edge_moves_no_further_than_the_reach():
    fitted = np.full((50, 50), WALL, np.uint8)
    fitted[10:20, 10:20] = WINDOW
    truth = np.full_like(fitted, WALL)
    truth[10:20, 16:26] = WINDOW  # 6 px to the right; reach 2 px
    got = refine_instances(fitted, likelihood_of(truth), LABELS, classes=("window",), reach=2 / 50)
    want = np.full_like(fitted, WALL)
    want[10:20, 12:22] = WINDOW  # both side edges moved by the full reach, toward the evidence
    np.testing.assert_array_equal(got, want)


def test_a_box_does_not_take_its_neighbours_pixels():
    # a window over its balcony: the evidence puts the window 2 rows into the balcony and 2 px
    # wider on the left; it widens over wall, the balcony keeps its rows
    fitted = np.full((40, 40), WALL, np.uint8)
    fitted[10:20, 10:20] = WINDOW
    fitted[20:24, 8:22] = BALCONY
    truth = fitted.copy()
    truth[10:22, 8:20] = WINDOW
    got = refine_instances(fitted, likelihood_of(truth), LABELS, classes=("window",), reach=3 / 40)
    want = fitted.copy()
    want[10:20, 8:20] = WINDOW
    np.testing.assert_array_equal(got, want)
    # refined after the window, the balcony sees its own evidence (the truth's balcony rows 22–23
    # under the window, all of 20–23 at its ends) and keeps its box: the best box is its own
    both = refine_instances(fitted, likelihood_of(truth), LABELS, classes=("window", "balcony"), reach=3 / 40)
    assert (both == BALCONY).sum() == (want == BALCONY).sum()


def test_bad_input_is_refused_with_what_is_wrong():
    lm = np.full((10, 10), WALL, np.uint8)
    with pytest.raises(ValueError, match=r"likelihoods \(8, 9, 10\) do not match 8 labels over the label map \(10, 10\)"):
        refine_instances(lm, np.ones((8, 9, 10)), LABELS)
    with pytest.raises(ValueError, match="cannot refine chimney: the labels are background, door"):
        refine_instances(lm, likelihood_of(lm), LABELS, classes=("window", "chimney"))
    # by default the classes the labels lack are left out: a grammar without shops or doors
    few = ("background", "window", "wall")
    small = np.full((20, 20), 2, np.uint8)
    small[5:10, 5:10] = 1
    truth = np.full_like(small, 2)
    truth[6:11, 5:10] = 1
    p = np.full((3, 20, 20), 0.1)
    np.put_along_axis(p, truth[None].astype(np.int64), 0.8, 0)
    np.testing.assert_array_equal(refine_instances(small, p, few, reach=0.1), truth)
    with pytest.raises(ValueError, match=r"reach is a fraction of the photo's height in \[0, 1\), not 1.5"):
        refine_instances(lm, likelihood_of(lm), LABELS, reach=1.5)


def test_a_dormer_gives_its_pixels_back_to_the_roof_and_an_instance_never_vanishes():
    roof, door = LABELS.index("roof"), LABELS.index("door")
    # a dormer window in the roof, at the photo's top edge: its surroundings are roof, so the rows
    # it leaves become roof (not wall); the evidence has it 2 px lower and cut by the border
    fitted = np.full((40, 40), WALL, np.uint8)
    fitted[:12] = roof
    fitted[0:6, 10:16] = WINDOW
    truth = fitted.copy()
    truth[0:6, 10:16] = roof
    truth[2:8, 10:16] = WINDOW
    got = refine_instances(fitted, likelihood_of(truth), LABELS, classes=("window",), reach=3 / 40)
    np.testing.assert_array_equal(got, truth)
    # a window with no evidence at all, walled in by a door column and a balcony: its cheapest
    # box within reach is a box of their pixels only; it stays where it was rather than vanish
    fitted = np.full((30, 30), WALL, np.uint8)
    fitted[8:10, 8:10] = WINDOW
    fitted[10:12, 5:15] = BALCONY
    fitted[4:10, 6:8] = door
    truth = fitted.copy()
    truth[8:10, 8:10] = WALL
    got = refine_instances(fitted, likelihood_of(truth), LABELS, classes=("window",), reach=2 / 30)
    np.testing.assert_array_equal(got, fitted)
    # on a small photo the default reach (1 % of the height) is still a pixel
    fitted = np.full((20, 20), WALL, np.uint8)
    fitted[5:10, 5:10] = WINDOW
    truth = np.full_like(fitted, WALL)
    truth[6:11, 5:10] = WINDOW
    np.testing.assert_array_equal(refine_instances(fitted, likelihood_of(truth), LABELS), truth)
