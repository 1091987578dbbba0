"""Label-id rendering with a minimal OpenGL 3.3 pipeline on pyrender's OSMesa context.

pyrender's scene renderer spends most of a frame on work a label pass does not need (lights,
material uniforms). This backend keeps one VAO, one vertex buffer and a ten-line shader on the
same OSMesa context, and draws into the layers of one framebuffer object: a batch of K frames
(a CMA-ES generation, a gradient's stencil) is one vertex upload, K draw calls and one wait,
not K. Output matches :class:`~workbench.render.pyrender_backend.PyrenderLabelRenderer` up to
z-fighting of coplanar faces (tested).
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence

import numpy as np

from ..camera import Camera
from ..geometry import indexed_triangles, indexed_triangles_many
from ..model import Model
from . import contexts
from .contexts import LOCK as _GL_LOCK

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


_MAX_BATCH_BYTES = 256 << 20  # colour + depth layers held at once; a longer batch is drawn in chunks
_TARGETS = 6  # framebuffers kept (kind × image size)


class GLLabelRenderer:
    """:class:`~workbench.render.LabelRenderer`: one draw call per frame, into the layers of a
    framebuffer object.

    Every frame, alone or one of a batch (:meth:`render_many`), is drawn the same way into a
    layer of the same size, so a θ gets the same label map whichever way it is rendered (a
    frame tiled into a larger buffer does not: its window coordinates round differently).
    """

    def __init__(self) -> None:
        self._platform = None
        self._capacity = 0  # vertices the buffer can hold
        self.renders = 0
        self.uploads = 0

    def _make_current(self) -> None:
        if self._platform is None:
            self._platform = contexts.osmesa_platform(1, 1)  # a 1×1 window: frames go to the FBOs
        contexts.bind(self._platform)
        if not hasattr(self, "_program"):
            self._setup()

    def _current(self, kind: str, width: int, height: int, layers: int) -> _Target:
        from OpenGL import GL

        self._make_current()
        target = self._targets.pop((kind, width, height), None)
        if target is None:
            fmt = (GL.GL_R8, GL.GL_RED) if kind == "labels" else (GL.GL_RGBA8, GL.GL_RGBA)
            target = _Target(*fmt)
            if len(self._targets) >= _TARGETS:  # the least recently used size goes
                self._targets.pop(next(iter(self._targets))).delete()
        self._targets[(kind, width, height)] = target  # most recent last
        target.fit(width, height, layers)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, target.fbo)
        GL.glViewport(0, 0, width, height)
        return target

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
        # terminals are closed volumes seen from outside: their back faces are always behind their
        # front faces, so skipping them changes no pixel but the rare one a silhouette edge's
        # rounding gives to a back face alone (24 of 9.8 M facade pixels) and saves a third of the
        # fill. Clip space's y flip turns the outward (counter-clockwise) faces clockwise
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
        GL.glFrontFace(GL.GL_CW)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        # one target per kind and image size, kept: a searcher alternates resolutions (¼, ½, full)
        # and reallocating layers on each switch cost more than the frames. Label-only frames go
        # into one-byte layers (a third less fill time than RGBA on llvmpipe); the gradient's
        # pass, which also writes terminal ids, into RGBA
        self._targets: dict[tuple[str, int, int], _Target] = {}

    def _layer(self, target: _Target, k: int) -> None:
        from OpenGL import GL

        GL.glFramebufferTextureLayer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, target.color, 0, k)
        GL.glFramebufferTextureLayer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, target.depth, 0, k)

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
        return self.render_many(tris, ids, [len(tris)], [camera])[0]

    def render(self, model: Model, camera: Camera, label_ids: dict[str, int]) -> np.ndarray:
        tris, ids, _ = indexed_triangles(model, label_ids)
        return self.render_triangles(tris, ids, camera)

    def render_models(self, models: Sequence[Model], cameras: Sequence[Camera],
                      label_ids: dict[str, int]) -> np.ndarray:  # fmt: skip
        """Label maps (K, H, W) uint8 of K models, model k seen by camera k (same image size)."""
        tris, ids, _, counts = indexed_triangles_many(models, label_ids)
        return self.render_many(tris, ids, counts, cameras)

    def render_many(self, tris: np.ndarray, ids: np.ndarray, counts: Sequence[int],
                    cameras: Sequence[Camera]) -> np.ndarray:  # fmt: skip
        """Label maps (K, H, W) uint8: frame k draws the next ``counts[k]`` triangles through
        ``cameras[k]``. One vertex upload and one wait for the whole batch."""
        w, h = cameras[0].width, cameras[0].height
        if any((c.width, c.height) != (w, h) for c in cameras):
            raise ValueError("a batch of frames must share one image size")
        out = np.empty((len(counts), h, w), np.uint8)
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        step = max(1, _layers_that_fit(w, h))
        for a in range(0, len(counts), step):
            b = min(a + step, len(counts))
            sel = slice(starts[a], starts[b])
            self._draw("labels", tris[sel], ids[sel], None, starts[a : b + 1] - starts[a], cameras[a:b], out[a:b])
        return out

    def render_ids(self, model: Model, camera: Camera, label_ids: dict[str, int]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """One pass: the label map (H, W) uint8, the index in ``model.terminals`` each pixel shows
        (H, W) int32, −1 for background, and the window depth (H, W) float32 in 0..1."""
        tris, ids, terms = indexed_triangles(model, label_ids)
        rgba, depth = self._draw("ids", tris, ids, terms, np.array([0, len(tris)]), [camera], None)
        t = rgba[..., 1].astype(np.int32) | (rgba[..., 2].astype(np.int32) << 8) | (rgba[..., 3].astype(np.int32) << 16)
        return np.ascontiguousarray(rgba[..., 0]), t - 1, depth

    def _draw(self, kind: str, tris, ids, terminals, starts, cameras, labels_out):
        """Frames k = 0 … K−1 into layers k; their label maps into ``labels_out`` (K, H, W), or,
        when it is None, frame 0's RGBA and depth."""
        from OpenGL import GL

        ids = np.asarray(ids)
        if len(ids) and (ids.min() < 0 or ids.max() > 255):
            raise ValueError("label ids must be in 0..255")
        w, h = cameras[0].width, cameras[0].height
        with _GL_LOCK:
            target = self._current(kind, w, h, len(cameras))
            GL.glUseProgram(self._program)
            GL.glBindVertexArray(self._vao)
            self._upload(np.asarray(tris, np.float32), ids, terminals)
            for k, camera in enumerate(cameras):
                # y flipped in clip space: a layer's rows run top first, as the label map's do
                mvp = np.diag([1.0, -1.0, 1.0, 1.0]) @ projection(camera) @ camera.view
                self._layer(target, k)
                GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
                GL.glUniformMatrix4fv(self._mvp, 1, GL.GL_TRUE, mvp.astype(np.float32))
                if starts[k + 1] > starts[k]:
                    GL.glDrawArrays(GL.GL_TRIANGLES, int(3 * starts[k]), int(3 * (starts[k + 1] - starts[k])))
            self.renders += len(cameras)
            if labels_out is not None:
                for k in range(len(cameras)):
                    self._layer(target, k)
                    labels_out[k] = _pixels(GL.glReadPixels(0, 0, w, h, GL.GL_RED, GL.GL_UNSIGNED_BYTE), np.uint8, (h, w))
                return None
            rgba = _pixels(GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE), np.uint8, (h, w, 4))
            z = _pixels(GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT), np.float32, (h, w))
            return rgba, z

    def close(self) -> None:
        """Free the GL context (also on garbage collection, from whichever thread runs it; a
        context another living thread still has current is freed once none has)."""
        with _GL_LOCK:
            contexts.destroy(self._platform)
            self._platform = None
            # its program, buffer and framebuffers went with the context: a later render sets
            # them up on a new one (it drew with the old names, which were no longer there)
            self.__dict__.pop("_program", None)
            self._capacity = 0

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


class _Target:
    """A framebuffer object over a colour and a depth 2D-array texture, grown on demand."""

    def __init__(self, color_format: int, read_format: int) -> None:
        from OpenGL import GL

        self.fbo = GL.glGenFramebuffers(1)
        self.color, self.depth = GL.glGenTextures(2)
        self.color_format, self.read_format = color_format, read_format
        self.size: tuple[int, int, int] | None = None  # width, height, layers

    def fit(self, width: int, height: int, layers: int) -> None:
        from OpenGL import GL

        s = self.size
        if s is not None and s[:2] == (width, height) and s[2] >= layers:
            return
        grow = layers if s is None or s[:2] != (width, height) else max(layers, 2 * s[2])
        n = min(grow, max(layers, _layers_that_fit(width, height)))
        for tex, fmt, kind, typ in ((self.color, self.color_format, self.read_format, GL.GL_UNSIGNED_BYTE),
                                    (self.depth, GL.GL_DEPTH_COMPONENT24, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT)):  # fmt: skip
            GL.glBindTexture(GL.GL_TEXTURE_2D_ARRAY, tex)
            GL.glTexImage3D(GL.GL_TEXTURE_2D_ARRAY, 0, fmt, width, height, n, 0, kind, typ, None)
        GL.glBindTexture(GL.GL_TEXTURE_2D_ARRAY, 0)
        self.size = (width, height, n)

    def delete(self) -> None:
        from OpenGL import GL

        GL.glDeleteFramebuffers(1, [self.fbo])
        GL.glDeleteTextures([self.color, self.depth])


def _layers_that_fit(width: int, height: int) -> int:
    return max(1, _MAX_BATCH_BYTES // (8 * width * height))


def _pixels(data, dtype, shape) -> np.ndarray:
    """glReadPixels' result (bytes or an array, by PyOpenGL version) as an owned array."""
    a = np.frombuffer(data, dtype) if isinstance(data, bytes) else np.asarray(data, dtype)
    return a.reshape(shape).copy()
