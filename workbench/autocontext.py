"""Auto-context likelihoods (Tu & Bai, PAMI 2010), the recipe facade parsers use.

Stage 1 is the pixel forest of :mod:`workbench.classify` with the pixel's position in the photo
added (x / width, y / height). Stage 2 is a second forest that also sees stage 1's posteriors
around the pixel: at the pixel, at offsets in eight directions at three distances (fractions of
the photo's height, so nothing depends on a resolution or a city), and averaged over the pixel's
row and column (facades repeat along both). Stage 2 is trained on *cross-validated* stage-1
posteriors — for each fold of the training photos, a stage-1 forest trained on the other folds —
so it learns how much to trust stage 1 on photos stage 1 has not seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .classify import ForestClassifier, multiscale_features

REACH = (0.02, 0.06, 0.18)  # context offsets, as fractions of the photo's height
DIRECTIONS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def position_features(shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 2) float32: each pixel's x / width and y / height (0 at the top left)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([(x + 0.5) / w, (y + 0.5) / h], -1)


def context_at(prob: np.ndarray, flat: np.ndarray, reach=REACH) -> np.ndarray:
    """(n, F) float32 context of the pixels ``flat`` (flat indices) from posteriors (L, H, W):
    the posteriors at the pixel, at the offsets (clamped at the photo's border) and their means
    over the pixel's row and column."""
    h, w = prob.shape[1:]
    p = np.moveaxis(prob, 0, -1).astype(np.float32)  # (H, W, L)
    rows, cols = np.divmod(np.asarray(flat), w)
    out = [p[rows, cols]]
    for r in reach:
        d = max(1, int(round(r * h)))
        for dx, dy in DIRECTIONS:
            out.append(p[np.clip(rows + dy * d, 0, h - 1), np.clip(cols + dx * d, 0, w - 1)])
    out.append(p.mean(1)[rows])  # the row's mean
    out.append(p.mean(0)[cols])  # the column's mean
    return np.concatenate(out, -1)


def context_features(prob: np.ndarray, reach=REACH) -> np.ndarray:
    """(H, W, F) float32: :func:`context_at` of every pixel."""
    _, h, w = prob.shape
    return context_at(prob, np.arange(h * w), reach).reshape(h, w, -1)


@dataclass
class _PositionForest(ForestClassifier):
    """Stage 1: multiscale pixel features and the pixel's position."""

    def features(self, image: np.ndarray) -> np.ndarray:
        return np.concatenate([multiscale_features(image), position_features(image.shape[:2])], -1)


@dataclass
class AutoContextForest:
    """Two forests: pixel features and position, then also stage 1's posteriors in context.

    The interface is :class:`~workbench.classify.PixelClassifier`'s (``fit``, ``predict_proba``,
    ``labels``, ``prior``, ``temperature``), so ``bench artdeco`` and ``parse`` take either.
    """

    labels: tuple[str, ...]
    folds: int = 5  # stage 2 learns from stage-1 posteriors of photos held out of stage 1
    per_class: int = 500
    n_estimators: int = 60
    seed: int = 0
    stage1: ForestClassifier | None = field(default=None, repr=False)
    stage2: ForestClassifier | None = field(default=None, repr=False)

    def _forest(self, seed: int) -> ForestClassifier:
        return _PositionForest(self.labels, balanced=False, per_class=self.per_class, seed=seed,
                               n_estimators=self.n_estimators)  # fmt: skip

    @property
    def prior(self) -> np.ndarray:
        return self.stage2.prior

    @property
    def temperature(self) -> float:
        return self.stage2.temperature

    @property
    def trained_on(self) -> int:
        return self.stage1.trained_on + self.stage2.trained_on

    def fit(self, images: list[np.ndarray], targets: list[np.ndarray], log=None) -> AutoContextForest:
        if len(images) < 2:
            raise ValueError("auto-context needs two or more training photos (stage 2 learns from "
                             "stage 1's posteriors on photos stage 1 did not see)")  # fmt: skip
        first = self._forest(self.seed)
        feats = [first.features(img) for img in images]
        picked = first.sample(targets)  # every stage trains on the same pixels
        rows = [f.reshape(-1, f.shape[-1])[i] for f, i in zip(feats, picked)]
        ys = [t.ravel()[i] for t, i in zip(targets, picked)]
        k = min(self.folds, len(images))
        fold = np.arange(len(images)) % k
        context = [None] * len(images)
        for f in range(k):
            rest = np.flatnonzero(fold != f)
            clf = self._forest(self.seed + 1 + f).fit_samples(
                np.concatenate([rows[i] for i in rest]), np.concatenate([ys[i] for i in rest]),
                [targets[i] for i in rest])  # fmt: skip
            for i in np.flatnonzero(fold == f):
                context[i] = context_at(clf.predict_proba(images[i], features=feats[i]), picked[i])
            if log:
                log(f"auto-context: fold {f + 1}/{k}, stage 1 on {len(rest)} photos")
        X1, y = np.concatenate(rows), np.concatenate(ys)
        self.stage1 = first.fit_samples(X1, y, targets)
        X2 = np.concatenate([np.concatenate([r, c], 1) for r, c in zip(rows, context)])
        self.stage2 = self._forest(self.seed + 100).fit_samples(X2, y, targets)
        return self

    def predict_proba(self, image: np.ndarray, features: np.ndarray | None = None, stride: int = 1) -> np.ndarray:
        """Calibrated stage-2 probabilities (L, H, W) float32."""
        return self.predict_stages(image, features, stride)[0]

    def predict_stages(self, image: np.ndarray, features: np.ndarray | None = None,
                       stride: int = 1) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Both stages' calibrated probabilities (stage 2, stage 1), from one feature pass."""
        f1 = self.stage1.features(image) if features is None else features
        p1 = self.stage1.predict_proba(image, features=f1)
        p2 = self.stage2.predict_proba(image, features=np.concatenate([f1, context_features(p1)], -1), stride=stride)
        return p2, p1
