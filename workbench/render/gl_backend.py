"""Label-id rendering with a minimal OpenGL 3.3 pipeline on pyrender's OSMesa context.

pyrender's scene renderer spends most of a frame on work a label pass does not need (lights,
material uniforms, a depth read-back). This backend keeps one VAO, one vertex buffer and a
ten-line shader on the same OSMesa context and reads the id straight out of OSMesa's own colour
buffer, which is a numpy array: no ``glReadPixels`` copy. Output is identical to
:class:`~workbench.render.pyrender_backend.PyrenderLabelRenderer` (tested).
"""

from __future__ import annotations

import ctypes

import numpy as np

from ..camera import Camera
from ..geometry import indexed_triangles
from ..model import Model
from .pyrender_backend import _GL_LOCK, _import_pyrender

_VERT = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in float label;
layout(location = 2) in float terminal;
uniform mat4 mvp;
flat out float v_label;
flat out float v_terminal;
void main() {
  gl_Position = mvp * vec4(position, 1.0);
  v_label = label;
  v_terminal = terminal;
}
"""
# the label in red; the terminal index + 1 in green, blue and alpha (24 bits, 0 = none): the
# exact gradient reads which terminal each pixel shows from the same pass
_FRAG = """#version 330 core
flat in float v_label;
flat in float v_terminal;
out vec4 frag;
void main() {
  uint t = uint(v_terminal + 0.5);
  frag = vec4(v_label, float(t & 255u), float((t >> 8) & 255u), float((t >> 16) & 255u)) / 255.0;
}
"""
_STRIDE = 20  # bytes per vertex: position, label, terminal


def projection(camera: Camera) -> np.ndarray:
    """OpenGL projection matrix of a pinhole camera (pyrender's IntrinsicsCamera convention)."""
    w, h, n, f = camera.width, camera.height, camera.znear, camera.zfar
    P = np.zeros((4, 4))
    P[0, 0], P[1, 1] = 2.0 * camera.fx / w, 2.0 * camera.fy / h
    P[0, 2], P[1, 2] = 1.0 - 2.0 * camera.cx / w, 2.0 * camera.cy / h - 1.0
    P[2, 2], P[2, 3], P[3, 2] = (f + n) / (n - f), 2.0 * f * n / (n - f), -1.0
    return P


class GLLabelRenderer:
    """:class:`~workbench.render.LabelRenderer`: one draw call per frame, ids read in place."""

    def __init__(self) -> None:
        self._platform = None
        self._size: tuple[int, int] | None = None
        self._buffer = None
        self._capacity = 0  # vertices the buffer can hold
        self.renders = 0
        self.uploads = 0

    def _current(self, width: int, height: int) -> None:
        from OpenGL import GL, arrays
        from OpenGL.osmesa import OSMesaMakeCurrent

        if self._platform is None:
            _import_pyrender()
            from pyrender.platforms.osmesa import OSMesaPlatform

            self._platform = OSMesaPlatform(width, height)
            self._platform.init_context()
        if self._size != (width, height):
            self._buffer = arrays.GLubyteArray.zeros((height, width, 4))
            self._size = (width, height)
        if not OSMesaMakeCurrent(self._platform._context, self._buffer, GL.GL_UNSIGNED_BYTE, width, height):
            raise RuntimeError("OSMesaMakeCurrent failed")
        if not hasattr(self, "_program"):
            self._setup()
        GL.glViewport(0, 0, width, height)

    def _setup(self) -> None:
        from OpenGL import GL
        from OpenGL.GL import shaders

        self._program = shaders.compileProgram(
            shaders.compileShader(_VERT, GL.GL_VERTEX_SHADER), shaders.compileShader(_FRAG, GL.GL_FRAGMENT_SHADER)
        )
        self._mvp = GL.glGetUniformLocation(self._program, "mvp")
        self._vao = GL.glGenVertexArrays(1)
        self._vbo = GL.glGenBuffers(1)
        GL.glBindVertexArray(self._vao)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._vbo)
        GL.glEnableVertexAttribArray(0)
        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, False, _STRIDE, ctypes.c_void_p(0))
        GL.glEnableVertexAttribArray(1)
        GL.glVertexAttribPointer(1, 1, GL.GL_FLOAT, False, _STRIDE, ctypes.c_void_p(12))
        GL.glEnableVertexAttribArray(2)
        GL.glVertexAttribPointer(2, 1, GL.GL_FLOAT, False, _STRIDE, ctypes.c_void_p(16))
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)

    def _upload(self, tris: np.ndarray, ids: np.ndarray, terminals: np.ndarray | None) -> int:
        from OpenGL import GL

        nv = 3 * len(tris)
        data = np.empty((nv, 5), np.float32)
        data[:, :3] = tris.reshape(-1, 3)
        data[:, 3] = np.repeat(ids.astype(np.float32), 3)
        data[:, 4] = 0.0 if terminals is None else np.repeat(terminals.astype(np.float32) + 1, 3)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._vbo)
        if nv > self._capacity:  # grow geometrically so repeat-count jumps rarely reallocate
            self._capacity = max(nv, 2 * self._capacity)
            GL.glBufferData(GL.GL_ARRAY_BUFFER, self._capacity * _STRIDE, None, GL.GL_DYNAMIC_DRAW)
            self.uploads += 1
        if nv:
            GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, data.nbytes, data)
        return nv

    def render_triangles(self, tris: np.ndarray, ids: np.ndarray, camera: Camera) -> np.ndarray:
        """Label map (H, W) uint8 of triangles (n, 3, 3) with ids (n,) in 1..255."""
        return self._draw(tris, ids, None, camera, depth=False)[0]

    def render(self, model: Model, camera: Camera, label_ids: dict[str, int]) -> np.ndarray:
        tris, ids, _ = indexed_triangles(model, label_ids)
        return self.render_triangles(tris, ids, camera)

    def render_ids(self, model: Model, camera: Camera, label_ids: dict[str, int]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """One pass: the label map (H, W) uint8, the index in ``model.terminals`` each pixel shows
        (H, W) int32, −1 for background, and the window depth (H, W) float32 in 0..1."""
        tris, ids, terms = indexed_triangles(model, label_ids)
        lm, rgba, depth = self._draw(tris, ids, terms, camera, depth=True)
        t = rgba[..., 1].astype(np.int32) | (rgba[..., 2].astype(np.int32) << 8) | (rgba[..., 3].astype(np.int32) << 16)
        return lm, t - 1, depth

    def _draw(self, tris, ids, terminals, camera: Camera, depth: bool):
        from OpenGL import GL

        ids = np.asarray(ids)
        if len(ids) and (ids.min() < 0 or ids.max() > 255):
            raise ValueError("label ids must be in 0..255")
        # y flipped in clip space: OSMesa's buffer then holds rows top first, as the label map does
        mvp = np.diag([1.0, -1.0, 1.0, 1.0]) @ projection(camera) @ camera.view
        with _GL_LOCK:
            self._current(camera.width, camera.height)
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
            GL.glUseProgram(self._program)
            GL.glBindVertexArray(self._vao)
            nv = self._upload(np.asarray(tris, np.float32), ids, terminals)
            GL.glUniformMatrix4fv(self._mvp, 1, GL.GL_TRUE, mvp.astype(np.float32))
            if nv:
                GL.glDrawArrays(GL.GL_TRIANGLES, 0, nv)
            GL.glFinish()
            self.renders += 1
            if not depth:  # a copy: the buffer is drawn over next time
                return np.array(self._buffer[:, :, 0]), None, None
            w, h = camera.width, camera.height
            z = GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT)
            z = np.frombuffer(z, np.float32) if isinstance(z, bytes) else np.asarray(z, np.float32)
            z = z.reshape(h, w)
            rgba = np.array(self._buffer)
            return np.ascontiguousarray(rgba[..., 0]), rgba, z.copy()

    def close(self) -> None:
        """Free the GL context (also on garbage collection, from whichever thread runs it)."""
        with _GL_LOCK:
            if self._platform is not None and self._platform._context is not None:
                # Mesa wants a context current when it is destroyed (pyrender does the same)
                if self._size:
                    self._current(*self._size)
                self._platform.delete_context()
            self._platform = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
