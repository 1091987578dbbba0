"""What the 3D view shows: the model by label, the void volumes, the camera frustum with the
overlay image. Free functions of the viser server and plain data; ``add_*`` replaces a node by
name, so each is idempotent."""

from __future__ import annotations

import numpy as np
import viser
import viser.transforms as vtf

from ..camera import Camera
from ..energy import EnergyFunction
from ..geometry import model_triangles, terminal_triangles
from ..model import Model
from ..overlay import colorize, heat, mask_overlay, overlay
from ..palette import label_colors
from ..scene import Scene


def place_cameras(server: viser.ViserServer, scene: Scene) -> float:
    """Point every browser's camera at the model from behind the scene camera; returns the
    frustum's drawing scale."""
    cam = scene.camera
    centre = scene.grammar.derive().bounds().mean(0)
    reach = np.linalg.norm(cam.eye - centre)
    server.initial_camera.position = tuple(cam.eye + (cam.eye - centre) * 0.6 + np.array([0, 0.3, 0]) * reach)
    server.initial_camera.look_at = tuple((centre + cam.eye) / 2)
    for client in server.get_clients().values():
        client.camera.position = server.initial_camera.position
        client.camera.look_at = server.initial_camera.look_at
    return float(reach * 0.35)


def _hidden(server: viser.ViserServer, name: str) -> None:
    server.scene.add_mesh_simple(name, np.zeros((3, 3)), np.array([[0, 1, 2]]), visible=False)


def draw_model(server: viser.ViserServer, model: Model, labels: tuple[str, ...], label_ids: dict[str, int],
               show_void: bool) -> None:  # fmt: skip
    """One mesh per label (``/model/LABEL``) from the renderer's batched arrays, and the void
    terminals (which the renderer never sees) as a wireframe ``/void``."""
    colors = label_colors(labels)
    all_tris, ids = model_triangles(model, label_ids)
    for k, lab in enumerate(labels[1:], start=1):
        tris = all_tris[ids == k]
        if not len(tris):
            _hidden(server, f"/model/{lab}")
            continue
        v = tris.reshape(-1, 3).astype(np.float32)
        server.scene.add_mesh_simple(f"/model/{lab}", v, np.arange(len(v)).reshape(-1, 3), color=tuple(colors[lab]),
                                     flat_shading=True)  # fmt: skip
    voids = [tri for t in model.terminals if t.void and len(tri := terminal_triangles(t))]
    if not voids:
        _hidden(server, "/void")
        return
    v = np.concatenate(voids).reshape(-1, 3).astype(np.float32)
    server.scene.add_mesh_simple("/void", v, np.arange(len(v)).reshape(-1, 3), wireframe=True, color=(0.5, 0.5, 0.5),
                                 visible=show_void)  # fmt: skip


def view_image(scene: Scene, energy: EnergyFunction, label_map: np.ndarray | None, mode: str) -> np.ndarray:
    """The overlay for ``mode``: "labels", "label map", "cost" or "mask: LABEL"."""
    lm = label_map
    if lm is None or lm.shape != scene.image.shape[:2]:
        return scene.image
    if mode == "cost":
        return heat(energy.cost_image(lm), vmax=7.0)
    if mode.startswith("mask: ") and mode[6:] in scene.labels:
        return mask_overlay(scene.image, lm == scene.labels.index(mode[6:]))
    if mode == "label map":
        return colorize(lm, scene.labels)
    return overlay(scene.image, lm, scene.labels)


def draw_frustum(server: viser.ViserServer, cam: Camera, image: np.ndarray, scale: float) -> None:
    """The scene camera's frustum with ``image`` on it (at most 320 pixels wide)."""
    R = cam.pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL camera → viser's OpenCV frame
    small = image[:: max(1, cam.width // 320), :: max(1, cam.width // 320)]
    server.scene.add_camera_frustum("/camera", fov=cam.yfov, aspect=cam.width / cam.height, scale=scale, image=small,
                                    wxyz=vtf.SO3.from_matrix(R).wxyz, position=cam.eye, color=(230, 60, 60))  # fmt: skip
