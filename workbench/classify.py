"""The likelihood box, learned: per-pixel label probabilities from scribbles or label maps.

Two classifiers, as the paper names them:

- :class:`ForestClassifier`: a random forest (scikit-learn) on scikit-image's multiscale
  features (intensity, gradient and Hessian eigenvalues at σ = 1…16 per colour channel), the
  recipe of ``skimage.future``'s trainable segmentation;
- :class:`ColourGMM`: one Gaussian mixture per label over CIE-Lab colour, combined with the
  labels' pixel frequencies by Bayes' rule.

Both are calibrated on pixels held out of training: their probabilities are raised to a power
1/T (temperature scaling, T fitted by maximum likelihood), so −log p is an honest cost.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .likelihood import EPS
from .model import BACKGROUND
from .palette import label_colors

UNLABELLED = -1
# A classifier's features and posteriors grow with the photo's pixels: `parse` with an auto-context
# classifier peaked at 1.65 GB on a 1024² photo and 5.7 GB on a 2048² one (README); larger photos
# are refused from their header. The Art-deco photos are at most 661×720 (475,920 pixels).
MAX_PHOTO_PIXELS = 2048 * 2048
MIN_PHOTO_SIDE = 32  # a facade's storeys and bays need some pixels; 1×1 broke the features' gradients


def photo_size_error(width: int, height: int) -> str | None:
    """Why a photo of this size cannot be classified, or None."""
    if width * height > MAX_PHOTO_PIXELS:
        return (f"the photo is {width}×{height} ({width * height:,} pixels), more than the {MAX_PHOTO_PIXELS:,} "
                "(2048×2048) a classifier takes (its memory grows with the pixels): resize it to fit")  # fmt: skip
    if min(width, height) < MIN_PHOTO_SIDE:
        return (f"the photo is {width}×{height} pixels; a facade photo needs at least {MIN_PHOTO_SIDE} on each "
                "side: give a larger one")  # fmt: skip
    return None


def read_photo(path) -> np.ndarray:
    """An RGB photo for a classifier, its size checked from the header before it is decoded."""
    from .io import read_image

    return read_image(path, mode="RGB", check=photo_size_error)


def scribble_palette(labels: tuple[str, ...]) -> np.ndarray:
    """(L, 3) uint8 stroke colour per label: its legend colour, white for background (whose
    legend colour, black, means "no stroke")."""
    pal = np.array([label_colors(labels)[lab] for lab in labels]) * 255
    pal[[lab == BACKGROUND for lab in labels]] = 255
    return pal.round().astype(np.uint8)


def scribble_targets(scribbles: np.ndarray, labels: tuple[str, ...], tol: float = 40.0) -> np.ndarray:
    """(H, W) int label index per scribbled pixel, ``UNLABELLED`` elsewhere.

    A stroke's colour must be a label's :func:`scribble_palette` colour to within ``tol`` (RGB
    distance); transparent, black and other pixels are not scribbles.
    """
    s = np.asarray(scribbles)
    if s.ndim == 2:
        raise ValueError("scribbles must be a colour image (RGB or RGBA), one colour per label")
    rgb = s[..., :3].astype(np.float32)
    if s.dtype == np.uint16:
        rgb /= 257.0
    alpha = s[..., 3] > 0 if s.shape[-1] == 4 else np.ones(s.shape[:2], bool)
    pal = scribble_palette(labels).astype(np.float32)
    if len({tuple(c) for c in pal}) < len(labels):
        raise ValueError(f"{len(labels)} labels are more than the scribble colours can tell apart "
                         f"(the legend repeats its colours past {len({tuple(c) for c in pal})})")  # fmt: skip
    d = np.linalg.norm(rgb[..., None, :] - pal, axis=-1)  # (H, W, L)
    k = d.argmin(-1)
    ok = alpha & (d.min(-1) <= tol) & (rgb.max(-1) > 8)
    return np.where(ok, k, UNLABELLED)


def _sample(targets: np.ndarray, per_class: int, rng: np.random.Generator, balanced: bool = True) -> np.ndarray:
    """Flat indices of labelled pixels: at most ``per_class`` of each class (``balanced``: the
    classes equally likely a priori, right for scribbles), else ``per_class`` × classes drawn
    uniformly (the label frequencies kept as the prior, right for full label maps)."""
    flat = targets.ravel()
    if not balanced:
        idx = np.flatnonzero(flat >= 0)
        n = min(len(idx), per_class * len(np.unique(flat[idx])))
        return rng.choice(idx, n, replace=False) if n else np.zeros(0, int)
    out = []
    for k in np.unique(flat[flat >= 0]):
        idx = np.flatnonzero(flat == k)
        out.append(rng.choice(idx, min(per_class, len(idx)), replace=False))
    return np.concatenate(out) if out else np.zeros(0, int)


@dataclass
class PixelClassifier:
    """Base: subclasses provide ``features(image) → (H, W, F)`` and ``_fit`` / ``_proba``."""

    labels: tuple[str, ...]
    per_class: int = 2000  # training pixels per class and image
    balanced: bool = True  # see _sample
    holdout: float = 0.2  # fraction of the samples kept for calibration
    seed: int = 0
    temperature: float = 1.0
    prior: np.ndarray | None = field(default=None, repr=False)
    trained_on: int = 0

    def features(self, image: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def fit(self, images: list[np.ndarray], targets: list[np.ndarray],
            features: list[np.ndarray] | None = None) -> PixelClassifier:  # fmt: skip
        """Train on pixels with a target ≥ 0 (label index in ``labels``); −1 is left out.
        ``features``: each image's :meth:`features`, when the caller already has them."""
        rng = np.random.default_rng(self.seed)
        X, y = [], []
        for i, (img, t) in enumerate(zip(images, targets)):
            if img.shape[:2] != t.shape:
                raise ValueError(f"image {img.shape[:2]} and targets {t.shape} differ in size")
            idx = _sample(t, self.per_class, rng, self.balanced)
            f = self.features(img) if features is None else features[i]
            X.append(f.reshape(-1, f.shape[-1])[idx])
            y.append(t.ravel()[idx])
        return self.fit_samples(np.concatenate(X), np.concatenate(y), targets, rng)

    def sample(self, targets: list[np.ndarray]) -> list[np.ndarray]:
        """The flat pixel indices :meth:`fit` would train on in each image (for a caller that
        builds the features of those pixels only, then calls :meth:`fit_samples`)."""
        rng = np.random.default_rng(self.seed)
        return [_sample(t, self.per_class, rng, self.balanced) for t in targets]

    def fit_samples(self, X: np.ndarray, y: np.ndarray, targets: list[np.ndarray],
                    rng: np.random.Generator | None = None) -> PixelClassifier:  # fmt: skip
        """Train on feature rows ``X`` with labels ``y``; ``targets`` (every image's) set the
        prior. A fifth of the rows is held out to fit the temperature."""
        rng = rng if rng is not None else np.random.default_rng(self.seed + 1)
        present = np.unique(y)
        if len(present) < 2:
            raise ValueError("scribbles must mark at least two labels (found "
                             f"{', '.join(self.labels[k] for k in present) or 'none'})")  # fmt: skip
        counts = np.bincount(np.concatenate([t[t >= 0].ravel() for t in targets]), minlength=len(self.labels))
        counts = (counts > 0).astype(float) if self.balanced else counts + 1.0
        self.prior = counts / counts.sum()
        perm = rng.permutation(len(y))
        n_cal = int(len(y) * self.holdout) if len(y) > 50 else 0
        cal, train = perm[:n_cal], perm[n_cal:]
        self._fit(X[train], y[train])
        self.trained_on = len(train)
        if n_cal:
            self.temperature = _fit_temperature(self._proba(X[cal]), y[cal])
        return self

    def predict_proba(self, image: np.ndarray, features: np.ndarray | None = None, stride: int = 1) -> np.ndarray:
        """Calibrated probabilities (L, H, W) float32, summing to 1 over labels. With ``stride``
        > 1 only every stride-th pixel is classified and the rest interpolated (bilinear): for
        immediate feedback while painting, as the energy blurs likelihoods anyway."""
        f = (self.features(image) if features is None else features)[::stride, ::stride]
        return self.predict_sampled(f, image.shape[:2], stride)

    def predict_sampled(self, features: np.ndarray, shape: tuple[int, int], stride: int) -> np.ndarray:
        """:meth:`predict_proba` from the features (h, w, F) of every stride-th pixel only (a
        caller that builds features per pixel need not build the rest), at full size ``shape``."""
        h, w = features.shape[:2]
        p = _temper(self._proba(features.reshape(h * w, -1)), self.temperature).T.reshape(len(self.labels), h, w)
        if stride > 1:
            p = _upsample(p, *shape, stride)
            p /= p.sum(0, keepdims=True)
        return p.astype(np.float32)

    def _fit(self, X: np.ndarray, y: np.ndarray) -> None:
        raise NotImplementedError

    def _proba(self, X: np.ndarray) -> np.ndarray:
        """(n, L) probabilities over all labels (zero for labels never trained)."""
        raise NotImplementedError


def _temper(p: np.ndarray, T: float) -> np.ndarray:
    q = np.clip(p, EPS, 1.0) ** (1.0 / T)
    return q / q.sum(1, keepdims=True)


def _upsample(p: np.ndarray, H: int, W: int, stride: int) -> np.ndarray:
    """(L, h, w) values at pixels 0, stride, 2·stride, … → (L, H, W), bilinear between them: a
    classified pixel keeps its value (an image resize would shift them by half a step)."""

    def weights(n, m):
        x = np.minimum(np.arange(n) / stride, m - 1)
        i0 = np.floor(x).astype(np.int64)
        return i0, np.minimum(i0 + 1, m - 1), (x - i0).astype(p.dtype)

    y0, y1, wy = weights(H, p.shape[1])
    p = p[:, y0] * (1 - wy)[None, :, None] + p[:, y1] * wy[None, :, None]
    x0, x1, wx = weights(W, p.shape[2])
    return p[:, :, x0] * (1 - wx) + p[:, :, x1] * wx


def _fit_temperature(p: np.ndarray, y: np.ndarray) -> float:
    from scipy.optimize import minimize_scalar

    def nll(logt):
        return -np.log(_temper(p, np.exp(logt))[np.arange(len(y)), y]).mean()

    return float(np.exp(minimize_scalar(nll, bounds=(-3, 3), method="bounded").x))


def multiscale_features(image: np.ndarray, sigma_max: float = 16.0) -> np.ndarray:
    """(H, W, F) float32: skimage's multiscale basic features per colour channel."""
    from skimage.feature import multiscale_basic_features

    img = np.asarray(image, np.float32)[..., :3] / 255.0
    return multiscale_basic_features(img, sigma_min=1.0, sigma_max=sigma_max, channel_axis=-1,
                                     workers=1).astype(np.float32)  # fmt: skip


@dataclass
class ForestClassifier(PixelClassifier):
    """Random forest on :func:`multiscale_features`."""

    n_estimators: int = 60
    max_depth: int | None = 18
    n_jobs: int = 2

    def features(self, image: np.ndarray) -> np.ndarray:
        return multiscale_features(image)

    def _fit(self, X, y) -> None:
        from sklearn.ensemble import RandomForestClassifier

        self._rf = RandomForestClassifier(n_estimators=self.n_estimators, max_depth=self.max_depth,
                                          min_samples_leaf=3, n_jobs=self.n_jobs,
                                          random_state=self.seed).fit(X, y)  # fmt: skip

    def _proba(self, X) -> np.ndarray:
        p = np.zeros((len(X), len(self.labels)))
        p[:, self._rf.classes_] = self._rf.predict_proba(X)
        return p


@dataclass
class ColourGMM(PixelClassifier):
    """A Gaussian mixture over CIE-Lab colour per label, priors from the label frequencies."""

    components: int = 4

    def features(self, image: np.ndarray) -> np.ndarray:
        from skimage.color import rgb2lab

        return rgb2lab(np.asarray(image)[..., :3]).astype(np.float32)

    def _fit(self, X, y) -> None:
        from sklearn.mixture import GaussianMixture

        self._gmms = {}
        for k in np.unique(y):
            xk = X[y == k]
            n = max(1, min(self.components, len(xk) // 10))
            self._gmms[int(k)] = GaussianMixture(n, covariance_type="full", reg_covar=1e-2,
                                                 random_state=self.seed).fit(xk)  # fmt: skip

    def _proba(self, X) -> np.ndarray:
        logp = np.full((len(X), len(self.labels)), -np.inf)
        for k, g in self._gmms.items():
            logp[:, k] = g.score_samples(X) + np.log(self.prior[k])
        logp -= logp.max(1, keepdims=True)
        p = np.exp(logp)
        return p / p.sum(1, keepdims=True)


CLASSIFIERS = {"forest": ForestClassifier, "gmm": ColourGMM}


def make_classifier(kind: str, labels: tuple[str, ...], **settings) -> PixelClassifier:
    if kind not in CLASSIFIERS:
        raise ValueError(f"unknown classifier {kind!r}; choose one of {', '.join(CLASSIFIERS)}")
    return CLASSIFIERS[kind](tuple(labels), **settings)


def scribble_size_error(sw: int, sh: int, image_shape: tuple[int, ...], photo: str | None = None) -> str | None:
    """Why scribbles of sw×sh cannot go with an image of ``image_shape`` (None when they can)."""
    h, w = image_shape[:2]
    if (sh, sw) == (h, w):
        return None
    if photo is not None:
        return f"the scribbles are {sw}×{sh}, the photo {photo} is {w}×{h}: paint them on that photo, at its size"
    return f"scribbles are {sw}×{sh}, the image is {w}×{h}: draw them on the same image"


def read_scribbles(path, image: np.ndarray, photo: str) -> np.ndarray:
    """A scribble image (RGBA) for ``image`` (read from the file ``photo``): another size is
    refused from the file's header, before a pixel is decoded."""
    from .io import read_image

    return read_image(path, mode="RGBA", check=lambda sw, sh: scribble_size_error(sw, sh, image.shape, photo))


def check_scribbles(scribbles: np.ndarray, image: np.ndarray, names: tuple[str, str] | None = None) -> None:
    """Refuse scribbles of another size than the image (``names``: their files, for the message)."""
    why = scribble_size_error(scribbles.shape[1], scribbles.shape[0], image.shape, names[1] if names else None)
    if why:
        raise ValueError(f"{names[0]}: {why}" if names else why)


def classify_scribbles(image: np.ndarray, scribbles: np.ndarray, labels: tuple[str, ...],
                       kind: str = "forest", names: tuple[str, str] | None = None,
                       **settings) -> tuple[np.ndarray, PixelClassifier]:  # fmt: skip
    """Train on one image's scribbles and return its probabilities (L, H, W) and the classifier.
    ``names``: the scribbles' and the image's files, for the message when their sizes differ."""
    check_scribbles(scribbles, image, names)
    try:
        t = scribble_targets(scribbles, labels)
        clf = make_classifier(kind, labels, **settings).fit([image], [t])
    except ValueError as e:  # what is wrong is in the scribbles: name their file
        raise ValueError(f"{names[0]}: {e}") if names else e from None
    return clf.predict_proba(image), clf


# For immediate feedback while painting: fewer trees than ``workbench classify`` and every 2nd
# pixel classified (the energy blurs the likelihoods anyway); callers keep the image's features.
STROKE_SETTINGS = {"forest": {"n_estimators": 32}, "gmm": {}}
STROKE_STRIDE = 2


def classify_strokes(image: np.ndarray, targets: np.ndarray, labels: tuple[str, ...], kind: str = "forest",
                     features: np.ndarray | None = None) -> tuple[np.ndarray, PixelClassifier]:  # fmt: skip
    """Train on painted pixels (``targets``: label index per pixel, −1 unpainted) with the
    stroke settings and return the probabilities (L, H, W) and the classifier."""
    clf = make_classifier(kind, labels, **STROKE_SETTINGS[kind])
    feats = clf.features(image) if features is None else features
    clf.fit([image], [targets], features=[feats])
    return clf.predict_proba(image, features=feats, stride=STROKE_STRIDE), clf


def write_probabilities(prob: np.ndarray, labels: tuple[str, ...], out) -> list:
    """One 8-bit gray image per label (``OUT/LABEL.png``, white = likely): a scene's likelihood/."""
    from pathlib import Path

    from .io import child, write_image_atomic

    out = Path(out)
    paths = []
    for k, lab in enumerate(labels):
        paths.append(child(out, f"{lab}.png"))
        write_image_atomic(paths[-1], np.round(np.clip(prob[k], 0, 1) * 255).astype(np.uint8))
    return paths
