"""Per-instance refinement: each window, balcony, door and shop of a fitted label map moved to the
evidence on its own.

A grammar says what repeats: every window of a storey shares its height, every bay its fill. Real
facades vary per instance by a few pixels (a window set lower, a balcony wider), which no shared
parameter can say; fitted to the truth itself, the Art-deco grammar gets 88.3 % of the pixels of
facades 1–49 right, and moving its instances one by one afterwards 93.3 % (README). So after the
fit, each instance — a connected component of one class in the fitted label map of a rectified
photo, a rectangle there unless two of one class touch — gets the box whose edges lie within
``reach`` × the photo's height (at least a pixel) of its own and that costs least under the fit's
energy: Σ over the box of D_c − D_u, D = −log p(x | L), c the instance's class and u the label
most of its surroundings have (what its pixels become when it leaves them: wall, or roof around a
dormer). The box takes only pixels of its own instance or of u; each pixel of another label
inside it costs ``penalty`` nats and stays as it was, so an instance grows over wall but not over
its neighbours. Box sums come from an integral image, so a search costs O(reach²) lookups per
pair of opposite edges; the two pairs are searched in turn until neither moves.

What it cannot do: touching instances of one class are one instance, moved as one box (their
notches filled); a box may reach past a neighbour thinner than the reach to u's pixels beyond it
(the instance then comes out in two pieces); an instance whose best box would hold none of its
own or u's pixels stays where it was (an instance never vanishes).

This is a segmentation built on the grammar's, not the grammar's own output (the paper's labels),
and it assumes a rectified view: ``bench artdeco`` reports it in rows of its own (``instances``,
``oracle_instances``) and ``workbench parse`` writes it as ``instances.png``.
"""

from __future__ import annotations

import numpy as np

CLASSES = ("window", "balcony", "door", "shop")  # refined in this order, once each
# ± 1 % of the photo's height: on facades 40–49 (classifier trained on 1–39) 0.75 / 1 / 1.5 / 2 / 3 %
# gave 83.3 / 83.3 / 83.2 / 83.1 / 82.9 % pooled against 82.3 % for the fit (README)
REACH = 0.01
PENALTY = 1.0  # nats per pixel of another label inside a box (0.3 and 3 gave the same to 0.1 point)


def _box_sum(S: np.ndarray, r0, r1, c0, c1) -> np.ndarray:
    """Σ over rows [r0, r1) and columns [c0, c1) from the integral image S (broadcasting)."""
    return S[r1, c1] - S[r0, c1] - S[r1, c0] + S[r0, c0]


def best_box(G: np.ndarray, box: tuple[int, int, int, int], reach: int) -> tuple[int, int, int, int]:
    """The box (r0, r1, c0, c1), half-open, each edge within ``reach`` pixels of ``box``'s and
    inside G, of least Σ G, found by searching (top, bottom) and (left, right) in turn, each pair
    exhaustively, until neither moves. Never worse than ``box``; empty boxes are not allowed."""
    h, w = G.shape
    S = np.zeros((h + 1, w + 1))
    S[1:, 1:] = G.cumsum(0).cumsum(1)
    d = np.arange(-reach, reach + 1)
    r0, r1, c0, c1 = box
    rows0, rows1 = np.clip(r0 + d, 0, h), np.clip(r1 + d, 0, h)
    cols0, cols1 = np.clip(c0 + d, 0, w), np.clip(c1 + d, 0, w)
    best = _box_sum(S, r0, r1, c0, c1)
    for _ in range(16):  # a bound: each turn lowers the sum or ends the search
        moved = False
        tot = _box_sum(S, rows0[:, None], rows1[None, :], c0, c1)
        tot = np.where(rows1[None, :] > rows0[:, None], tot, np.inf)
        i, j = np.unravel_index(np.argmin(tot), tot.shape)
        if tot[i, j] < best:
            best, r0, r1, moved = tot[i, j], int(rows0[i]), int(rows1[j]), True
        tot = _box_sum(S, r0, r1, cols0[:, None], cols1[None, :])
        tot = np.where(cols1[None, :] > cols0[:, None], tot, np.inf)
        i, j = np.unravel_index(np.argmin(tot), tot.shape)
        if tot[i, j] < best:
            best, c0, c1, moved = tot[i, j], int(cols0[i]), int(cols1[j]), True
        if not moved:
            break
    return r0, r1, c0, c1


def refine_instances(label_map: np.ndarray, likelihood: np.ndarray, labels: tuple[str, ...],
                     classes: tuple[str, ...] | None = None, reach: float = REACH,
                     penalty: float = PENALTY) -> np.ndarray:  # fmt: skip
    """The label map (H, W; indices into ``labels``) with each instance of ``classes`` moved to
    the evidence (module docstring). ``likelihood`` (L, H, W): p(x | L), as the fit saw it;
    ``classes``: those to move, in order (default: those of :data:`CLASSES` that ``labels`` has);
    ``reach``: how far an edge may move, as a fraction of the photo's height."""
    from scipy import ndimage as ndi

    lm = np.asarray(label_map)
    p = np.asarray(likelihood, np.float64)
    if p.shape != (len(labels), *lm.shape):
        raise ValueError(f"likelihoods {p.shape} do not match {len(labels)} labels over the label map {lm.shape}")
    classes = tuple(c for c in CLASSES if c in labels) if classes is None else tuple(classes)
    unknown = [c for c in classes if c not in labels]
    if unknown:
        raise ValueError(f"cannot refine {', '.join(unknown)}: the labels are {', '.join(labels)}")
    if not 0 <= reach < 1:
        raise ValueError(f"reach is a fraction of the photo's height in [0, 1), not {reach}")
    from .likelihood import EPS

    D = -np.log(np.clip(p, EPS, 1.0))
    R = max(1, int(round(reach * lm.shape[0]))) if reach > 0 else 0
    out = lm.copy()
    for name in classes:
        c = labels.index(name)
        comp, _ = ndi.label(out == c)
        for k, (rs, cs) in enumerate(ndi.find_objects(comp), 1):
            r0, r1, c0, c1 = rs.start, rs.stop, cs.start, cs.stop
            ring = out[max(r0 - 1, 0):r1 + 1, max(c0 - 1, 0):c1 + 1]
            around = ring[ring != c]
            if R == 0 or around.size == 0:  # nothing to move, or nothing to give pixels back to
                continue
            u = np.bincount(around.ravel()).argmax()
            y0, x0 = max(r0 - R, 0), max(c0 - R, 0)  # the only pixels a box can reach
            win = np.s_[y0:r1 + R, x0:c1 + R]
            mine = comp[win] == k
            free = mine | (out[win] == u)
            G = np.where(free, D[c][win] - D[u][win], penalty)
            a, b, e, f = best_box(G, (r0 - y0, r1 - y0, c0 - x0, c1 - x0), R)
            take = np.zeros_like(mine)
            take[a:b, e:f] = True
            take &= free
            if not take.any():  # a box of other labels' pixels only: the instance stays as it was
                continue
            local = out[win]  # a view: writes go to out
            local[mine] = u
            local[take] = c
    return out
