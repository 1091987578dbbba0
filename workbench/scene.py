"""Scene files (``scene.toml``, DESIGN.md): grammar + θ0 + image + camera θv + likelihoods."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera, camera_from_dict
from .io import read_image
from .likelihood import Likelihood, load_likelihoods
from .model import BACKGROUND
from .psml import Grammar, ParameterSet, PSMLError, load_grammar, read_properties

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass(eq=False)
class Scene:
    """Everything one fit needs. ``labels[0]`` is always ``background``."""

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
        from dataclasses import replace

        if likelihood.labels != self.labels or likelihood.shape != self.likelihood.shape:
            raise PSMLError("new likelihoods must keep the scene's labels and image size",
                            file=str(self.path))  # fmt: skip
        return replace(self, likelihood=likelihood)


def _file(base: Path, value, key: str, scene: str) -> Path:
    if not isinstance(value, str) or not value:
        raise PSMLError(f"{key} must be a path string, got {value!r}", file=scene)
    p = (base / value).resolve()
    if not p.exists():
        raise PSMLError(f"{key} names a missing file: {value} (looked at {p})", file=scene)
    return p


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a ``scene.toml``; every problem is a :class:`PSMLError` naming a file."""
    path = Path(path)
    if path.is_dir():
        path = path / "scene.toml"
    name = str(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PSMLError("scene file not found", file=name,
                        hint="pass a scene.toml or a folder holding one") from None  # fmt: skip
    except tomllib.TOMLDecodeError as e:
        line, col = getattr(e, "lineno", None), getattr(e, "colno", None)
        raise PSMLError(f"bad TOML: {e}", file=name, line=line, column=col) from None
    except (OSError, UnicodeDecodeError) as e:
        raise PSMLError(f"cannot read scene: {e}", file=name) from None
    base = path.resolve().parent
    for key in ("grammar", "camera", "likelihoods"):
        if key not in doc:
            raise PSMLError(f"scene needs a {key!r} entry", file=name)
    props = read_properties(_file(base, doc["properties"], "properties", name)) \
        if "properties" in doc else None  # fmt: skip
    grammar = load_grammar(_file(base, doc["grammar"], "grammar", name), props)
    if not isinstance(doc["camera"], dict):
        raise PSMLError("[camera] must be a table", file=name)
    camera = camera_from_dict(doc["camera"], name)
    blur = doc.get("blur_sigma", 0.0)
    if isinstance(blur, bool) or not isinstance(blur, (int, float)) or blur < 0:
        raise PSMLError(f"blur_sigma must be a number ≥ 0, got {blur!r}", file=name)
    lk = doc["likelihoods"]
    if not isinstance(lk, dict) or not lk:
        raise PSMLError("[likelihoods] must map each label to an image", file=name)
    paths = {str(k).lower(): _file(base, v, f"likelihoods.{k}", name) for k, v in lk.items()}
    if "bg" in paths:
        paths[BACKGROUND] = paths.pop("bg")
    if BACKGROUND not in paths:
        raise PSMLError("[likelihoods] needs a 'background' image", file=name)
    paths = {BACKGROUND: paths.pop(BACKGROUND), **paths}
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
