"""``workbench bench artdeco``: the whole method on real photographs, scored against truth.

The likelihoods (the auto-context forest, :mod:`workbench.autocontext`; ``--classifier forest``
for the pixel forest alone) are trained on facades 1–49 only (``--classifier FILE.joblib``: one
``classify --save`` stored, refused if it saw a test facade the run scores; ``cv5`` trains its own
classifiers of that kind, fold by fold). For each facade of the split it
scores these label maps against the ground truth (unlabelled pixels left out):

- ``classifier``: the argmax of the likelihoods alone (and, for auto-context, of its stage 1 in
  ``classifier.stage1``);
- ``grammar``: the facade grammar (artdeco_groups.psml, or ``--grammar``) fitted to those likelihoods
  (frontal camera), divided by the label frequencies first
  (:func:`~workbench.artdeco.pixel_likelihoods`), from the layout their profiles propose
  (:mod:`workbench.profiles`) — the paper's output;
- ``instances``: the fitted label map with each window, balcony, door and shop moved to those
  likelihoods on its own (:mod:`workbench.instances`), in its own row;
- ``guided``: the learned grammar-guided stage (:class:`~workbench.guided.GuidedForest`, trained
  here after the auto-context chain on the training facades' held-out posteriors and their
  grammar fits; in cv5 per fold; a stored ``FILE.joblib``'s own, when it was trained for this
  grammar), or, with the pixel forest or a file without one for this grammar, those
  likelihoods with the fitted label map as a prior (:func:`~workbench.guided.guided_labels`); in
  its own row;
- ``oracle``: the grammar fitted to likelihoods made from the truth — what the grammar can express;
  ``oracle_instances``: its instances moved to the truth the same way;
- ``perspective``: photo and truth warped to a turned camera, classified and fitted there.

``cv5`` (on request) repeats classifier, grammar, instances and guided in a 5-fold cross-validation over
every facade of the dataset, the folds fixed by :data:`FOLDS`.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import artdeco as A
from .cluster import engine, n_workers
from .likelihood import EPS
from .metrics import confusion, scores_from_confusion
from .parse import FIT, QUICK_FIT, fit_facade, fit_search

VARIANTS = ("classifier", "grammar", "instances", "guided", "oracle", "oracle_instances", "perspective")
OPTIONAL = ("oracle", "perspective")  # what ``skip`` may leave out (each a fit per facade)
NEEDS = {"oracle_instances": "oracle"}  # a variant made from another's fit, skipped with it
CV5 = ("classifier", "grammar", "instances", "guided")  # the variants that depend on the training facades
# the cross-validation's folds, fixed: facade i is in fold (i − 1) mod 5 (1, 6, 11, … in fold 0)
FOLDS = tuple(tuple(range(k + 1, 80, 5)) for k in range(5))


CLASSIFIER = "autocontext"  # the default likelihoods: the last stage of the auto-context chain


def train_classifier(data: Path, indices=A.TRAIN, seed: int = 0, log=print, kind: str = CLASSIFIER):
    """The likelihoods on facades ``indices`` (pixels drawn uniformly: the label frequencies are
    the prior): ``kind`` "forest" (pixel features only) or "autocontext" (:mod:`workbench.autocontext`)."""
    from .classify import ForestClassifier

    _check_kind(kind)
    t = time.perf_counter()
    indices, imgs, targets = _training_photos(data, indices)
    if kind == "forest":
        clf = ForestClassifier(A.LABELS, balanced=False, per_class=500, seed=seed).fit(imgs, targets)
    else:
        clf = _chain(seed).fit(imgs, targets, log=log)
    _trained(log, kind, indices, clf, t)
    return clf


def train_guided(data: Path, client, indices=A.TRAIN, *, settings: dict = FIT, grammar: Path | str = A.GRAMMAR,
                 seed: int = 0, log=print):  # fmt: skip
    """The auto-context chain on facades ``indices`` and the learned guided stage after it
    (:class:`~workbench.guided.GuidedForest`): the chain keeps each photo's posteriors from
    forests that did not see it, the grammar is fitted to each on ``client`` (as a test facade's
    is), and the guided forest learns from both. Returns (chain, guided); guided is None where
    no fit came back or the grammar's file changed while the workers read it."""
    from .guided import GuidedForest, text_sha256

    source = A.grammar_for(100, 100, grammar).source  # the stage applies to this grammar's fits only
    t = time.perf_counter()
    indices, imgs, targets = _training_photos(data, indices)
    clf = _chain(seed)
    held = clf.fit_held_out(imgs, targets, log=log, keep=True)
    _trained(log, "autocontext", indices, clf, t)
    t = time.perf_counter()
    jobs = [(str(data), i, settings, str(grammar), clf.prior) for i in indices]
    posteriors = client.scatter(held)  # to the workers directly, not inside the task graph (400 MB)
    keep, maps = [], []
    for k, fut in enumerate(client.map(_training_fit, jobs, posteriors, pure=False)):
        try:
            maps.append(fut.result())
            keep.append(k)
        except Exception as e:  # one facade's fit must not throw the chain's training away
            log(f"guided: facade_{indices[k]} left out of the guided stage's training: {type(e).__name__}: {e}")
    log(f"guided: the grammar fitted to {len(maps)} training facades' held-out likelihoods, "
        f"{time.perf_counter() - t:.0f} s")  # fmt: skip
    if not maps:
        log("guided: no training fit came back: no guided stage (the chain is kept)")
        return clf, None
    if A.grammar_for(100, 100, grammar).source != source:  # the workers read the file as it was then
        log(f"guided: {grammar} changed while the training fits read it: no guided stage (the chain is kept)")
        return clf, None
    t = time.perf_counter()
    # (the held-out posteriors are classified at every pixel, a test photo's at every 2nd and
    # interpolated: the guided forest sees a little smoother ones at test time)
    guided = GuidedForest(A.LABELS, grammar=Path(grammar).name, grammar_sha256=text_sha256(source),
                          fit_settings=settings)  # fmt: skip
    guided.fit([imgs[k] for k in keep], [targets[k] for k in keep], [held[k] for k in keep], maps,
               clf.chain[0].features)  # fmt: skip
    log(f"guided: trained on {guided.forest.trained_on} pixels, {time.perf_counter() - t:.0f} s")
    return clf, guided


def _check_kind(kind: str) -> None:
    if kind not in ("forest", "autocontext"):
        raise ValueError(f"unknown classifier {kind!r} for labelled photos; choose forest or autocontext")


def _chain(seed: int):
    from .autocontext import AutoContextForest

    return AutoContextForest(A.LABELS, seed=seed)


def _training_photos(data: Path, indices) -> tuple[tuple[int, ...], list, list]:
    indices = available(data, indices)
    if not indices:
        raise ValueError(f"{data}: none of the training facades {A.TRAIN[0]}–{A.TRAIN[-1]} is there")
    imgs, targets = [], []
    for i in indices:
        img, lab = A.load_facade(data, i)
        imgs.append(img)
        targets.append(A.to_targets(lab))
    return indices, imgs, targets


def _trained(log, kind: str, indices, clf, t: float) -> None:
    log(f"{kind} trained on {len(indices)} facades, {clf.trained_on} pixels, T = {clf.temperature:.2f}, "
        f"{time.perf_counter() - t:.0f} s")  # fmt: skip


def _training_fit(job: tuple, posterior: np.ndarray) -> np.ndarray:
    """A training facade's grammar fit to its held-out posteriors (runs in a worker)."""
    data, i, settings, grammar, prior = job
    fitted, _ = fit_labels(A.problem(Path(data), i), A.pixel_likelihoods(posterior, prior), settings, grammar)
    return fitted.astype(np.uint8)


def stored_classifier(path: Path | str, scored=()):
    """What ``workbench classify --dataset DIR --save FILE`` stored (a :class:`~workbench.parse.Stored`:
    the classifier, what it was trained on, its guided stage); refused when it does not say which
    facades, knows other labels, or was trained on any facade of ``scored`` (its scores would not
    be held out)."""
    from .parse import read_stored

    stored = read_stored(path)
    clf, about = stored.classifier, stored.about
    name = Path(path).name
    facades = about.get("facades")
    if not (isinstance(facades, (list, tuple)) and facades and all(isinstance(i, int) for i in facades)):
        raise ValueError(f"{path}: the file does not say which facades trained it (scribble-trained, or "
                         f"written before 2026-12-20); store one with `workbench classify --dataset DIR "
                         f"--save {name}` (it trains on 1–49)")  # fmt: skip
    if about.get("classifier", CLASSIFIER) not in ("autocontext", "forest"):
        raise ValueError(f"{path}: a {about['classifier']} classifier; the benchmark's are autocontext and forest")
    if tuple(getattr(clf, "labels", ())) != A.LABELS:
        raise ValueError(f"{path}: a classifier of other labels than the dataset's {', '.join(A.CLASSES)}")
    seen = sorted(set(facades) & set(scored))
    if seen:
        raise ValueError(f"{path}: trained on facades {', '.join(map(str, seen[:8]))}{' …' if len(seen) > 8 else ''}, "
                         "which this run scores: they would not be held out; store one trained on 1–49 "
                         f"(`workbench classify --dataset DIR --save {name}`: its default)")  # fmt: skip
    return stored


def available(data: Path, indices) -> tuple[int, ...]:
    """The facades of ``indices`` whose photo and labels are in ``data``."""
    d = Path(data)
    return tuple(i for i in indices if (d / "images" / f"facade_{i}.png").is_file()
                 and (d / "labels" / f"facade_{i}.png").is_file())  # fmt: skip


def fit_labels(problem: A.Problem, prob: np.ndarray, settings: dict = FIT,
               grammar: Path | str = A.GRAMMAR) -> tuple[np.ndarray, dict]:  # fmt: skip
    """The fitted grammar's label map (indices into LABELS) at the problem's full resolution."""
    scene = problem.scene(prob, grammar)
    full, res = fit_facade(scene, settings, frontal=problem.valid is None)
    info = {"seconds": res.seconds, "evaluations": res.evaluations, "params": full.params.as_dict(res.theta)}
    return full.label_map(res.theta), info


def _facade(job: tuple, clf, guided=None) -> dict:
    import warnings

    with warnings.catch_warnings():  # one facade per worker: its forests run on one core, as meant
        warnings.filterwarnings("ignore", "Inside a Dask worker", UserWarning)
        return _one_facade(job, clf, guided)


def _one_facade(job: tuple, clf, guided=None) -> dict:
    from .guided import guided_labels
    from .instances import refine_instances

    data, i, yaw, pitch, settings, skip, grammar = job
    n = len(A.CLASSES)
    out: dict = {"index": i, "cm": {}, "maps": {}, "fits": {}, "seconds": {}}
    front = A.problem(Path(data), i)
    t = time.perf_counter()
    f1 = clf.chain[0].features(front.image) if guided is not None else None  # the guided stage's too
    prob, stage1 = clf.predict_stages(front.image, features=f1) if hasattr(clf, "predict_stages") else (
        clf.predict_proba(front.image), None)  # fmt: skip
    out["seconds"]["classifier"] = time.perf_counter() - t
    out["maps"]["classifier"] = A.to_classes(prob.argmax(0))
    if stage1 is not None:  # auto-context: its first stage alone too
        out["maps"]["classifier_stage1"] = A.to_classes(stage1.argmax(0))
    lik = A.pixel_likelihoods(prob, clf.prior)
    fitted, out["fits"]["grammar"] = fit_labels(front, lik, settings, grammar)
    out["maps"]["grammar"] = A.to_classes(fitted)
    t = time.perf_counter()  # learned, or the fusion with the likelihoods as the fit saw them (clipped at EPS)
    out["maps"]["guided"] = A.to_classes(guided.predict(f1, prob, fitted) if guided is not None
                                         else guided_labels(np.clip(lik, EPS, 1.0), fitted))  # fmt: skip
    out["seconds"]["guided"] = time.perf_counter() - t
    t = time.perf_counter()
    out["maps"]["instances"] = A.to_classes(refine_instances(fitted, lik, A.LABELS))
    out["seconds"]["instances"] = time.perf_counter() - t
    if "oracle" not in skip:
        truth = A.oracle_probabilities(front.truth)
        fitted, out["fits"]["oracle"] = fit_labels(front, truth, settings, grammar)
        out["maps"]["oracle"] = A.to_classes(fitted)
        t = time.perf_counter()
        out["maps"]["oracle_instances"] = A.to_classes(refine_instances(fitted, truth, A.LABELS))
        out["seconds"]["oracle_instances"] = time.perf_counter() - t
    turned = A.problem(Path(data), i, perspective=True, yaw=yaw, pitch=pitch) if "perspective" not in skip else None
    if turned is not None:
        t = time.perf_counter()
        tprob = clf.predict_proba(turned.image)
        out["seconds"]["perspective_classifier"] = time.perf_counter() - t
        fitted, out["fits"]["perspective"] = fit_labels(turned, A.pixel_likelihoods(tprob, clf.prior), settings,
                                                       grammar)  # fmt: skip
        out["maps"]["perspective"] = A.to_classes(fitted)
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
    grammar = s["classifier"] + r["fits"]["grammar"]["seconds"]
    if variant == "oracle_instances":
        return r["fits"]["oracle"]["seconds"] + s["oracle_instances"]
    return {"classifier": s["classifier"], "grammar": grammar, "instances": grammar + s["instances"],
            "guided": grammar + s["guided"], "oracle": fit,
            "perspective": s.get("perspective_classifier", 0.0) + fit}[variant]  # fmt: skip


def side_by_side(r: dict) -> np.ndarray:
    """photo | classifier | grammar fit | guided | truth, one facade."""
    from .overlay import label_image

    def colour(classes):
        lm = np.where(classes == 255, 0, classes.astype(np.int64) + 1).astype(np.uint8)
        return np.asarray(label_image(lm, A.LABELS).convert("RGB"))

    gap = np.full((r["image"].shape[0], 6, 3), 255, np.uint8)
    panels = [r["image"], *(colour(r["maps"][k]) for k in ("classifier", "grammar", "guided")), colour(r["truth"])]
    return np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)


def _fits(client, data: Path, indices, clf, settings: dict, skip, yaw: float, pitch: float, log,
          on_result=None, grammar: Path | str = A.GRAMMAR, guided=None) -> list[dict]:  # fmt: skip
    """``_facade`` for each of ``indices`` on the cluster; the results without images and maps."""
    shared = client.scatter(clf, broadcast=True)  # sent to every worker once
    stage = client.scatter(guided, broadcast=True) if guided is not None else None
    jobs = [(str(data), i, yaw, pitch, settings, tuple(skip), str(grammar)) for i in indices]
    results = []
    for fut in client.map(_facade, jobs, clf=shared, guided=stage, pure=False):
        r = fut.result()
        acc = {k: np.trace(c) / max(c.sum(), 1) for k, c in r["cm"].items()}
        log(f"facade_{r['index']:<3} " + "  ".join(f"{k} {acc[k]:.3f}" for k in VARIANTS if k in acc)
            + f"  ({sum(f['seconds'] for f in r['fits'].values()):.0f} s of fitting)")  # fmt: skip
        if on_result is not None:
            on_result(r, len(results))
        results.append({"index": r["index"], "cm": r["cm"], "fits": r["fits"], "seconds": r["seconds"]})
    return results


def _scored(results: list[dict], variants) -> dict:
    return {v: scores([r["cm"][v] for r in results], [_seconds(r, v) for r in results]) for v in variants}


def cross_validate(data: Path, client, *, settings: dict, classifier: str, limit: int | None, log=print,
                   grammar: Path | str = A.GRAMMAR) -> dict:  # fmt: skip
    """The ``cv5`` block: for each fold of :data:`FOLDS`, likelihoods trained on the other four
    folds' facades and the fold's facades fitted; classifier, grammar and guided pooled over all."""
    results, folds = [], []
    for k, fold in enumerate(FOLDS):
        test = available(data, fold)[:limit]
        train = available(data, [i for j, f in enumerate(FOLDS) if j != k for i in f])
        if not test or len(train) < 2:
            continue
        log(f"cv5 fold {k + 1}/5: train on {len(train)} facades, score {len(test)}")
        clf, guided = _train(data, client, train, classifier, settings, grammar, log)
        fold_results = _fits(client, data, test, clf, settings, OPTIONAL, 0.0, 0.0, log, grammar=grammar,
                             guided=guided)  # fmt: skip
        folds.append({"fold": k, "facades": list(test), **{v: s["pixel_accuracy_pooled"]
                      for v, s in _scored(fold_results, CV5).items()}})  # fmt: skip
        results += fold_results
    if not results:
        raise ValueError(f"{data}: too few facades for a cross-validation (each fold needs two training photos)")
    return {"images": len(results), "folds": folds, "guided_method": _guided_kind(classifier), **_scored(results, CV5)}


def _guided_kind(classifier: str) -> str:
    """What the guided row is when the run trains ``classifier`` itself (see :func:`_train`)."""
    return "learned" if classifier == "autocontext" else "fusion"


def _train(data: Path, client, indices, classifier: str, settings: dict, grammar, log):
    """(likelihoods, guided stage): auto-context gets the learned guided stage, a pixel forest none."""
    if classifier == "autocontext":
        return train_guided(data, client, indices, settings=settings, grammar=grammar, log=log)
    return train_classifier(data, indices, log=log, kind=classifier), None


def run(data: Path, split: str = "test", *, workers: int = 2, out: Path | None = None, limit: int | None = None,
        yaw: float = 30.0, pitch: float = 10.0, examples: int = 3, quick: bool = False, scheduler: str | None = None,
        classifier: str = CLASSIFIER, skip: tuple[str, ...] = (), cv5: bool = False, fit: dict | None = None,
        grammar: Path | str = A.GRAMMAR, log=print) -> dict:  # fmt: skip
    """The benchmark document (see the module docstring); side-by-side PNGs under ``out``.
    ``skip``: variants of :data:`OPTIONAL` left out; ``cv5``: add the cross-validated block;
    ``fit``: the searcher (default :data:`FIT`, or :data:`QUICK_FIT` when ``quick``);
    ``grammar``: the facade grammar fitted (artdeco_groups.psml by default; checked before training);
    ``classifier``: "autocontext" or "forest", trained on 1–49 here, or the path of a FILE.joblib
    ``workbench classify --dataset DIR --save`` stored (:func:`stored_classifier` checks it)."""
    from .io import check_out, write_image_atomic

    if out is not None:
        check_out(out)  # now: the first image is written after the training
    bad = sorted(set(skip) - set(OPTIONAL))
    if bad:
        raise ValueError(f"cannot skip {', '.join(bad)}: only {', '.join(OPTIONAL)} can be left out")
    t0 = time.perf_counter()
    indices = available(data, {"test": A.TEST, "train": A.TRAIN}[split])[:limit]
    if not indices:
        raise ValueError(f"{data}: no {split} facades there")
    A.grammar_for(100, 100, grammar)  # a bad grammar fails now, not after the classifier's training
    settings = fit or (QUICK_FIT if quick else FIT)
    classifier_file = str(classifier) if str(classifier).endswith(".joblib") else None
    if classifier_file:  # trained before, by `classify --save`: checked to have seen none of the scored test facades
        # (--split train scores the training facades in-sample by design, a stored classifier's too)
        stored = stored_classifier(classifier, indices if split == "test" else ())
        clf, about, guided = stored.classifier, stored.about, stored.guided
        train, classifier = list(about["facades"]), about.get("classifier", CLASSIFIER)  # cv5 trains this kind
        g = A.grammar_for(100, 100, grammar)
        if guided is not None and not guided.applies_to(g.source):
            log(f"{classifier_file}: its guided stage learned from fits of {guided.grammar}, not of {grammar}: "
                "the guided row is the fusion")  # fmt: skip
            guided = None
        names = g.parameters.names
        if guided is not None and fit_search(guided.fit_settings, names) != fit_search(settings, names):
            log(f"{classifier_file}: its guided stage learned from fits of other search settings than this run's "
                "(settings.classifier.guided_fit says which)")  # fmt: skip
    else:
        _check_kind(classifier)  # now, not after the cluster has started

    def example(r, k):
        if out is not None and k < examples:
            write_image_atomic(Path(out) / f"facade_{r['index']}.png", side_by_side(r))

    with engine(scheduler, workers) as client:  # one task per facade, on Dask (cluster.py)
        if not classifier_file:
            train = list(available(data, A.TRAIN))
            clf, guided = _train(data, client, train, classifier, settings, grammar, log)
        t_fits = time.perf_counter()
        results = _fits(client, data, indices, clf, settings, skip, yaw, pitch, log, example, grammar, guided)
        wall = (time.perf_counter() - t_fits) / len(results)  # every variant of a facade, all workers
        workers = n_workers(client)  # a --scheduler cluster has its own count
        block = cross_validate(data, client, settings=settings, classifier=classifier, limit=limit,
                               log=log, grammar=grammar) if cv5 else None  # fmt: skip
    doc: dict = {"images": len(results), "split": split, "seconds": time.perf_counter() - t0,
                 "wall_seconds_per_image": wall, "workers": workers}
    doc.update(_scored(results, [v for v in VARIANTS if v not in skip and NEEDS.get(v) not in skip]))
    if "perspective" not in skip:
        doc["perspective"]["classifier"] = scores([r["cm"]["perspective_classifier"] for r in results])
    if "classifier_stage1" in results[0]["cm"]:
        doc["classifier"]["stage1"] = scores([r["cm"]["classifier_stage1"] for r in results])
    if block is not None:
        doc["cv5"] = block
    forest = {"kind": classifier, "temperature": clf.temperature, "pixels": clf.trained_on,
              "file": classifier_file, "facades": list(train),
              "guided_fit": guided.fit_settings if guided is not None else None}  # fmt: skip
    doc["settings"] = {"fit": settings, "grammar": str(grammar), "quick": quick, "yaw_deg": yaw, "pitch_deg": pitch,
                       "skipped": list(skip), "guided": "fusion" if guided is None else "learned",
                       "train": [min(train), max(train)], "classifier": forest,
                       "folds": [list(f) for f in FOLDS] if cv5 else None}  # fmt: skip
    doc["per_image"] = {f"facade_{r['index']}": {k: float(np.trace(c) / max(c.sum(), 1)) for k, c in r["cm"].items()}
                        for r in results}  # fmt: skip
    return doc


def table(doc: dict) -> str:
    lines = ["| variant | pooled acc | mean acc | class avg | mean IoU | " + " | ".join(A.CLASSES) + " |",
             "|---" * (5 + len(A.CLASSES)) + "|"]  # fmt: skip
    rows = [(v, doc[v]) for v in VARIANTS if v in doc]
    if "perspective" in doc:
        rows.append(("perspective classifier", doc["perspective"]["classifier"]))
    if "stage1" in doc["classifier"]:
        rows.insert(1, ("classifier, stage 1", doc["classifier"]["stage1"]))
    rows += [(f"cv5: {v}", doc["cv5"][v]) for v in CV5 if "cv5" in doc]
    for name, s in rows:
        cells = [s["pixel_accuracy_pooled"], s["pixel_accuracy_mean"], s["class_average"], s["mean_iou"],
                 *(s["per_class"].get(c, float("nan")) for c in A.CLASSES)]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(f"{x * 100:.1f}" for x in cells) + " |")
    return "\n".join(lines)
