"""What the 3D view shows: the model by label, the void volumes, the camera frustum with the
overlay image. Free functions of the viser server and plain data; ``add_*`` replaces a node by
name, so each is idempotent."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import viser
import viser.transforms as vtf

from ..autocontext import stride_grid
from ..camera import Camera
from ..energy import EnergyFunction
from ..geometry import model_triangles, terminal_triangles
from ..guided import GuidedForest
from ..likelihood import Likelihood
from ..model import Model
from ..overlay import colorize, heat, mask_overlay, overlay
from ..palette import label_colors
from ..scene import Scene


def photo_depth(cam: Camera, model: Model) -> float:
    """How far in front of the scene camera the photo hangs: just behind the model's far side,
    so the model stands in front of its own image instead of cutting through it."""
    corners = np.array(np.meshgrid(*model.bounds().T)).reshape(3, -1).T
    _, depth = cam.project(corners)
    far = float(depth.max()) if len(depth) and np.isfinite(depth).all() else 0.0
    return max(far * 1.05, 10 * cam.znear, 1e-3)


def place_cameras(server: viser.ViserServer, scene: Scene) -> None:
    """Point every browser's camera at the model from behind and above the scene camera."""
    cam = scene.camera
    centre = scene.grammar.derive().bounds().mean(0)
    reach = np.linalg.norm(cam.eye - centre)
    server.initial_camera.position = tuple(cam.eye + (cam.eye - centre) * 0.6 + np.array([0, 0.3, 0]) * reach)
    server.initial_camera.look_at = tuple((centre + cam.eye) / 2)
    for client in server.get_clients().values():
        client.camera.position = server.initial_camera.position
        client.camera.look_at = server.initial_camera.look_at


def look_through(client: viser.ClientHandle, cam: Camera, depth: float) -> None:
    """Set a browser's camera to the scene camera: same eye, direction, up and vertical field of
    view, so the photo on its plane fills the view height and lines up with the model."""
    fwd, up = -cam.pose[:3, 2], cam.pose[:3, 1]
    with client.atomic():
        client.camera.fov = cam.yfov
        client.camera.up_direction = tuple(up)
        client.camera.position = tuple(cam.eye)
        client.camera.look_at = tuple(cam.eye + fwd * depth)


def draw_grid(server: viser.ViserServer, model: Model) -> None:
    """A ground grid (y = 0, the xz plane) under the model, a little wider than it."""
    lo, hi = model.bounds()
    size = float(max(hi[0] - lo[0], hi[2] - lo[2], 1e-3)) * 2.0
    cell = float(10.0 ** np.floor(np.log10(size / 10)))
    server.scene.add_grid("/grid", width=size, height=size, plane="xz", cell_size=cell, section_size=cell * 5,
                          position=((lo[0] + hi[0]) / 2, 0.0, (lo[2] + hi[2]) / 2))  # fmt: skip


class ModelNodes:
    """The model's scene nodes: one mesh per label (``/model/LABEL``) and the void terminals as a
    wireframe (``/void``). A node of a label the new model's scene lacks is removed, so opening
    another scene leaves nothing of the old one."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._nodes: dict[str, object] = {}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._nodes)

    def _set(self, name: str, handle) -> None:
        self._nodes[name] = handle

    def _hidden(self, name: str) -> None:
        self._set(name, self.server.scene.add_mesh_simple(name, np.zeros((3, 3)), np.array([[0, 1, 2]]), visible=False))

    def draw(self, model: Model, labels: tuple[str, ...], label_ids: dict[str, int], show_void: bool,
             opacity: float = 1.0) -> None:  # fmt: skip
        colors = label_colors(labels)
        all_tris, ids = model_triangles(model, label_ids)
        wanted = {f"/model/{lab}" for lab in labels[1:]} | {"/void"}
        for name in [n for n in self._nodes if n not in wanted]:
            self._nodes.pop(name).remove()
        for k, lab in enumerate(labels[1:], start=1):
            tris = all_tris[ids == k]
            if not len(tris):
                self._hidden(f"/model/{lab}")
                continue
            v = tris.reshape(-1, 3).astype(np.float32)
            self._set(f"/model/{lab}", self.server.scene.add_mesh_simple(
                f"/model/{lab}", v, np.arange(len(v)).reshape(-1, 3), color=tuple(colors[lab]), flat_shading=True,
                opacity=None if opacity >= 1.0 else float(opacity)))  # fmt: skip
        voids = [tri for t in model.terminals if t.void and len(tri := terminal_triangles(t))]
        if not voids:
            self._hidden("/void")
            return
        v = np.concatenate(voids).reshape(-1, 3).astype(np.float32)
        self._set("/void", self.server.scene.add_mesh_simple("/void", v, np.arange(len(v)).reshape(-1, 3),
                                                             wireframe=True, color=(0.5, 0.5, 0.5),
                                                             visible=show_void))  # fmt: skip


def uncertainty(prob: np.ndarray) -> np.ndarray:
    """Normalised entropy of per-pixel label probabilities (L, H, W): 0 sure, 1 uniform."""
    p = np.clip(prob, 1e-12, 1.0)
    return -(p * np.log(p)).sum(0) / np.log(max(len(prob), 2))


def instance_labels(labels) -> bool:
    """Whether a scene has a label :func:`~workbench.instances.refine_instances` moves (the
    "instances" view is offered only then)."""
    from ..instances import CLASSES

    return any(c in labels for c in CLASSES)


GUIDE_STRIDE = 2  # the stage's own default: every 2nd pixel classified


@dataclass(frozen=True)
class LearnedGuide:
    """A stored classifier's learned guided stage with the part of its features that one photo
    fixes (the chain's pixel features and posteriors in context, at the stage's pixels; read-only),
    made once when the classifier was applied: the guided view is drawn again at every θ. It
    holds for ``likelihood``, the likelihoods that classifier gave, only: painted strokes or
    another classifier make new ones. The last map drawn is kept, under a lock (view threads)."""

    likelihood: Likelihood
    stage: GuidedForest
    photo: np.ndarray
    _last: list = field(default_factory=lambda: [None, None], repr=False)  # [label map bytes, labels]
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @staticmethod
    def photo_of(stage: GuidedForest, pixel_features: np.ndarray, posterior: np.ndarray) -> np.ndarray:
        """``photo`` for a photo's chain features and posteriors (read-only)."""
        photo = stage.photo_features(pixel_features, posterior, stride_grid(posterior.shape[1:], GUIDE_STRIDE)[0])
        photo.flags.writeable = False
        return photo

    def holds_for(self, scene: Scene) -> bool:
        """The photo's likelihoods are still the classifier's and the grammar the stage's own."""
        return scene.likelihood is self.likelihood and self.stage.applies_to(scene.grammar.source)

    def labels(self, label_map: np.ndarray) -> np.ndarray:
        """The learned guided labels of a fitted ``label_map`` (the photo's size)."""
        key = np.ascontiguousarray(label_map).tobytes()
        with self._lock:
            if self._last[0] == key:
                return self._last[1]
        out = self.stage.predict(None, None, label_map, GUIDE_STRIDE, photo=self.photo)
        out.flags.writeable = False
        with self._lock:
            self._last[:] = [key, out]
        return out



def view_image(scene: Scene, energy: EnergyFunction, label_map: np.ndarray | None, mode: str,
               guide: LearnedGuide | None = None) -> np.ndarray:  # fmt: skip
    """The overlay for ``mode``: "labels", "label map", "cost", "classifier argmax" (of the
    likelihoods), "uncertainty" (their entropy), "guided" (the grammar-guided labels,
    :mod:`workbench.guided`: ``guide``'s learned stage where it holds, else the fusion),
    "instances" (each window, balcony, door and shop moved to the likelihoods,
    :mod:`workbench.instances`) or "mask: LABEL"."""
    lm = label_map
    if lm is None or lm.shape != scene.image.shape[:2]:
        return scene.image
    if mode == "guided":
        from ..guided import guided_labels

        if guide is not None and guide.holds_for(scene):
            return overlay(scene.image, guide.labels(lm), scene.labels)
        return overlay(scene.image, guided_labels(scene.likelihood.prob, lm), scene.labels)
    if mode == "instances" and instance_labels(scene.labels):
        from ..instances import refine_instances

        return overlay(scene.image, refine_instances(lm, scene.likelihood.prob, scene.labels), scene.labels)
    if mode == "cost":
        return heat(energy.cost_image(lm), vmax=7.0)
    if mode.startswith("mask: ") and mode[6:] in scene.labels:
        return mask_overlay(scene.image, lm == scene.labels.index(mode[6:]))
    if mode == "label map":
        return colorize(lm, scene.labels)
    if mode == "classifier argmax":
        return colorize(scene.likelihood.prob.argmax(0), scene.labels)
    if mode == "uncertainty":
        return heat(uncertainty(scene.likelihood.prob), vmax=1.0)
    return overlay(scene.image, lm, scene.labels)


def draw_frustum(server: viser.ViserServer, cam: Camera, image: np.ndarray, depth: float, *,
                 name: str = "/camera", color=(230, 60, 60), visible: bool = True):  # fmt: skip
    """The camera's frustum reaching to the photo plane ``depth`` in front of it, with ``image``
    (at most 320 pixels wide) on that plane."""
    R = cam.pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL camera → viser's OpenCV frame
    small = image[:: max(1, cam.width // 320), :: max(1, cam.width // 320)]
    t = np.tan(cam.yfov / 2)
    aspect = cam.width / cam.height
    scale = depth * np.cbrt(t * t * aspect / 3.0)  # viser normalises the frustum to unit volume
    return server.scene.add_camera_frustum(name, fov=cam.yfov, aspect=aspect, scale=float(scale), image=small,
                                           wxyz=vtf.SO3.from_matrix(R).wxyz, position=cam.eye, color=color,
                                           visible=visible)  # fmt: skip


class ViewFrusta:
    """The other views of a multi-view scene: a grey frustum each (``/views/NAME``) with its own
    photo; the shown view is the red ``/camera``. Redrawn only when the scene or the shown view
    changes, so a slider move sends one image, not one per view."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._nodes: dict[str, object] = {}
        self._key = None

    def draw(self, scene: Scene, active: int, depth: float) -> None:
        key = (scene, active, depth)  # holding the scene: its identity is never reused
        if key == self._key:
            return
        self._key = key
        views = scene.views if scene.others else ()
        for name in [n for n in self._nodes if n not in {v.name for v in views}]:
            self._nodes.pop(name).remove()
        for i, v in enumerate(views):
            far = photo_depth(v.camera, scene.grammar.derive()) if i != active else depth
            self._nodes[v.name] = draw_frustum(self.server, v.camera, v.image, far, name=f"/views/{v.name}",
                                               color=(110, 110, 110), visible=i != active)  # fmt: skip
