"""``workbench bench paint``: stroke → new energy, as the page's Paint tab does it.

Strokes are discs painted inside each label's true region in turn (as a user would paint on
the photo); after each the stroke classifier retrains on all strokes so far, the likelihoods
are rebuilt (blurred as the scene says), and E(θ0) is rendered and scored against them: the
same calls as :class:`~workbench.viewer.brush.Brush` and the app's render worker."""

from __future__ import annotations

import time

import numpy as np

from .classify import classify_strokes, make_classifier
from .fit import objective_for
from .likelihood import from_probabilities
from .scene import load_scene


def strokes_from_truth(truth: np.ndarray, n: int, radius: float = 6.0, seed: int = 0) -> list[np.ndarray]:
    """``n`` disc masks, cycling over the labels present, each centred on a pixel of that label."""
    rng = np.random.default_rng(seed)
    labels = np.unique(truth)
    yy, xx = np.ogrid[: truth.shape[0], : truth.shape[1]]
    out = []
    for k in range(n):
        ys, xs = np.nonzero(truth == labels[k % len(labels)])
        i = rng.integers(len(ys))
        out.append((xx - xs[i]) ** 2 + (yy - ys[i]) ** 2 <= radius**2)
    return out


def paint(scene_path, strokes: int = 12, kind: str = "forest") -> dict:
    scene = load_scene(scene_path)
    if scene.truth_labels is None:
        raise ValueError(f"{scene_path}: the paint benchmark paints inside the truth's regions; this scene has none")
    obj0 = objective_for(scene)
    theta = scene.parameters.values
    targets = np.full(scene.truth_labels.shape, -1, np.int16)
    feats, times, first = None, [], None
    for m in strokes_from_truth(scene.truth_labels, strokes):
        targets[m] = scene.truth_labels[m]
        t0 = time.perf_counter()
        if feats is None:
            feats = make_classifier(kind, scene.labels).features(scene.image)
        if len(np.unique(targets[targets >= 0])) < 2:
            continue
        prob, _ = classify_strokes(scene.image, targets, scene.labels, kind, features=feats)
        lik = from_probabilities(prob, scene.labels, blur_sigma=scene.blur_sigma)
        obj = objective_for(scene.with_likelihood(lik), obj0.renderer)
        obj.energy(theta)
        ms = (time.perf_counter() - t0) * 1e3
        if first is None:
            first = ms
        else:
            times.append(ms)
    return {"image": f"{scene.camera.width}×{scene.camera.height}", "classifier": kind, "strokes": strokes,
            "first_stroke_ms": first, "median_stroke_ms": float(np.median(times)),
            "max_stroke_ms": float(np.max(times))}  # fmt: skip


def run(scenes, strokes: int = 12, kind: str = "forest") -> dict:
    from .bench import _name, machine

    return {"paint": {_name(s): paint(s, strokes, kind) for s in scenes}, "machine": machine()}


def table(doc: dict) -> str:
    from .bench import _table

    return _table(doc["paint"], ["image", "classifier", "first_stroke_ms", "median_stroke_ms", "max_stroke_ms"], "scene")
