"""The Paris Art-deco facades (Gadde, Marlet & Paragios, IJCV 2016) as fitting problems.

A rectified photograph is seen by a frontal camera whose image spans the facade plane exactly
(facade.height = 10 units, facade.width = 10 · width / height). The perspective variant views the
same plane from a camera turned by ``yaw``/``pitch``: its photograph and labels are the originals
warped by that camera's plane-to-image homography, so a fit must explain a non-rectified view.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera
from .likelihood import EPS, Likelihood, from_probabilities
from .model import BACKGROUND
from .psml import Grammar, PSMLError, parse_properties

CLASSES = ("door", "shop", "balcony", "window", "wall", "sky", "roof")  # the dataset's ids 0…6
LABELS = (BACKGROUND, *CLASSES)  # label-map id k ↔ LABELS[k] ↔ dataset id k − 1
TRAIN, TEST = tuple(range(1, 50)), tuple(range(50, 80))
PLAIN = Path(__file__).resolve().parent.parent / "grammars" / "artdeco.psml"  # even bays
GROUPS = PLAIN.parent / "artdeco_groups.psml"  # PLAIN and side groups of wider bays
LATTICE = PLAIN.parent / "artdeco_lattice.psml"  # GROUPS with each storey and column moved on its own
# the default: GROUPS, chosen on 1–49 and 40–49 only (oracle 86.9 → 88.1 %, fits 80.5 → 82.2 %; docs/results.md)
GRAMMAR = GROUPS
FRAME = ("facade.width", "facade.height")  # the parameters a photo's size sets
UNITS = 10.0  # the photograph's height in grammar units
THICKNESS = 0.01  # artdeco.psml's slab: every terminal's front face lies at z = THICKNESS
FOV = 10.0  # frontal camera: a narrow field of view, nearly orthographic


def default_data() -> Path | None:
    """``$WORKBENCH_ARTDECO``, else ``../shared/datasets/artdeco`` beside the repository."""
    env = os.environ.get("WORKBENCH_ARTDECO")
    p = Path(env) if env else GRAMMAR.parents[2] / "shared" / "datasets" / "artdeco"
    return p if (p / "images").is_dir() else None


def load_facade(data: Path, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Photo (H, W, 3) uint8 and label map (H, W) uint8 (dataset ids, 255 = unlabelled)."""
    from .io import read_image

    img = read_image(Path(data) / "images" / f"facade_{i}.png", mode="RGB")
    lab = read_image(Path(data) / "labels" / f"facade_{i}.png")
    if lab.shape != img.shape[:2]:
        raise ValueError(f"facade_{i}: labels {lab.shape} and photo {img.shape[:2]} differ in size")
    return img, lab


def to_targets(labels: np.ndarray) -> np.ndarray:
    """Dataset label map → classifier targets (index in LABELS, −1 unlabelled)."""
    t = labels.astype(np.int64) + 1
    return np.where(labels == 255, -1, t)


def to_classes(label_map: np.ndarray) -> np.ndarray:
    """Rendered label map (index in LABELS) → dataset ids (background → 255)."""
    lm = label_map.astype(np.int64)
    return np.where(lm == 0, 255, lm - 1).astype(np.uint8)


def facade_size(width_px: int, height_px: int) -> tuple[float, float]:
    return UNITS * width_px / height_px, UNITS


def frontal_camera(width_px: int, height_px: int) -> Camera:
    W, H = facade_size(width_px, height_px)
    d = (H / 2) / math.tan(math.radians(FOV) / 2)
    c = np.array([W / 2, H / 2, THICKNESS])
    return Camera.look_at(c + [0, 0, d], c, yfov_deg=FOV, width=width_px, height=height_px)


def turned_camera(width_px: int, height_px: int, yaw: float = 30.0, pitch: float = 10.0) -> Camera:
    """A camera looking at the facade's centre from ``yaw``° to the side and ``pitch``° below,
    its focal length and principal point set so the facade fills the frame (5 % margin)."""
    W, H = facade_size(width_px, height_px)
    c = np.array([W / 2, H / 2, THICKNESS])
    a, b = math.radians(yaw), math.radians(pitch)
    eye = c + 1.5 * H * np.array([math.sin(a) * math.cos(b), -math.sin(b), math.cos(a) * math.cos(b)])
    cam = Camera.look_at(eye, c, width=width_px, height=height_px)
    corners = np.array([[x, y, THICKNESS] for x in (0, W) for y in (0, H)])
    p = (corners - cam.pose[:3, 3]) @ cam.pose[:3, :3]  # camera coordinates, looking down −z
    x, y = p[:, 0] / -p[:, 2], p[:, 1] / -p[:, 2]
    f = 0.9 * min(width_px / np.ptp(x), height_px / np.ptp(y))
    cx = width_px / 2 - f * (x.max() + x.min()) / 2
    cy = height_px / 2 + f * (y.max() + y.min()) / 2
    return Camera(width_px, height_px, f, f, cx, cy, cam.pose)


def warp_to(camera: Camera, image: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rectified ``image`` and ``labels`` as ``camera`` sees the facade plane.

    Returns the photo (bilinear), labels (nearest, 255 off the facade) and the on-facade mask.
    """
    from scipy import ndimage

    h, w = labels.shape
    W, H = facade_size(w, h)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    rays = np.stack([(u - camera.cx) / camera.fx, -(v - camera.cy) / camera.fy, -np.ones_like(u)], -1)
    d = rays @ camera.pose[:3, :3].T  # world directions
    o = camera.pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (THICKNESS - o[2]) / d[..., 2]
    X, Y = o[0] + s * d[..., 0], o[1] + s * d[..., 1]
    col, row = X / W * w - 0.5, (H - Y) / H * h - 0.5  # photo pixel coordinates
    valid = (s > 0) & (col >= -0.5) & (col <= w - 0.5) & (row >= -0.5) & (row <= h - 0.5)
    coords = np.stack([np.where(valid, row, 0), np.where(valid, col, 0)])
    photo = np.stack([ndimage.map_coordinates(image[..., c].astype(np.float32), coords, order=1, mode="nearest")
                      for c in range(3)], -1)  # fmt: skip
    photo = np.where(valid[..., None], np.clip(photo, 0, 255), 0).astype(np.uint8)
    lab = ndimage.map_coordinates(labels, coords, order=0, mode="nearest")
    return photo, np.where(valid, lab, 255).astype(np.uint8), valid


def grammar_for(width_px: int, height_px: int, path: Path | str = GRAMMAR,
                labels: tuple[str, ...] = LABELS) -> Grammar:  # fmt: skip
    """A facade grammar (artdeco_groups.psml by default) with its frame set to span the photo:
    facade.width = 10 · w / h, facade.height = 10. A grammar without those two parameters, or
    one that makes labels other than ``labels``, is refused (a PSMLError)."""
    W, H = facade_size(width_px, height_px)
    frame = "".join(f"{k} = {v!r}\n{k}.fixed = true\n" for k, v in zip(FRAME, (W, H)))  # the photo's, not fitted
    layer = f"<the frame of a {width_px}×{height_px} photo>"
    try:
        g = Grammar.from_file(path, parse_properties(frame, layer))
        g.parameters  # noqa: B018 (computed here, so a frame outside the bounds is named here)
    except PSMLError as e:
        if e.file != layer:
            raise
        raise PSMLError(f"a photo of {width_px}×{height_px} pixels sets the facade's frame to {W:.4g} × {H:.4g} "
                        f"(10 units high, as wide as the photo's shape), which this grammar cannot take: "
                        f"{e.message}", file=str(path),
                        hint="widen the bounds in the properties the grammar reads (KEY.min, KEY.max), or use a "
                             "grammar made for facade photos (grammars/artdeco.psml)") from None  # fmt: skip
    missing = [k for k in FRAME if k not in g.parameters.names]
    if missing:
        raise PSMLError(f"the grammar has no {' or '.join(missing)} parameter: the facade's frame is set "
                        "to the photo through them", file=str(path),
                        hint="read `@facade.width` and `@facade.height` and build the facade inside them")  # fmt: skip
    extra = sorted(set(g.derive().labels) - set(labels))
    if extra:
        raise PSMLError(f"the grammar makes labels the likelihoods do not know: {', '.join(extra)}",
                        file=str(path), hint=f"the labels are {', '.join(labels[1:])}")  # fmt: skip
    return g


def likelihood_from(prob: np.ndarray, valid: np.ndarray | None = None) -> Likelihood:
    """Classifier probabilities (L, H, W) over LABELS → a Likelihood; off the facade only
    background is likely (the perspective variant's corners)."""
    p = np.array(prob, np.float32, copy=True)
    if valid is not None:
        p[:, ~valid] = EPS
        p[0, ~valid] = 1.0
    return from_probabilities(p, LABELS)


def pixel_likelihoods(posterior: np.ndarray, prior, background: bool = False) -> np.ndarray:
    """Classifier posteriors p(L | x) → likelihoods p(x | L) ∝ p(L | x) / p(L), the paper's
    −log p(x, y | L), renormalised per pixel (which adds a per-pixel constant to E and does not
    move its minimum). Without the division the label frequencies count twice — once in the
    classifier, once in the grammar's layout — and thin, rare windows and balconies shrink.
    ``background``: keep label 0's likelihood (a scene's own classifier); else it is zero (a
    facade fills its photo; off-facade pixels are set by :func:`likelihood_from`)."""
    q = posterior / np.maximum(np.asarray(prior), 1e-12)[:, None, None]
    if not background:
        q[0] = 0.0
    return q / np.maximum(q.sum(0, keepdims=True), 1e-12)


def oracle_probabilities(labels: np.ndarray, confidence: float = 0.9) -> np.ndarray:
    """Probabilities from the ground truth itself (how much the grammar can express)."""
    n = len(LABELS)
    p = np.full((n, *labels.shape), (1 - confidence) / (n - 2), np.float32)
    t = to_targets(labels)
    rows, cols = np.nonzero(t >= 0)
    p[t[rows, cols], rows, cols] = confidence
    p[:, t < 0] = 1.0 / (n - 1)
    p[0] = EPS
    return p


@dataclass
class Problem:
    """One facade, ready for :func:`workbench.fit.fit` (as an in-memory Scene)."""

    index: int
    image: np.ndarray
    truth: np.ndarray  # dataset ids, 255 unlabelled
    camera: Camera
    size: tuple[int, int]  # the rectified photograph's width and height (pixels)
    valid: np.ndarray | None = None

    def scene(self, prob: np.ndarray, grammar: Path | str = GRAMMAR):
        from .scene import Scene

        g = grammar_for(*self.size, grammar)
        return Scene(Path(f"facade_{self.index}"), g, self.camera, self.image,
                     likelihood_from(prob, self.valid), 0.0)  # fmt: skip


def problem(data: Path, i: int, perspective: bool = False, yaw: float = 30.0, pitch: float = 10.0) -> Problem:
    img, lab = load_facade(data, i)
    h, w = lab.shape
    if not perspective:
        return Problem(i, img, lab, frontal_camera(w, h), (w, h))
    cam = turned_camera(w, h, yaw, pitch)
    photo, warped, valid = warp_to(cam, img, lab)
    return Problem(i, photo, warped, cam, (w, h), valid)
