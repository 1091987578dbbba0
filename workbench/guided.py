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
"""

from __future__ import annotations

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
