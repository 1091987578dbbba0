"""Grammar-guided segmentation: the fitted model's label map as a spatial prior on pixel evidence.

The grammar's labels (the paper's output) say what the model can express and nothing else: a
balcony the grammar has no rule for is wall. The classifier sees that balcony but is noisy where
the model's layout is plainly right. The guided labels combine the two as a product of experts,

    argmax_L  log p(x | L) + w · log p_G(L | x),

where p(x | L) are the likelihoods the grammar was fitted to (a classifier's posteriors divided by
its label frequencies, :func:`workbench.artdeco.pixel_likelihoods`) and p_G the fitted label map's indicator of L,
blurred by a Gaussian of σ = ``blur`` × the photo's height (a fit's boundaries are uncertain by a
few pixels, and the blur lets evidence win near them) and mixed with ``floor`` (no label is ruled
out). Nothing depends on pixel sizes. The constants below were chosen on facades 40–49 with a
classifier trained on 1–39 (see the README); never on the held-out 50–79.

:class:`GuidedForest` is the learned alternative, which ``bench artdeco`` trains after the
auto-context chain, and ``classify --dataset`` stores beside it for ``parse``, the bench and the
page: one more forest that sees the chain's pixel features, its posteriors in context and the
fitted map (:func:`grammar_features`), trained on photos neither input has seen. It needs a
grammar fit per training photo and holds only for that grammar; the fusion needs neither.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

WEIGHT, BLUR, FLOOR = 0.25, 0.005, 0.3  # the best of a 5 × 5 × 3 grid on facades 40–49


def grammar_prior(label_map: np.ndarray, n_labels: int, blur: float = BLUR, floor: float = FLOOR) -> np.ndarray:
    """p_G (n_labels, H, W): the label map (indices < n_labels) one-hot, blurred by σ = blur · H,
    mixed with the uniform distribution at weight ``floor``."""
    from scipy.ndimage import gaussian_filter

    lm = np.asarray(label_map)
    onehot = (lm[None] == np.arange(n_labels)[:, None, None]).astype(np.float32)
    sigma = blur * lm.shape[0]
    if sigma > 0:
        onehot = np.stack([gaussian_filter(c, sigma, mode="nearest") for c in onehot])
    return (1.0 - floor) * onehot + floor / n_labels


def guided_labels(likelihood: np.ndarray, label_map: np.ndarray, weight: float = WEIGHT, blur: float = BLUR,
                  floor: float = FLOOR) -> np.ndarray:  # fmt: skip
    """The guided label map (H, W; indices into the likelihoods' labels): see the module docstring.
    ``likelihood`` (L, H, W): p(x | L) per pixel; ``label_map``: the fitted labels."""
    p = np.asarray(likelihood, np.float64)
    if p.shape[1:] != np.shape(label_map):
        raise ValueError(f"likelihoods {p.shape[1:]} and label map {np.shape(label_map)} differ in size")
    score = np.log(np.maximum(p, 1e-12)) + weight * np.log(grammar_prior(label_map, len(p), blur, floor))
    return score.argmax(0).astype(np.uint8)


# the learned guided stage: distances to each label's region are clipped at this fraction of the
# photo's height (beyond it a region says nothing more about a pixel)
REACH = 0.05


def grammar_features(label_map: np.ndarray, n_labels: int, flat: np.ndarray | None = None) -> np.ndarray:
    """(n, F) float32 (``flat``: flat pixel indices; all pixels, as (H, W, F), when None): the
    fitted map's layout around each pixel, in fractions of the photo's height: for each label,
    the signed distance to its region (negative inside, clipped at ±:data:`REACH`), and the map
    one-hot in the auto-context's context (at the pixel, box means around it and at offsets in
    eight directions, its row and column means)."""
    from scipy.ndimage import distance_transform_edt

    from .autocontext import context_at

    lm = np.asarray(label_map)
    h, w = lm.shape
    idx = np.arange(h * w) if flat is None else np.asarray(flat)
    onehot = (lm[None] == np.arange(n_labels)[:, None, None]).astype(np.float32)
    dist = np.full((len(idx), n_labels), REACH, np.float32)
    for k in range(n_labels):
        inside = onehot[k] > 0
        if inside.all():  # (the transform would measure from a phantom border pixel)
            dist[:, k] = -REACH
        elif inside.any():
            d = np.where(inside, -distance_transform_edt(inside), distance_transform_edt(~inside)).ravel()[idx] / h
            dist[:, k] = np.clip(d, -REACH, REACH)
    out = np.concatenate([dist, context_at(onehot, idx)], -1)
    return out.reshape(h, w, -1) if flat is None else out


def text_sha256(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass
class GuidedForest:
    """The learned grammar-guided segmentation: one more forest after an auto-context chain that
    sees, per pixel, the chain's first-stage pixel features, its last stage's posteriors in context
    (:func:`~workbench.autocontext.context_features`) and the fitted grammar's label map
    (:func:`grammar_features`). Trained on photos whose posteriors come from forests that did not
    see them (``AutoContextForest.fit_held_out``) and whose grammar fits were made on those, so it
    learns where to trust the fit over the pixels on photos like the ones it will be given."""

    labels: tuple[str, ...]
    per_class: int = 500
    n_estimators: int = 60
    seed: int = 7
    forest: object = field(default=None, repr=False)
    # the grammar whose fits it learned from (its file name and text's SHA-256): another
    # grammar's label maps err in other places, so the stage applies to this one's only
    grammar: str = ""
    grammar_sha256: str = ""
    fit_settings: dict = field(default_factory=dict)  # the searcher of those fits (parse's FIT, QUICK_FIT)

    def applies_to(self, grammar_text: str) -> bool:
        """Whether this stage was trained on fits of the grammar ``grammar_text`` (exactly)."""
        return bool(self.grammar_sha256) and self.grammar_sha256 == text_sha256(grammar_text)

    def features(self, pixel_features: np.ndarray, posterior: np.ndarray, label_map: np.ndarray,
                 flat: np.ndarray) -> np.ndarray:  # fmt: skip
        """(n, F) float32 rows of the pixels ``flat`` (flat indices): :meth:`photo_features`
        there, then the :func:`grammar_features` of ``label_map``, built for those pixels only."""
        return np.concatenate([self.photo_features(pixel_features, posterior, flat),
                               grammar_features(label_map, len(self.labels), flat)], -1)  # fmt: skip

    @staticmethod
    def photo_features(pixel_features: np.ndarray, posterior: np.ndarray, flat: np.ndarray) -> np.ndarray:
        """The rows' part that does not depend on the fit: ``pixel_features`` (H, W, F₁) at the
        pixels ``flat``, then the context of the ``posterior`` (L, H, W) there."""
        from .autocontext import context_at

        return np.concatenate([pixel_features.reshape(-1, pixel_features.shape[-1])[flat],
                               context_at(posterior, flat)], -1)  # fmt: skip

    def fit(self, images: list[np.ndarray], targets: list[np.ndarray], posteriors: list[np.ndarray],
            label_maps: list[np.ndarray], pixel_features) -> GuidedForest:  # fmt: skip
        """Train on each photo's pixels with a target ≥ 0: ``posteriors`` held out (L, H, W),
        ``label_maps`` the grammar fitted to them, ``pixel_features(image)`` the chain's first
        stage's (computed one photo at a time)."""
        from .classify import ForestClassifier

        forest = ForestClassifier(self.labels, balanced=False, per_class=self.per_class, seed=self.seed,
                                  n_estimators=self.n_estimators)  # fmt: skip
        picked = forest.sample(targets)
        X = [self.features(pixel_features(img), p, m, i)
             for img, p, m, i in zip(images, posteriors, label_maps, picked)]  # fmt: skip
        y = np.concatenate([t.ravel()[i] for t, i in zip(targets, picked)])
        self.forest = forest.fit_samples(np.concatenate(X), y, targets)
        return self

    def predict(self, pixel_features: np.ndarray | None, posterior: np.ndarray | None, label_map: np.ndarray,
                stride: int = 2, photo: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """The guided label map (H, W; indices into ``labels``), every ``stride``-th pixel
        classified and the probabilities interpolated between. ``photo``: the
        :meth:`photo_features` of those pixels (:func:`~workbench.autocontext.stride_grid`), when already made (then
        ``pixel_features`` and ``posterior`` are not needed)."""
        from .autocontext import stride_grid

        h, w = np.shape(label_map)
        flat, grid = stride_grid((h, w), stride)
        if photo is None:
            photo = self.photo_features(pixel_features, posterior, flat)
        X = np.concatenate([photo, grammar_features(label_map, len(self.labels), flat)], -1)
        p = self.forest.predict_sampled(X.reshape(*grid, -1), (h, w), stride)
        return p.argmax(0).astype(np.uint8)
