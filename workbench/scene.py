"""Scene files (``scene.toml``, DESIGN.md): grammar + θ0 + one or more views (image, camera θv,
likelihoods, optional truth labels)."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .camera import Camera, camera_from_dict
from .io import read_image, read_toml
from .likelihood import Likelihood, load_likelihoods
from .model import BACKGROUND, MAX_LABELS, label_error
from .psml import Grammar, ParameterSet, PSMLError, load_grammar, read_properties

MAX_VIEWS = 16
_VIEW_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]{0,63}\Z")
VIEW_NAME_RULE = "letters, digits, _ or -, starting with a letter or _, at most 64 characters"


def is_view_name(key) -> bool:
    """Whether ``key`` may name a view of a multi-view scene (it names the view's folder)."""
    return isinstance(key, str) and bool(_VIEW_NAME.match(key))


@dataclass(frozen=True, eq=False)
class View:
    """One photograph of the object: its camera, image, likelihoods and optional truth labels."""

    name: str
    camera: Camera
    image: np.ndarray  # (H, W, 3) uint8
    likelihood: Likelihood
    truth_labels: np.ndarray | None = None  # (H, W) uint8, 255 = unlabelled


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything one fit needs. ``labels[0]`` is always ``background``. Immutable: a change
    (new likelihoods, a new grammar) is a new Scene (``dataclasses.replace``).

    ``camera``, ``image``, ``likelihood`` and ``truth_labels`` are the first view's; a multi-view
    scene (DESIGN.md "Multi-view scenes") holds the others in ``others``, and every view shares
    θg, the labels and the truth parameters. :meth:`view` gives any view as a one-view Scene.
    """

    path: Path
    grammar: Grammar
    camera: Camera
    image: np.ndarray  # (H, W, 3) uint8
    likelihood: Likelihood
    blur_sigma: float
    truth_params: dict[str, float] | None = None
    truth_labels: np.ndarray | None = None  # (H, W) uint8, 255 = unlabelled
    name: str = ""  # the first view's name; "" in a one-view scene
    others: tuple[View, ...] = ()

    @property
    def views(self) -> tuple[View, ...]:
        return (View(self.name, self.camera, self.image, self.likelihood, self.truth_labels), *self.others)

    @property
    def view_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.views)

    def view(self, i: int) -> Scene:
        """View ``i`` as a one-view scene (same grammar, θ0 and truth parameters)."""
        if i == 0:
            return replace(self, others=())
        v = self.others[i - 1]
        return replace(self, camera=v.camera, image=v.image, likelihood=v.likelihood,
                       truth_labels=v.truth_labels, name=v.name, others=())  # fmt: skip

    def with_view(self, i: int, one: Scene) -> Scene:
        """This scene with view ``i`` replaced by the one-view scene ``one``'s (e.g. new likelihoods)."""
        if i == 0:
            return replace(self, camera=one.camera, image=one.image, likelihood=one.likelihood,
                           truth_labels=one.truth_labels)  # fmt: skip
        others = list(self.others)
        others[i - 1] = View(others[i - 1].name, one.camera, one.image, one.likelihood, one.truth_labels)
        return replace(self, others=tuple(others))

    @property
    def labels(self) -> tuple[str, ...]:
        return self.likelihood.labels

    @property
    def label_ids(self) -> dict[str, int]:
        return {lab: k for k, lab in enumerate(self.labels)}

    @property
    def parameters(self) -> ParameterSet:
        """θ0 with bounds: the scene's starting guess."""
        return self.grammar.parameters

    def with_likelihood(self, likelihood: Likelihood) -> Scene:
        if likelihood.labels != self.labels or likelihood.shape != self.likelihood.shape:
            raise PSMLError("new likelihoods must keep the scene's labels and image size",
                            file=str(self.path))  # fmt: skip
        return replace(self, likelihood=likelihood)

    def with_grammar(self, grammar: Grammar) -> Scene:
        """The scene scored with another grammar, which may render only the scene's labels."""
        missing = [lab for lab in grammar.derive().labels if lab not in self.labels]
        if missing:
            raise PSMLError(f"label(s) {', '.join(missing)} have no likelihood image in this scene",
                            file=grammar.file, hint="label terminals with the scene's labels: "
                            + ", ".join(self.labels[1:]))  # fmt: skip
        return replace(self, grammar=grammar)


def _file(base: Path, value, key: str, scene: str) -> Path:
    if not isinstance(value, str) or not value or "\x00" in value:
        raise PSMLError(f"{key} must be a path string, got {value!r}", file=scene)
    p = (base / value).resolve()
    if not p.exists():
        raise PSMLError(f"{key} names a missing file: {value} (looked at {p})", file=scene)
    return p


def _likelihood_paths(table, base: Path, name: str) -> dict[str, Path]:
    """``[likelihoods]`` as label → image path, background first; labels are identifiers and
    unique after lower-casing (``bg`` is ``background``)."""
    if not isinstance(table, dict) or not table:
        raise PSMLError("[likelihoods] must map each label to an image", file=name)
    paths: dict[str, Path] = {}
    keys: dict[str, str] = {}
    for key, value in table.items():
        if err := label_error(key):
            raise PSMLError(f"[likelihoods] {err}", file=name)
        label = BACKGROUND if key.lower() == "bg" else key.lower()
        if label in paths:
            raise PSMLError(f"[likelihoods] {keys[label]!r} and {key!r} name the same label {label!r}",
                            file=name, hint="labels compare case-insensitively, and bg is background")  # fmt: skip
        keys[label] = key
        paths[label] = _file(base, value, f"likelihoods.{key}", name)
    if BACKGROUND not in paths:
        raise PSMLError("[likelihoods] needs a 'background' image", file=name)
    if len(paths) > MAX_LABELS + 1:
        raise PSMLError(f"[likelihoods] has {len(paths) - 1} labels besides background; at most {MAX_LABELS}",
                        file=name)  # fmt: skip
    return {BACKGROUND: paths.pop(BACKGROUND), **paths}


def scene_file(path: str | os.PathLike) -> Path:
    """The ``scene.toml`` that ``path`` (the file, or a folder holding it) names, if it exists."""
    if "\x00" in str(path):
        raise PSMLError("the scene path contains a NUL byte", file=repr(str(path)))
    path = Path(path)
    if path.is_dir():
        path = path / "scene.toml"
    if not path.exists():
        raise PSMLError("scene file not found", file=str(path),
                        hint="pass a scene.toml or a folder holding one" + _nearby_scene(path))  # fmt: skip
    if path.is_file() and path.suffix.lower() in (".psml", ".properties", ".png", ".jpg", ".jpeg"):  # a part of one
        raise PSMLError(f"this is a {path.suffix.lower()[1:]} file, not a scene", file=str(path),
                        hint="pass a scene.toml or a folder holding one; `workbench synth` makes one from a "
                             "grammar (see the README's quick start), `workbench parse` fits a photo")  # fmt: skip
    return path


def _nearby_scene(missing: Path) -> str:
    """``; did you mean F?`` for the scene folder beside ``missing`` whose name is closest (a
    typo in a folder name), or nothing."""
    import difflib
    import itertools

    folder = missing.parent.parent if missing.name == "scene.toml" else missing.parent
    typed = (missing.parent if missing.name == "scene.toml" else missing).name
    try:  # a look at the first few thousand entries, not a walk of a huge folder
        names = [d.name for d in itertools.islice(folder.iterdir(), 5000) if (d / "scene.toml").is_file()]
    except OSError:
        return ""
    close = difflib.get_close_matches(typed, names, n=1, cutoff=0.75)
    return f"; did you mean {folder / close[0]}?" if close else ""


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a ``scene.toml``; every problem is a :class:`PSMLError` naming a file."""
    path = scene_file(path)
    name = str(path)
    doc = read_toml(path, "scene")
    base = path.resolve().parent
    if "grammar" not in doc:
        raise PSMLError("scene needs a 'grammar' entry", file=name)
    tables = _view_tables(doc, name)
    props = read_properties(_file(base, doc["properties"], "properties", name)) \
        if "properties" in doc else None  # fmt: skip
    grammar = load_grammar(_file(base, doc["grammar"], "grammar", name), props, roots=(base,))
    blur = doc.get("blur_sigma", 0.0)  # checked against each view's image size
    rendered = grammar.derive().labels
    views = [_load_view(t, key, base, name, rendered, blur) for key, t in tables]
    labels = views[0].likelihood.labels
    for v in views[1:]:
        if set(v.likelihood.labels) != set(labels):
            raise PSMLError(f"view {v.name!r} lists the labels {', '.join(v.likelihood.labels)} but view "
                            f"{views[0].name!r} lists {', '.join(labels)}", file=name,
                            hint="every view must list the same labels under [views.likelihoods]")  # fmt: skip
    views = [views[0], *(replace(v, likelihood=v.likelihood.reordered(labels)) for v in views[1:])]
    truth_params = None
    truth = doc.get("truth")
    if truth is not None and not isinstance(truth, dict):
        raise PSMLError("[truth] must be a table", file=name)
    if truth and "properties" in truth:
        tp = read_properties(_file(base, truth["properties"], "truth.properties", name))
        truth_params = {n: tp.number(n) for n in grammar.parameters.names if n in tp}
    if truth and "labels" in truth and "views" in doc:
        raise PSMLError("[truth] labels is per view in a multi-view scene", file=name,
                        hint="move it to each [views.truth] table")  # fmt: skip
    v0 = views[0]
    return Scene(path, grammar, v0.camera, v0.image, v0.likelihood, float(blur), truth_params,
                 v0.truth_labels, v0.name, tuple(views[1:]))  # fmt: skip


def _view_tables(doc: dict, name: str) -> list[tuple[str, dict]]:
    """(view name, table) per view: ``[[views]]``, or the top level of a one-view scene."""
    if "views" not in doc:
        for key in ("camera", "likelihoods"):
            if key not in doc:
                raise PSMLError(f"scene needs a {key!r} entry (or [[views]] tables)", file=name)
        return [("", {**doc, "truth": doc.get("truth") if isinstance(doc.get("truth"), dict) else {}})]
    both = [k for k in ("image", "camera", "likelihoods") if k in doc]
    if both:
        raise PSMLError(f"the scene has both [[views]] and a top-level {', '.join(both)}", file=name,
                        hint="a multi-view scene puts each view's image, camera and likelihoods "
                        "inside its [[views]] table")  # fmt: skip
    views = doc["views"]
    if not isinstance(views, list) or not views or not all(isinstance(v, dict) for v in views):
        raise PSMLError("views must be one or more [[views]] tables", file=name)
    if len(views) > MAX_VIEWS:
        raise PSMLError(f"the scene has {len(views)} views; at most {MAX_VIEWS}", file=name)
    out, seen = [], {}
    for k, v in enumerate(views, 1):
        key = v.get("name")
        if not is_view_name(key):
            raise PSMLError(f"view {k} needs a name: {VIEW_NAME_RULE}; got {key!r}", file=name,
                            hint="it names the view's sub-folder in render and fit output")  # fmt: skip
        if key.lower() in seen:
            raise PSMLError(f"views {seen[key.lower()]} and {k} are both named {key!r}", file=name,
                            hint="view names must differ (case-insensitively: they name folders)")  # fmt: skip
        seen[key.lower()] = k
        for need in ("camera", "likelihoods"):
            if need not in v:
                raise PSMLError(f"view {key!r} needs a [views.{need}] table", file=name)
        out.append((key, v))
    return out


def _load_view(t: dict, key: str, base: Path, name: str, rendered, blur) -> View:
    at = f"views.{key}." if key else ""  # where a key sits, for messages
    if not isinstance(t["camera"], dict):
        raise PSMLError(f"[{at}camera] must be a table", file=name)
    camera = camera_from_dict(t["camera"], name)
    blur_max = min(camera.width, camera.height) / 4
    if isinstance(blur, bool) or not isinstance(blur, (int, float)) or not 0 <= blur <= blur_max:
        raise PSMLError(f"blur_sigma must be a number in [0, {blur_max:g}] pixels (a quarter of the "
                        f"image's shorter side{f' in view {key!r}' if key else ''}), got {blur!r}", file=name)  # fmt: skip
    paths = _likelihood_paths(t["likelihoods"], base, name)
    missing = [lab for lab in rendered if lab not in paths]
    if missing:
        raise PSMLError(f"label(s) {', '.join(missing)} are rendered by the grammar but have no "
                        f"likelihood image{f' in view {key!r}' if key else ''}", file=name,
                        hint=f"add them under [{at}likelihoods]")  # fmt: skip
    likelihood = load_likelihoods(paths, width=camera.width, height=camera.height, blur_sigma=float(blur))
    size = (camera.height, camera.width)
    image = read_image(_file(base, t["image"], f"{at}image", name), mode="RGB", shape=size) if "image" in t \
        else np.zeros((*size, 3), np.uint8)  # fmt: skip
    truth_labels = None
    truth = t.get("truth", {})
    if not isinstance(truth, dict):
        raise PSMLError(f"[{at}truth] must be a table", file=name)
    if "labels" in truth:
        tl_path = _file(base, truth["labels"], f"{at}truth.labels", name)
        truth_labels = read_image(tl_path, shape=size)
        if truth_labels.ndim != 2:
            raise PSMLError("truth labels must be an 8-bit label map of the camera's size",
                            file=str(tl_path))  # fmt: skip
    return View(key, camera, image, likelihood, truth_labels)
