"""Label-id rendering with pyrender on OSMesa (software GL, no display needed).

One merged mesh holds every visible triangle; each vertex's colour carries its label id in the
red channel and flat shading writes it unchanged. The GL context, scene and vertex buffer live
as long as the renderer; when the triangle count is unchanged only the vertex data is re-sent.
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera
from ..geometry import model_triangles
from ..model import Model
from . import contexts
from .contexts import LOCK as _GL_LOCK
from .contexts import import_pyrender as _import_pyrender


class PyrenderLabelRenderer:
    """:class:`~workbench.render.LabelRenderer` backed by a persistent OSMesa context.

    Counters ``renders`` (GL passes) and ``uploads`` (full buffer rebuilds) are kept for the
    benchmarks.
    """

    def __init__(self) -> None:
        self._size: tuple[int, int] | None = None
        self._renderer = None
        self._scene = None
        self._cam_node = None
        self._mesh_node = None
        self._prim = None
        self._n = -1
        self.renders = 0
        self.uploads = 0

    def _ensure(self, width: int, height: int) -> None:
        pyrender = _import_pyrender()
        if self._renderer is not None and self._size != (width, height):
            # pyrender would make a new context itself and fill its buffers from the host copies,
            # which the in-place updates below leave stale (a wrong map of the old model)
            self.close()
        if self._renderer is None:
            self._renderer = contexts.offscreen_renderer(width, height)
            self._scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1, 1, 1])
        self._size = (width, height)
        contexts.bind(self._renderer._platform)  # pyrender binds it again itself; this records it

    def _upload(self, tris: np.ndarray, ids: np.ndarray) -> None:
        pyrender = _import_pyrender()
        n = len(tris)
        pos = tris.reshape(-1, 3).astype(np.float32)
        col = np.zeros((3 * n, 4), np.float32)
        col[:, 0] = np.repeat(ids, 3) / 255.0
        col[:, 3] = 1.0
        if n == self._n and n > 0:
            from OpenGL import GL

            data = np.ascontiguousarray(np.hstack([pos, col]).ravel())
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._prim._buffers[0])
            GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, data.nbytes, data)
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)
            return
        if self._mesh_node is not None:
            self._scene.remove_node(self._mesh_node)
            self._mesh_node = None
        self._n = n
        if n == 0:
            return
        # pyrender's default material: a MetallicRoughnessMaterial here would tint the ids
        self._prim = pyrender.Primitive(positions=pos, color_0=col, mode=4)  # GL_TRIANGLES
        self._mesh_node = self._scene.add(pyrender.Mesh([self._prim]))
        self.uploads += 1

    def render_triangles(self, tris: np.ndarray, ids: np.ndarray, camera: Camera) -> np.ndarray:
        """Label map (H, W) uint8 of triangles (n, 3, 3) with ids (n,) in 1..255."""
        pyrender = _import_pyrender()
        if len(ids) and (ids.min() < 0 or ids.max() > 255):
            raise ValueError("label ids must be in 0..255")
        with _GL_LOCK:
            self._ensure(camera.width, camera.height)
            self._upload(np.asarray(tris, np.float32), np.asarray(ids))
            cam = pyrender.IntrinsicsCamera(camera.fx, camera.fy, camera.cx, camera.cy,
                                            znear=camera.znear, zfar=camera.zfar)  # fmt: skip
            if self._cam_node is not None:
                self._scene.remove_node(self._cam_node)
            self._cam_node = self._scene.add(cam, pose=camera.pose)
            flags = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SKIP_CULL_FACES
            color, _ = self._renderer.render(self._scene, flags=flags)
            self.renders += 1
        return np.ascontiguousarray(color[:, :, 0])

    def render(self, model: Model, camera: Camera, label_ids: dict[str, int]) -> np.ndarray:
        tris, ids = model_triangles(model, label_ids)
        return self.render_triangles(tris, ids, camera)

    def close(self) -> None:
        """Free the GL context (also on garbage collection, from whichever thread runs it; a
        context another living thread still has current is freed once none has)."""
        with _GL_LOCK:
            if self._renderer is not None:
                self._renderer.delete()  # through contexts.destroy
            # the scene's buffers went with the context: a later render builds them again
            self._renderer = self._scene = self._cam_node = self._mesh_node = self._prim = None
            self._size, self._n = None, -1

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
