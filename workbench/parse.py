"""A user's own rectified facade photo → likelihoods → the grammar fitted → labels and a model.

``workbench parse PHOTO --grammar G.psml [--classifier F.joblib] [--scribbles S.png] --out DIR``
is this module's :func:`parse` followed by :func:`workbench.fit.write_fit`. The photo is seen by
the frontal camera of :mod:`workbench.artdeco`: the grammar's frame (``facade.width`` ×
``facade.height``) is set to span the photo exactly, 10 units high, whatever its size.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import artdeco as A
from .guided import GuidedForest

if TYPE_CHECKING:
    from .fit import FitResult
    from .objective import Objective
    from .scene import Scene

# a lattice grammar's offsets (artdeco_lattice.psml): each storey's window row moved and resized
# (rowK.dy, rowK.dh) and its balconies resized (rowK.db, rowK.bf), each column's windows moved
# (colK.dx); fitted after the regular layout by two sweeps and the compass search at the fit's
# resolution, between them one CMA-ES generation at half of it (``mid_evals=0``: the ``cma``
# package stops only after its first generation) (the oracle on 1–49 88.27 → 90.17 %, fits on
# 40–49 82.29 → 82.24 %; docs/results.md)
LATTICE_OFFSETS = re.compile(r"(row\d+\.(dy|dh|db|bf)|col\d+\.dx)")
LATTICE_FIT = {"sweeps": 2, "restarts": 0, "coarse_scale": 1.0, "coarse_evals": 0, "mid_evals": 0,
               "fine_rounds": 0, "pattern_pick": "combine", "pattern_min": 4e-3}  # fmt: skip

# the searcher for these problems: from the layout the likelihoods' profiles propose (profiles.py;
# chosen on 40–49: grammar 77.2 → 80.1 %, and 1–49: oracle 83.5 → 85.4 %), coordinate sweeps find
# bands and counts, CMA-ES and a compass search refine; at half the photo's resolution (scored at
# full resolution). No wide CMA-ES after the sweeps, one compass search and no narrow CMA-ES rounds
# after it (chosen on 40–49: grammar 76.9 → 77.0 %, oracle 83.9 → 83.4 %, 20.4 → 9.4 s a fit; docs/results.md).
# The compass search combines its axis moves and stops below 4·10⁻³, its last step 5·10⁻³
# (2026-12-20; oracle on 1–49 88.11 → 88.12 %, fits on 40–49 81.90 → 82.01 %, 3,637 → 2,408
# evaluations a fit)
FIT = {"method": "robust", "scale": 0.5, "start": "profiles",
       "settings": {"sweeps": 2, "restarts": 0, "coarse_scale": 0.4, "coarse_evals": 0, "mid_evals": 300,
                    "fine_rounds": 0, "pattern_pick": "combine", "pattern_min": 4e-3},
       "lattice": LATTICE_FIT}  # fmt: skip
# ``--quick``: a third of the evaluations at a quarter of the pixels (facade 60: 778 against 2,089;
# the fit 2.1 against 4.4 s), for smoke runs and tests, never for reported numbers
QUICK_FIT = {"method": "robust", "scale": 0.25, "start": "profiles",
             "settings": {"sweeps": 1, "sweep_points": 9, "restarts": 0, "coarse_scale": 0.5, "coarse_evals": 0,
                          "mid_evals": 60, "fine_rounds": 0, "pattern_pick": "combine", "pattern_step": 0.02,
                          "pattern_min": 0.02},
             "lattice": {**LATTICE_FIT, "sweeps": 1, "sweep_points": 9, "pattern_min": 0.02}}  # fmt: skip


def fit_search(settings: dict, names) -> dict:
    """The part of ``settings`` that decides a fit of a grammar with these parameter ``names``:
    ``"lattice"`` only where there are offsets (a file stored before the key existed still
    records the same search for a grammar without them)."""
    if any(LATTICE_OFFSETS.fullmatch(n) for n in names):
        return settings
    return {k: v for k, v in settings.items() if k != "lattice"}


CLASSIFIER_SUFFIX = ".joblib"
# 2: the auto-context chain of three stages with edge and colour features and box-mean context;
# a version-1 auto-context file would feed its forests features of another width.
# 3: may hold the learned grammar-guided stage after the chain (``guided``)
CLASSIFIER_VERSION = 3


@dataclass(frozen=True)
class Stored:
    """What a classifier file holds: the classifier, what it was trained on (``about``) and,
    for an auto-context chain trained on labelled photos, the learned guided stage after it."""

    classifier: object
    about: dict
    guided: GuidedForest | None = None


def save_classifier(clf, path, about: dict | None = None, guided: GuidedForest | None = None) -> Path:
    """Store a trained classifier (joblib; atomically) with ``about``: what it was trained on
    (``facades``, the dataset's photos, lets ``bench artdeco --classifier FILE`` check that it
    scores only facades the classifier never saw), and ``guided``, the learned guided stage
    trained after it. It is a pickle; :func:`read_classifier` resolves only the names such a
    file holds, so a file cannot name other code to run; a crafted forest can still misbehave
    when it predicts (a tree's node indices are not checked), so load files you have reason to
    trust."""
    import io

    import joblib

    from .io import write_bytes_atomic

    path = Path(path)
    if path.suffix != CLASSIFIER_SUFFIX:
        raise ValueError(f"{path}: a classifier file ends in {CLASSIFIER_SUFFIX}")
    buf = io.BytesIO()
    doc = {"format": "workbench-classifier", "version": CLASSIFIER_VERSION if guided is not None else 2,
           "classifier": clf, "about": dict(about or {})}  # (a file without a stage stays readable by version 2)
    if guided is not None:
        doc["guided"] = guided
    joblib.dump(doc, buf, compress=("lz4", 3))  # zlib's files still load
    write_bytes_atomic(path, buf.getvalue())
    return path


def load_classifier(path):
    """A classifier :func:`save_classifier` wrote."""
    return read_classifier(path)[0]


class _Foreign(Exception):
    """A pickle names a global no classifier file names."""


# Every global a file of save_classifier's refers to (recorded from such files, each kind): an
# unpickler that resolves only these cannot be made to call os.system and the like.
_CLASSIFIER_GLOBALS = frozenset({
    ("joblib.numpy_pickle", "NumpyArrayWrapper"),
    ("numpy", "dtype"), ("numpy", "ndarray"),
    ("numpy._core.multiarray", "scalar"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy.core.multiarray", "_reconstruct"),
    ("sklearn.ensemble._forest", "RandomForestClassifier"),
    ("sklearn.tree._classes", "DecisionTreeClassifier"), ("sklearn.tree._tree", "Tree"),
    ("sklearn.mixture._gaussian_mixture", "GaussianMixture"),
    ("workbench.autocontext", "AutoContextForest"), ("workbench.autocontext", "_PositionForest"),
    ("workbench.classify", "ForestClassifier"), ("workbench.classify", "ColourGMM"),
    ("workbench.guided", "GuidedForest"),
})  # fmt: skip


def _load_restricted(path: Path):
    """joblib.load, but a global outside :data:`_CLASSIFIER_GLOBALS`, or an array of Python
    objects (joblib reads those with a second, plain unpickler), refuses the file before anything
    it names is called. A pickle runs whatever callables it names; a classifier's are these.
    (joblib ≥ 1.6: the unpickler and the file check below are its own, of that version.)"""
    import pickle

    from joblib import numpy_pickle as jp

    class PlainArray(jp.NumpyArrayWrapper):
        def read(self, unpickler, *args, **kw):
            if np.dtype(self.dtype).hasobject:
                raise _Foreign("an array of Python objects")
            return super().read(unpickler, *args, **kw)

    class Restricted(jp.NumpyUnpickler):
        def find_class(self, module, name):
            if (module, name) not in _CLASSIFIER_GLOBALS:
                raise _Foreign(f"{module}.{name}")
            if (module, name) == ("joblib.numpy_pickle", "NumpyArrayWrapper"):
                return PlainArray
            return super().find_class(module, name)

    with open(path, "rb") as f, jp._validate_fileobject_and_memmap(f, str(path), None) as (fobj, _):
        if isinstance(fobj, str):  # a pre-0.10 joblib file, loaded by joblib's old, open code
            raise pickle.UnpicklingError("a joblib file older than joblib 0.10")
        return Restricted(str(path), fobj, True, mmap_mode=None).load()


def read_classifier(path) -> tuple[object, dict]:
    """(classifier, about) from a file :func:`save_classifier` wrote; ``about`` is {} for a file
    that recorded nothing (scribble-trained, or written before 2026-12-20)."""
    stored = read_stored(path)
    return stored.classifier, stored.about


def read_stored(path) -> Stored:
    """Everything a file :func:`save_classifier` wrote (checked as :func:`read_classifier` says)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no classifier file there (expected a {CLASSIFIER_SUFFIX} file written by "
                         "`workbench classify --save`)")  # fmt: skip
    if path.suffix != CLASSIFIER_SUFFIX:
        raise ValueError(f"{path}: not a {CLASSIFIER_SUFFIX} file; a classifier is the {CLASSIFIER_SUFFIX} file "
                         "that `workbench classify --save FILE.joblib` writes")  # fmt: skip
    try:
        doc = _load_restricted(path)
    except _Foreign as e:
        raise ValueError(f"{path}: not a classifier written by `workbench classify --save`: it refers to "
                         f"{e}, which such a file never does (loading it could run code), so it was "
                         "not loaded") from None  # fmt: skip
    except Exception as e:  # a truncated or foreign file: what broke means nothing to its user
        raise ValueError(f"{path}: not a classifier file written by `workbench classify --save` (it does not "
                         f"read as one: {type(e).__name__}); train one again, or give the right file") from None
    if not isinstance(doc, dict) or doc.get("format") != "workbench-classifier":
        raise ValueError(f"{path}: not a classifier written by `workbench classify --save`")
    from .autocontext import AutoContextForest

    if why := _malformed(doc):
        raise ValueError(f"{path}: not a classifier written by `workbench classify --save` ({why}); train one "
                         "again, or give the right file")  # fmt: skip
    version = doc.get("version", 1)
    if version > CLASSIFIER_VERSION:
        raise ValueError(f"{path}: written by a newer workbench (classifier file version {version}); update it")
    if version < 2 and isinstance(doc["classifier"], AutoContextForest):
        raise ValueError(f"{path}: an auto-context classifier from an older workbench, whose features have "
                         "changed since; train it again with `workbench classify --dataset DIR --save "
                         f"{path.name}`")  # fmt: skip
    about, guided = doc.get("about"), doc.get("guided")
    if guided is not None and not _stage_of(guided, doc["classifier"]):
        raise ValueError(f"{path}: its guided stage does not belong to its classifier; train it again with "
                         f"`workbench classify --dataset DIR --save {path.name}`")  # fmt: skip
    return Stored(doc["classifier"], dict(about) if isinstance(about, dict) else {}, guided)


def _malformed(doc: dict) -> str | None:
    """What makes a file's contents no classifier of save_classifier's, or None: the unpickler
    admits only the right classes, but not that they sit where they belong, trained."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.mixture import GaussianMixture

    from .autocontext import AutoContextForest
    from .classify import ColourGMM, ForestClassifier

    version = doc.get("version", 1)
    if type(version) is not int or version < 1:
        return f"its version is {version!r}, not a whole number"
    if "classifier" not in doc:
        return "it holds no classifier"
    clf = doc["classifier"]
    if isinstance(clf, AutoContextForest):
        parts = getattr(clf, "chain", None)
        if not isinstance(parts, tuple) or not parts or not all(isinstance(c, ForestClassifier) for c in parts):
            return "its auto-context chain holds no trained forests"
    elif isinstance(clf, (ForestClassifier, ColourGMM)):
        parts = (clf,)
    else:
        return f"its classifier is of type {type(clf).__name__}, not one of the workbench's"
    labels = getattr(clf, "labels", None)
    if not isinstance(labels, tuple) or len(labels) < 2 or not all(isinstance(x, str) for x in labels):
        return "its classifier has no labels"
    for c in parts:
        prior, t = getattr(c, "prior", None), getattr(c, "temperature", None)
        trained = (isinstance(getattr(c, "_rf", None), RandomForestClassifier) if isinstance(c, ForestClassifier)
                   else isinstance(getattr(c, "_gmms", None), dict)
                   and all(isinstance(g, GaussianMixture) for g in c._gmms.values()))  # fmt: skip
        number = isinstance(t, (float, int)) and not isinstance(t, bool) and 0 < t < np.inf
        if (getattr(c, "labels", None) != labels or not trained or not number or not isinstance(prior, np.ndarray)
                or prior.shape != (len(labels),) or prior.dtype != np.float64 or not np.isfinite(prior).all()):
            return "its classifier is not a trained one"
    return None


def _stage_of(guided, clf) -> bool:
    """Whether ``guided`` is a trained guided stage of the auto-context chain ``clf``."""
    from .autocontext import AutoContextForest
    from .classify import ForestClassifier

    return (isinstance(guided, GuidedForest) and isinstance(clf, AutoContextForest)
            and isinstance(guided.labels, tuple) and guided.labels == tuple(clf.labels)
            and isinstance(guided.forest, ForestClassifier) and guided.forest.trained_on > 0
            and isinstance(guided.grammar, str) and isinstance(guided.grammar_sha256, str))  # fmt: skip


def check_labels(classifier, labels: tuple[str, ...]) -> None:
    """A classifier's labels must be the scene's, in order."""
    if tuple(classifier.labels) != tuple(labels):
        raise ValueError(f"the classifier knows {', '.join(classifier.labels)}; the scene's labels are "
                         f"{', '.join(labels)}")  # fmt: skip


def classifier_likelihoods(classifier, image: np.ndarray, labels: tuple[str, ...],
                           posterior: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """p(x | L) ∝ p(L | x) / p(L) (len(labels), H, W) float32 from a trained classifier whose
    labels must be ``labels``: the posteriors (``posterior`` when already computed) divided by
    the label frequencies it learned, which the grammar's layout would otherwise count twice."""
    check_labels(classifier, labels)
    p = classifier.predict_proba(image) if posterior is None else posterior
    return A.pixel_likelihoods(p, classifier.prior, background=True).astype(np.float32)


def photo_likelihoods(image: np.ndarray, labels: tuple[str, ...], classifier=None, scribbles=None,
                      posterior: np.ndarray | None = None, names: tuple[str, str] | None = None) -> np.ndarray:  # fmt: skip
    """p(x | L) (len(labels), H, W) from a stored classifier, the photo's scribbles, or both
    (their likelihoods multiplied: independent evidence). ``posterior``: the classifier's
    posteriors of ``image``, when already computed; ``names``: the scribbles' and the photo's
    files, for messages."""
    from .classify import classify_scribbles

    if classifier is None and scribbles is None:
        raise ValueError("give --classifier FILE (trained by `workbench classify --save`) or --scribbles S.png")
    q = np.ones((len(labels), *image.shape[:2]), np.float64)
    if classifier is not None:
        q *= classifier_likelihoods(classifier, image, labels, posterior)
    if scribbles is not None:
        prob, clf = classify_scribbles(image, scribbles, labels, names=names)
        q *= classifier_likelihoods(clf, image, labels, prob)
    q[0] = 0.0  # the facade fills the photo: background is never likely
    return (q / np.maximum(q.sum(0, keepdims=True), 1e-300)).astype(np.float32)


@dataclass(frozen=True)
class Parsed:
    """:func:`parse`'s result: the scene and objective fitted, the fit, its label map
    (``labels``, the paper's output), and the grammar-guided labels (``guided``), both indices
    into the scene's labels, ``guided`` made by ``guided_method`` "learned" (a stored
    :class:`~workbench.guided.GuidedForest` for this grammar) or "fusion"
    (:func:`~workbench.guided.guided_labels`); ``note`` says why a stored stage was not used."""

    scene: Scene
    objective: Objective
    result: FitResult
    labels: np.ndarray
    guided: np.ndarray
    guided_method: str
    note: str = ""


def parse(photo, grammar_path, *, classifier=None, scribbles=None, labels: tuple[str, ...] = A.LABELS,
          settings: dict | None = None, guided: GuidedForest | None = None) -> Parsed:  # fmt: skip
    """Fit ``grammar_path`` to ``photo`` (a path or an (H, W, 3) array). ``classifier``: a
    classifier, or the path of a file of :func:`save_classifier`'s (whose guided stage, if it
    has one, comes with it and replaces ``guided``); ``guided``: a learned guided stage for an
    in-memory auto-context classifier; ``scribbles``: an RGBA array or path. With scribbles, or
    a stage trained for another grammar's text, ``guided`` is the fusion and ``note`` says why."""
    from .classify import photo_size_error, read_photo
    from .guided import guided_labels
    from .likelihood import from_probabilities
    from .scene import Scene

    if isinstance(photo, (str, Path)):
        image = read_photo(photo)
    elif why := photo_size_error((image := np.asarray(photo)).shape[1], image.shape[0]):
        raise ValueError(why)
    if isinstance(classifier, (str, Path)):
        stored = read_stored(classifier)
        classifier, guided = stored.classifier, stored.guided
    names = None
    if isinstance(scribbles, (str, Path)):
        from .classify import read_scribbles

        names = (str(scribbles), str(photo) if isinstance(photo, (str, Path)) else "given")
        scribbles = read_scribbles(scribbles, image, names[1])  # now, not after seconds of the classifier's features
    h, w = image.shape[:2]
    grammar = A.grammar_for(w, h, grammar_path, labels)
    if classifier is not None:  # before seconds of features
        check_labels(classifier, labels)
    if guided is not None and not _stage_of(guided, classifier):
        raise ValueError("guided= is a trained GuidedForest of the auto-context classifier given with it")
    note = ""
    if guided is not None and not guided.applies_to(grammar.source):
        note = (f"the classifier's guided stage learned from fits of {guided.grammar or 'another grammar'}, not "
                f"of {Path(str(grammar_path)).name} as it is now: the fusion made guided.png instead")  # fmt: skip
        guided = None
    if guided is not None and scribbles is not None:  # the stage never saw scribbles (the page does the same)
        note = "the classifier's guided stage knows nothing of scribbles: the fusion made guided.png instead"
        guided = None
    f1 = posterior = None
    if guided is not None:  # the chain's first-stage features, which the guided stage reads too
        f1 = classifier.chain[0].features(image)
        posterior = classifier.predict_proba(image, features=f1)
    prob = photo_likelihoods(image, labels, classifier, scribbles, posterior, names)
    scene = Scene(Path(photo if isinstance(photo, (str, Path)) else "photo"), grammar, A.frontal_camera(w, h),
                  image, from_probabilities(prob, labels), 0.0)  # fmt: skip
    full, result = fit_facade(scene, settings or FIT)
    fitted = full.label_map(result.theta)
    if guided is not None:
        return Parsed(scene, full, result, fitted, guided.predict(f1, posterior, fitted), "learned")
    return Parsed(scene, full, result, fitted, guided_labels(scene.likelihood.prob, fitted), "fusion", note)


def fit_facade(scene: Scene, settings: dict = FIT, frontal: bool = True) -> tuple[Objective, FitResult]:
    """A facade scene fitted as ``settings`` say; returns (full-resolution objective, FitResult).
    With ``settings["start"] == "profiles"`` and a frontal photo the search starts where the
    likelihoods' profiles put bays and storeys (:mod:`workbench.profiles`), else at the defaults;
    the result's seconds, evaluations and renders count that start too. The facade's size is the
    camera's (the frontal camera spans it, as :func:`~workbench.artdeco.grammar_for` frames it).

    A grammar with lattice offsets (:data:`LATTICE_OFFSETS`, ``artdeco_lattice.psml``) is fitted in two
    stages: first with every offset held at its value (the regular facade, as the other grammars
    are fitted), then the offsets alone with ``settings["lattice"]`` (each storey's and column's
    offset moves only its own windows, so they are searched apart from the layout that places them)."""
    from dataclasses import replace

    from .fit import fit, objective_for
    from .profiles import best_start

    names = scene.grammar.parameters.names
    offsets = [n for n in names if LATTICE_OFFSETS.fullmatch(n)] if settings.get("lattice") else []
    full = objective_for(scene)
    scaled = full.scaled(settings["scale"])
    obj = scaled.holding(offsets) if offsets else scaled
    t0, ev0, r0 = time.perf_counter(), obj.evaluations, obj.renders
    theta0 = None
    if frontal and settings.get("start") == "profiles":
        theta0 = best_start(obj, scene.likelihood, A.facade_size(scene.camera.width, scene.camera.height))
    res = fit(scene, settings["method"], objective=obj, theta0=theta0, **settings["settings"])
    more = fit_offsets(scene, scaled, res.theta, offsets, settings) if offsets else None
    if more is not None:  # the counters are shared: the second stage's history goes on from the first's
        last = res.iterations  # (its first entry is the first stage's answer, already there)
        res = replace(more, theta0=res.theta0, initial_energy=res.initial_energy,
                      history=res.history + [replace(h, index=h.index + last) for h in more.history[1:]])  # fmt: skip
    return full, replace(res, seconds=time.perf_counter() - t0, evaluations=obj.evaluations - ev0,
                         renders=obj.renders - r0)  # fmt: skip


def fit_offsets(scene: Scene, objective: Objective, theta: np.ndarray, offsets: list[str],
                settings: dict = FIT) -> FitResult | None:  # fmt: skip
    """The lattice stage of :func:`fit_facade`: from θ, the ``offsets`` alone searched on
    ``objective`` (every other parameter held), those of them that move a terminal at θ; with
    ``settings["method"]`` and ``settings["lattice"]``. None when none moves anything."""
    from .fit import fit

    names = scene.grammar.parameters.names
    moving = _moving(scene.grammar, np.asarray(theta)[: len(names)], offsets)
    if not moving:
        return None
    held = objective.holding([n for n in names if n not in moving])
    return fit(scene, settings["method"], objective=held, theta0=theta, **settings["lattice"])


def _moving(grammar, theta: np.ndarray, offsets: list[str]) -> list[str]:
    """The ``offsets`` that move a terminal at θ: a storey or column the layout does not have
    (row7 on a facade of five storeys) changes nothing, and searching it would cost evaluations."""
    ps = grammar.parameters
    at = [ps.names.index(n) for n in offsets]
    values = np.repeat(np.asarray(theta, float)[None], 2 * len(at) + 1, axis=0)
    for k, j in enumerate(at):  # a quarter of the range up and down (a clamp can hide one side)
        quarter = 0.25 * (ps.upper[j] - ps.lower[j])
        values[1 + 2 * k, j] = min(values[0, j] + quarter, ps.upper[j])
        values[2 + 2 * k, j] = max(values[0, j] - quarter, ps.lower[j])
    _, twin = grammar.derive_models([ps.as_dict(v) for v in values]).distinct()
    return [n for k, n in enumerate(offsets) if twin[1 + 2 * k] != twin[0] or twin[2 + 2 * k] != twin[0]]
