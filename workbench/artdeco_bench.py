"""``workbench bench artdeco``: the whole method on real photographs, scored against truth.

The likelihoods (the auto-context forest, :mod:`workbench.autocontext`; ``--classifier forest``
for the pixel forest alone) are trained on facades 1–49 only. For each facade of the split it
scores four label maps against the ground truth (unlabelled pixels left out):

- ``classifier``: the argmax of the likelihoods alone (and, for auto-context, of its stage 1 in
  ``classifier.stage1``);
- ``grammar``: artdeco.psml fitted to those likelihoods (frontal camera), divided by the label
  frequencies first (:func:`~workbench.artdeco.pixel_likelihoods`);
- ``oracle``: the grammar fitted to likelihoods made from the truth — what the grammar can express;
- ``perspective``: photo and truth warped to a turned camera, classified and fitted there.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import artdeco as A
from .cluster import engine
from .metrics import confusion, scores_from_confusion

VARIANTS = ("classifier", "grammar", "oracle", "perspective")
# the searcher for these problems: coordinate sweeps find bands and counts, CMA-ES and a compass
# search refine; at half the photo's resolution (scored at full resolution)
FIT = {"method": "robust", "scale": 0.5,
       "settings": {"sweeps": 2, "restarts": 0, "coarse_scale": 0.4, "coarse_evals": 600, "mid_evals": 300}}  # fmt: skip
# ``--quick``: about a fifth of the evaluations, for smoke runs and tests, never for reported numbers
QUICK_FIT = {"method": "robust", "scale": 0.25,
             "settings": {"sweeps": 1, "restarts": 0, "coarse_scale": 0.5, "coarse_evals": 200, "mid_evals": 100,
                          "fine_rounds": 0, "pattern_min": 4e-3}}  # fmt: skip


CLASSIFIER = "autocontext"  # the default likelihoods: stage 2 of the auto-context forest


def train_classifier(data: Path, indices=A.TRAIN, seed: int = 0, log=print, kind: str = CLASSIFIER):
    """The likelihoods on facades ``indices`` (pixels drawn uniformly: the label frequencies are
    the prior): ``kind`` "forest" (pixel features only) or "autocontext" (:mod:`workbench.autocontext`)."""
    from .autocontext import AutoContextForest
    from .classify import ForestClassifier

    if kind not in ("forest", "autocontext"):
        raise ValueError(f"unknown classifier {kind!r} for labelled photos; choose forest or autocontext")
    t = time.perf_counter()
    indices = available(data, indices)
    if not indices:
        raise ValueError(f"{data}: none of the training facades {A.TRAIN[0]}–{A.TRAIN[-1]} is there")
    imgs, targets = [], []
    for i in indices:
        img, lab = A.load_facade(data, i)
        imgs.append(img)
        targets.append(A.to_targets(lab))
    if kind == "forest":
        clf = ForestClassifier(A.LABELS, balanced=False, per_class=500, seed=seed).fit(imgs, targets)
    else:
        clf = AutoContextForest(A.LABELS, seed=seed).fit(imgs, targets, log=log)
    log(f"{kind} trained on {len(indices)} facades, {clf.trained_on} pixels, T = {clf.temperature:.2f}, "
        f"{time.perf_counter() - t:.0f} s")  # fmt: skip
    return clf


def available(data: Path, indices) -> tuple[int, ...]:
    """The facades of ``indices`` whose photo and labels are in ``data``."""
    d = Path(data)
    return tuple(i for i in indices if (d / "images" / f"facade_{i}.png").is_file()
                 and (d / "labels" / f"facade_{i}.png").is_file())  # fmt: skip


def fit_labels(problem: A.Problem, prob: np.ndarray, settings: dict = FIT) -> tuple[np.ndarray, dict]:
    """The fitted grammar's label map (dataset ids) at the problem's full resolution."""
    from .fit import fit, objective_for

    scene = problem.scene(prob)
    full = objective_for(scene)
    res = fit(scene, settings["method"], objective=full.scaled(settings["scale"]), **settings["settings"])
    info = {"seconds": res.seconds, "evaluations": res.evaluations, "params": full.params.as_dict(res.theta)}
    return A.to_classes(full.label_map(res.theta)), info


def _facade(job: tuple[str, int, float, float, dict], clf) -> dict:
    data, i, yaw, pitch, settings = job
    n = len(A.CLASSES)
    out: dict = {"index": i, "cm": {}, "maps": {}, "fits": {}, "seconds": {}}
    front = A.problem(Path(data), i)
    t = time.perf_counter()
    prob = clf.predict_proba(front.image)
    out["seconds"]["classifier"] = time.perf_counter() - t
    out["maps"]["classifier"] = A.to_classes(prob.argmax(0))
    if hasattr(clf, "stage1_proba"):  # auto-context: its first stage alone too
        out["maps"]["classifier_stage1"] = A.to_classes(clf.stage1_proba(front.image).argmax(0))
    out["maps"]["grammar"], out["fits"]["grammar"] = fit_labels(front, A.pixel_likelihoods(prob, clf.prior), settings)
    out["maps"]["oracle"], out["fits"]["oracle"] = fit_labels(front, A.oracle_probabilities(front.truth), settings)
    turned = A.problem(Path(data), i, perspective=True, yaw=yaw, pitch=pitch)
    t = time.perf_counter()
    tprob = clf.predict_proba(turned.image)
    out["seconds"]["perspective_classifier"] = time.perf_counter() - t
    out["maps"]["perspective"], out["fits"]["perspective"] = fit_labels(
        turned, A.pixel_likelihoods(tprob, clf.prior), settings)
    out["maps"]["perspective_classifier"] = A.to_classes(np.where(turned.valid, tprob.argmax(0), 0))
    for k, m in out["maps"].items():
        truth = turned.truth if k.startswith("perspective") else front.truth
        out["cm"][k] = confusion(m, truth, n)
    out["image"], out["truth"] = front.image, front.truth
    return out


def scores(cms: list[np.ndarray], seconds: list[float] | None = None) -> dict:
    """Pooled and per-image pixel accuracy, per-class accuracy (recall) and its mean over the
    classes present (the field's "class average"), mean IoU; seconds per image when given."""
    pooled = scores_from_confusion(np.sum(cms, 0), A.CLASSES)
    per_image = [np.trace(c) / c.sum() for c in cms if c.sum()]
    out = {"pixel_accuracy_pooled": pooled["pixel_accuracy"], "pixel_accuracy_mean": float(np.mean(per_image)),
           "per_class": pooled["per_class"], "class_average": float(np.mean(list(pooled["per_class"].values()))),
           "mean_iou": pooled["mean_iou"]}  # fmt: skip
    if seconds is not None:
        out["seconds_per_image"] = float(np.mean(seconds))
    return out


def _seconds(r: dict, variant: str) -> float:
    """What a variant costs per facade: its likelihoods, and its fit where it has one."""
    s = r["seconds"]
    fit = r["fits"].get(variant, {}).get("seconds", 0.0)
    return {"classifier": s["classifier"], "grammar": s["classifier"] + fit, "oracle": fit,
            "perspective": s["perspective_classifier"] + fit}[variant]  # fmt: skip


def side_by_side(r: dict) -> np.ndarray:
    """photo | classifier | grammar fit | truth, one facade."""
    from .overlay import label_image

    def colour(classes):
        lm = np.where(classes == 255, 0, classes.astype(np.int64) + 1).astype(np.uint8)
        return np.asarray(label_image(lm, A.LABELS).convert("RGB"))

    gap = np.full((r["image"].shape[0], 6, 3), 255, np.uint8)
    panels = [r["image"], colour(r["maps"]["classifier"]), colour(r["maps"]["grammar"]), colour(r["truth"])]
    return np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)


def run(data: Path, split: str = "test", *, workers: int = 2, out: Path | None = None, limit: int | None = None,
        yaw: float = 30.0, pitch: float = 10.0, examples: int = 3, quick: bool = False, scheduler: str | None = None,
        classifier: str = CLASSIFIER, log=print) -> dict:  # fmt: skip
    """The benchmark document (see the module docstring); side-by-side PNGs under ``out``."""
    from .io import write_image_atomic

    t0 = time.perf_counter()
    indices = available(data, {"test": A.TEST, "train": A.TRAIN}[split])[:limit]
    if not indices:
        raise ValueError(f"{data}: no {split} facades there")
    clf = train_classifier(data, log=log, kind=classifier)
    settings = QUICK_FIT if quick else FIT
    results = []
    with engine(scheduler, workers) as client:  # one task per facade, on Dask (cluster.py)
        shared = client.scatter(clf, broadcast=True)  # sent to every worker once
        jobs = [(str(data), i, yaw, pitch, settings) for i in indices]
        for fut in client.map(_facade, jobs, clf=shared, pure=False):
            r = fut.result()
            acc = {k: np.trace(c) / max(c.sum(), 1) for k, c in r["cm"].items()}
            log(f"facade_{r['index']:<3} classifier {acc['classifier']:.3f}  grammar {acc['grammar']:.3f}  "
                f"oracle {acc['oracle']:.3f}  perspective {acc['perspective']:.3f}  "
                f"({sum(f['seconds'] for f in r['fits'].values()):.0f} s of fitting)")  # fmt: skip
            if out is not None and len(results) < examples:
                write_image_atomic(Path(out) / f"facade_{r['index']}.png", side_by_side(r))
            results.append({"index": r["index"], "cm": r["cm"], "fits": r["fits"], "seconds": r["seconds"]})
    doc: dict = {"images": len(results), "split": split, "seconds": time.perf_counter() - t0}
    for v in VARIANTS:
        doc[v] = scores([r["cm"][v] for r in results], [_seconds(r, v) for r in results])
    doc["perspective"]["classifier"] = scores([r["cm"]["perspective_classifier"] for r in results])
    if "classifier_stage1" in results[0]["cm"]:
        doc["classifier"]["stage1"] = scores([r["cm"]["classifier_stage1"] for r in results])
    forest = {"kind": classifier, "temperature": clf.temperature, "pixels": clf.trained_on}
    doc["settings"] = {"fit": settings, "quick": quick, "yaw_deg": yaw, "pitch_deg": pitch,
                       "train": [A.TRAIN[0], A.TRAIN[-1]], "classifier": forest}  # fmt: skip
    doc["per_image"] = {f"facade_{r['index']}": {k: float(np.trace(c) / max(c.sum(), 1)) for k, c in r["cm"].items()}
                        for r in results}  # fmt: skip
    return doc


def table(doc: dict) -> str:
    lines = ["| variant | pooled acc | mean acc | class avg | mean IoU | " + " | ".join(A.CLASSES) + " |",
             "|---" * (5 + len(A.CLASSES)) + "|"]  # fmt: skip
    rows = [(v, doc[v]) for v in VARIANTS] + [("perspective classifier", doc["perspective"]["classifier"])]
    if "stage1" in doc["classifier"]:
        rows.insert(1, ("classifier, stage 1", doc["classifier"]["stage1"]))
    for name, s in rows:
        cells = [s["pixel_accuracy_pooled"], s["pixel_accuracy_mean"], s["class_average"], s["mean_iou"],
                 *(s["per_class"].get(c, float("nan")) for c in A.CLASSES)]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(f"{x * 100:.1f}" for x in cells) + " |")
    return "\n".join(lines)
