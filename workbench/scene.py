"""Scene files (``scene.toml``, DESIGN.md): grammar + θ0 + image + camera θv + likelihoods."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .camera import Camera, camera_from_dict
from .io import read_image, read_toml
from .likelihood import Likelihood, load_likelihoods
from .model import BACKGROUND, MAX_LABELS, label_error
from .psml import Grammar, ParameterSet, PSMLError, load_grammar, read_properties


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything one fit needs. ``labels[0]`` is always ``background``. Immutable: a change
    (new likelihoods, a new grammar) is a new Scene (``dataclasses.replace``)."""

    path: Path
    grammar: Grammar
    camera: Camera
    image: np.ndarray  # (H, W, 3) uint8
    likelihood: Likelihood
    blur_sigma: float
    truth_params: dict[str, float] | None = None
    truth_labels: np.ndarray | None = None  # (H, W) uint8, 255 = unlabelled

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


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a ``scene.toml``; every problem is a :class:`PSMLError` naming a file."""
    if "\x00" in str(path):
        raise PSMLError("the scene path contains a NUL byte", file=repr(str(path)))
    path = Path(path)
    if path.is_dir():
        path = path / "scene.toml"
    name = str(path)
    if not path.exists():
        raise PSMLError("scene file not found", file=name,
                        hint="pass a scene.toml or a folder holding one")  # fmt: skip
    doc = read_toml(path, "scene")
    base = path.resolve().parent
    for key in ("grammar", "camera", "likelihoods"):
        if key not in doc:
            raise PSMLError(f"scene needs a {key!r} entry", file=name)
    props = read_properties(_file(base, doc["properties"], "properties", name)) \
        if "properties" in doc else None  # fmt: skip
    grammar = load_grammar(_file(base, doc["grammar"], "grammar", name), props, roots=(base,))
    if not isinstance(doc["camera"], dict):
        raise PSMLError("[camera] must be a table", file=name)
    camera = camera_from_dict(doc["camera"], name)
    blur = doc.get("blur_sigma", 0.0)
    blur_max = min(camera.width, camera.height) / 4
    if isinstance(blur, bool) or not isinstance(blur, (int, float)) or not 0 <= blur <= blur_max:
        raise PSMLError(f"blur_sigma must be a number in [0, {blur_max:g}] pixels (a quarter of the "
                        f"image's shorter side), got {blur!r}", file=name)  # fmt: skip
    paths = _likelihood_paths(doc["likelihoods"], base, name)
    rendered = [lab for lab in grammar.derive().labels if lab not in paths]
    if rendered:
        raise PSMLError(f"label(s) {', '.join(rendered)} are rendered by the grammar but have no "
                        "likelihood image", file=name,
                        hint="add them under [likelihoods]")  # fmt: skip
    likelihood = load_likelihoods(paths, width=camera.width, height=camera.height, blur_sigma=blur)
    image = read_image(_file(base, doc["image"], "image", name), mode="RGB") if "image" in doc \
        else np.zeros((camera.height, camera.width, 3), np.uint8)  # fmt: skip
    if image.shape[:2] != (camera.height, camera.width):
        raise PSMLError(f"image is {image.shape[1]}×{image.shape[0]}, the camera is "
                        f"{camera.width}×{camera.height}", file=str(base / doc["image"]))  # fmt: skip
    truth_params = truth_labels = None
    if isinstance(doc.get("truth"), dict):
        t = doc["truth"]
        if "properties" in t:
            tp = read_properties(_file(base, t["properties"], "truth.properties", name))
            truth_params = {n: tp.number(n) for n in grammar.parameters.names if n in tp}
        if "labels" in t:
            tl_path = _file(base, t["labels"], "truth.labels", name)
            truth_labels = read_image(tl_path)
            if truth_labels.ndim != 2 or truth_labels.shape != (camera.height, camera.width):
                raise PSMLError("truth labels must be an 8-bit label map of the camera's size",
                                file=str(tl_path))  # fmt: skip
    return Scene(path, grammar, camera, image, likelihood, float(blur), truth_params, truth_labels)
