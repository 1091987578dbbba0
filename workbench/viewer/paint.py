"""Scribbles painted in the 3D view: browser rays and screen boxes → photo pixels → label strokes.

The photo hangs in the scene camera's frustum on the plane ``depth`` in front of it (see
:func:`~workbench.viewer.drawing.photo_depth`). A click's ray (or a screen point's ray from the
browser camera) meets that plane at one point, and the scene camera maps it to its pixel; in
"look through camera" mode the browser camera *is* the scene camera, so the mapping is exact
wherever the plane lies.
"""

from __future__ import annotations

import threading

import numpy as np
import viser.transforms as vtf

from ..camera import Camera

ERASE = -1  # the eraser's "label"
UNDO_DEPTH = 30


def screen_ray(position, wxyz, fov: float, aspect: float, screen_xy) -> tuple[np.ndarray, np.ndarray]:
    """The world ray through a point of the browser canvas (viser's screen coordinates: x right,
    y down, both in [0, 1]) from a browser camera (viser's OpenCV-convention pose, vertical fov)."""
    sx, sy = (float(v) for v in screen_xy)
    t = np.tan(fov / 2)
    d_cam = np.array([(2 * sx - 1) * t * aspect, (2 * sy - 1) * t, 1.0])
    d = vtf.SO3(np.asarray(wxyz, float)).as_matrix() @ d_cam
    return np.asarray(position, float), d / np.linalg.norm(d)


def pixel_of_ray(cam: Camera, depth: float, origin, direction) -> np.ndarray | None:
    """Where a world ray meets the photo plane, in the scene camera's pixels (x, y), or None if
    it never reaches the plane in front of the camera."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    fwd = -cam.pose[:3, 2]
    denom = float(fwd @ d)
    if abs(denom) < 1e-12:
        return None
    t = (depth - float(fwd @ (o - cam.eye))) / denom
    if t <= 0 or not np.isfinite(t):
        return None
    xy, z = cam.project((o + t * d)[None])
    return xy[0] if z[0] > 0 else None


class Scribbles:
    """One label index per photo pixel (−1: unpainted) with an undo stack; locked, because
    strokes arrive on viser's callback threads while the classifier thread reads."""

    def __init__(self, height: int, width: int) -> None:
        self._t = np.full((height, width), -1, np.int16)
        self._undo: list[np.ndarray] = []
        self._lock = threading.Lock()

    @property
    def shape(self) -> tuple[int, int]:
        return self._t.shape

    def targets(self) -> np.ndarray:
        """A copy of the label index per pixel (−1 where nothing is painted)."""
        with self._lock:
            return self._t.copy()

    def painted(self) -> int:
        with self._lock:
            return int((self._t >= 0).sum())

    def _paint(self, mask: np.ndarray, label: int) -> bool:
        with self._lock:
            if not mask.any():
                return False
            self._undo = [*self._undo[-(UNDO_DEPTH - 1) :], self._t.copy()]
            self._t[mask] = label
            return True

    def disc(self, xy, radius: float, label: int) -> bool:
        """Paint a disc of ``radius`` pixels around ``xy`` (ERASE clears); False if it misses."""
        h, w = self._t.shape
        x, y = float(xy[0]), float(xy[1])
        yy, xx = np.ogrid[:h, :w]
        return self._paint((xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= radius**2, label)

    def box(self, a, b, label: int) -> bool:
        """Fill the pixel box with corners ``a`` and ``b`` (clipped to the photo)."""
        h, w = self._t.shape
        x0, x1 = sorted((float(a[0]), float(b[0])))
        y0, y1 = sorted((float(a[1]), float(b[1])))
        r0, r1 = max(0, int(np.floor(y0))), max(0, int(np.ceil(y1)))
        c0, c1 = max(0, int(np.floor(x0))), max(0, int(np.ceil(x1)))
        mask = np.zeros((h, w), bool)
        mask[r0:r1, c0:c1] = True
        return self._paint(mask, label)

    def undo(self) -> bool:
        with self._lock:
            if not self._undo:
                return False
            self._t = self._undo.pop()
            return True

    def clear(self) -> bool:
        return self._paint(np.ones(self._t.shape, bool), ERASE) if self.painted() else False


def draw_scribbles(image: np.ndarray, targets: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """``image`` with painted pixels in their label's colour (``colors``: (L, 3) uint8)."""
    out = np.array(image[..., :3], np.uint8, copy=True)
    m = targets >= 0
    out[m] = colors[targets[m]]
    return out


__all__ = ["ERASE", "Scribbles", "draw_scribbles", "pixel_of_ray", "screen_ray"]
