"""Auto-context likelihoods (Tu & Bai, PAMI 2010), the recipe facade parsers use.

Stage 1 is the pixel forest of :mod:`workbench.classify` with edge, colour and position features
added (:func:`facade_features`, x / width, y / height). Each later stage (three in all by default)
is a forest that also sees the previous stage's posteriors around the pixel: at the pixel, their
box means around it and at offsets in eight directions at three distances (fractions of the
photo's height, so nothing depends on a resolution or a city), and their means over the pixel's
row and column (facades repeat along both). Each later stage is trained on *cross-validated*
posteriors of the stage before — for each fold of the training photos, that stage trained on
the other folds — so it learns how much to trust them on photos they have not seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .classify import ForestClassifier, multiscale_features

REACH = (0.02, 0.06, 0.18)  # context offsets, as fractions of the photo's height
DIRECTIONS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))
# the stages before the last classify every 2nd pixel (interpolated between): their posteriors
# only feed box-mean context. On 40–49 (trained on 1–39; measured when the interpolation was an
# image resize, half a step off): 85.90 → 85.94 %, 7.05 → 4.97 s a photo. Training keeps
# every pixel's posteriors for the context (fit_held_out)
CONTEXT_STRIDE = 2
# the last stage too (2026-12-20): on 40–49 (trained on 1–39) 85.97 → 85.98 % pooled (class
# average 79.65 → 79.61 %), 5.79 → 3.27 s a photo; the grammar fits on those likelihoods 82.01
# → 82.12 % (class average 81.51 → 81.46 %). Its posteriors are smooth at that scale anyway
LAST_STRIDE = 2


def position_features(shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 2) float32: each pixel's x / width and y / height (0 at the top left)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([(x + 0.5) / w, (y + 0.5) / h], -1)


def context_at(prob: np.ndarray, flat: np.ndarray, reach=REACH) -> np.ndarray:
    """(n, F) float32 context of the pixels ``flat`` (flat indices) from posteriors (L, H, W):
    the posteriors at the pixel; for each reach d, their means over the d × d box around the
    pixel and around the eight offsets by d (clamped at the photo's border; a box mean rather
    than one pixel's value, which is noisy); and their means over the pixel's row and column."""
    from scipy.ndimage import uniform_filter

    h, w = prob.shape[1:]
    p = np.moveaxis(prob, 0, -1).astype(np.float32)  # (H, W, L)
    rows, cols = np.divmod(np.asarray(flat), w)
    out = [p[rows, cols]]
    for r in reach:
        d = max(1, int(round(r * h)))
        box = uniform_filter(p, size=(d, d, 1), mode="nearest")
        out.append(box[rows, cols])
        for dx, dy in DIRECTIONS:
            out.append(box[np.clip(rows + dy * d, 0, h - 1), np.clip(cols + dx * d, 0, w - 1)])
    out.append(p.mean(1)[rows])  # the row's mean
    out.append(p.mean(0)[cols])  # the column's mean
    return np.concatenate(out, -1)


def context_features(prob: np.ndarray, reach=REACH) -> np.ndarray:
    """(H, W, F) float32: :func:`context_at` of every pixel."""
    _, h, w = prob.shape
    return context_at(prob, np.arange(h * w), reach).reshape(h, w, -1)


def facade_features(image: np.ndarray, sigmas=(1.0, 2.0, 4.0, 8.0)) -> np.ndarray:
    """(H, W, F) float32 features a rectified facade's layout shows: the grey image's horizontal
    and vertical edge strength (|∂x|, |∂y| of a Gaussian of each σ, in pixels) and their means
    over the pixel's row and column (floors and window columns line up), and the CIELAB colour
    smoothed at σ = 1 and 4."""
    from scipy.ndimage import gaussian_filter
    from skimage.color import rgb2lab

    rgb = np.asarray(image)[..., :3]
    grey = rgb.astype(np.float32).mean(-1) / 255.0
    edges = np.stack([np.abs(gaussian_filter(grey, s, order=o)) for s in sigmas for o in ((0, 1), (1, 0))], -1)
    rows = np.broadcast_to(edges.mean(1, keepdims=True), edges.shape)
    cols = np.broadcast_to(edges.mean(0, keepdims=True), edges.shape)
    lab = rgb2lab(rgb).astype(np.float32) / 100.0
    colour = [gaussian_filter(lab, (s, s, 0)) for s in (1.0, 4.0)]
    return np.concatenate([edges, rows, cols, *colour], -1).astype(np.float32)


@dataclass
class _PositionForest(ForestClassifier):
    """Stage 1: multiscale pixel features, :func:`facade_features` and the pixel's position."""

    def features(self, image: np.ndarray) -> np.ndarray:
        return np.concatenate([multiscale_features(image), facade_features(image),
                               position_features(image.shape[:2])], -1)  # fmt: skip


@dataclass
class AutoContextForest:
    """Forests in a chain: pixel features and position, then each next one also sees the previous
    stage's posteriors in context (``stages`` in all, 3 by default).

    The interface is :class:`~workbench.classify.PixelClassifier`'s (``fit``, ``predict_proba``,
    ``labels``, ``prior``, ``temperature``), so ``bench artdeco`` and ``parse`` take either.
    """

    labels: tuple[str, ...]
    folds: int = 5  # each later stage learns from posteriors of photos held out of the stage before
    per_class: int = 500
    n_estimators: int = 60
    seed: int = 0
    stages: int = 3
    chain: tuple[ForestClassifier, ...] = field(default=(), repr=False)  # the trained stages, first to last

    def _forest(self, seed: int) -> ForestClassifier:
        return _PositionForest(self.labels, balanced=False, per_class=self.per_class, seed=seed,
                               n_estimators=self.n_estimators)  # fmt: skip

    @property
    def prior(self) -> np.ndarray:
        return self.chain[-1].prior

    @property
    def temperature(self) -> float:
        return self.chain[-1].temperature

    @property
    def trained_on(self) -> int:
        return sum(c.trained_on for c in self.chain)

    def fit(self, images: list[np.ndarray], targets: list[np.ndarray], log=None) -> AutoContextForest:
        self.fit_held_out(images, targets, log, keep=False)
        return self

    def fit_held_out(self, images: list[np.ndarray], targets: list[np.ndarray], log=None,
                     keep: bool = True) -> list[np.ndarray] | None:  # fmt: skip
        """Train, and return each training photo's last-stage posteriors from forests that did
        not see it (what a stage after this chain, e.g. a grammar's, must learn from). As in any
        stacking, the context those forests were trained on came from earlier-stage forests that
        did see it."""
        if len(images) < 2:
            raise ValueError("auto-context needs two or more training photos (each later stage learns "
                             "from posteriors on photos the stage before did not see)")  # fmt: skip
        if self.stages < 2:
            raise ValueError(f"auto-context has two or more stages, not {self.stages}")
        if not 2 <= self.folds <= 10:  # (a fold forest's seed is seed + 1 + fold + 10 · stage)
            raise ValueError(f"auto-context splits its photos into 2 to 10 folds, not {self.folds}")
        first = self._forest(self.seed)
        feats = [first.features(img) for img in images]
        picked = first.sample(targets)  # every stage trains on the same pixels
        rows = [f.reshape(-1, f.shape[-1])[i] for f, i in zip(feats, picked)]
        ys = [t.ravel()[i] for t, i in zip(targets, picked)]
        y = np.concatenate(ys)
        k = min(self.folds, len(images))
        fold = np.arange(len(images)) % k
        chain, X, held = [], rows, [None] * len(images)  # held: the latest stage's held-out posteriors
        for s in range(self.stages):
            if s < self.stages - 1 or keep:  # the next stage's context: this stage's posteriors, held out
                for f in range(k):
                    rest = np.flatnonzero(fold != f)
                    clf = self._forest(self.seed + 1 + f + 10 * s).fit_samples(
                        np.concatenate([X[i] for i in rest]), np.concatenate([ys[i] for i in rest]),
                        [targets[i] for i in rest])  # fmt: skip
                    for i in np.flatnonzero(fold == f):  # each photo's posteriors replaced once per stage
                        full = feats[i] if s == 0 else np.concatenate([feats[i], context_features(held[i])], -1)
                        held[i] = clf.predict_proba(images[i], features=full)
                    if log:
                        log(f"auto-context: stage {s + 1}, fold {f + 1}/{k}, trained on {len(rest)} photos")
            chain.append(self._forest(self.seed if s == 0 else self.seed + 100 * s).fit_samples(
                np.concatenate(X), y, targets))  # fmt: skip
            if s < self.stages - 1:
                X = [np.concatenate([r, context_at(h, i)], 1) for r, h, i in zip(rows, held, picked)]
        self.chain = tuple(chain)
        return held if keep else None

    def predict_proba(self, image: np.ndarray, features: np.ndarray | None = None,
                      stride: int = LAST_STRIDE) -> np.ndarray:  # fmt: skip
        """Calibrated probabilities (L, H, W) float32 of the last stage."""
        return self.predict_stages(image, features, stride)[0]

    def predict_stages(self, image: np.ndarray, features: np.ndarray | None = None, stride: int = LAST_STRIDE,
                       context_stride: int = CONTEXT_STRIDE) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The last stage's and the first stage's calibrated probabilities, from one feature pass:
        the last stage at every ``stride``-th pixel, the others at every max(``stride``,
        ``context_stride``)-th (interpolated between, :meth:`ForestClassifier.predict_proba`)."""
        if int(stride) < 1 or int(context_stride) < 1:
            raise ValueError(f"strides are whole numbers ≥ 1, not {stride} and {context_stride}")
        chain = self.chain
        f1 = chain[0].features(image) if features is None else features
        inner = max(stride, context_stride)
        h, w = image.shape[:2]
        p1 = p = chain[0].predict_proba(image, features=f1, stride=inner)
        for j, clf in enumerate(chain[1:], 1):
            s = stride if j == len(chain) - 1 else inner
            flat, grid = stride_grid((h, w), s)  # the context of these pixels only
            context = context_at(p, flat).reshape(*grid, -1)
            p = clf.predict_sampled(np.concatenate([f1[::s, ::s], context], -1), (h, w), s)
        return p, p1


def stride_grid(shape: tuple[int, int], stride: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The flat indices of every ``stride``-th pixel of each ``stride``-th row, and that grid's shape."""
    h, w = shape
    rows, cols = np.arange(0, h, stride), np.arange(0, w, stride)
    return (rows[:, None] * w + cols[None, :]).ravel(), (len(rows), len(cols))
