"""The view θv as parameters, for ``fit --fit-view`` (the paper calls it possible but fixes θv).

θv is four numbers relative to the scene's camera, so that a search over them starts at the
known view and stays near it: an orbit of the whole camera rig about a pivot on its optical
axis (``view.yaw`` about world y, ``view.pitch`` about the camera's right axis, in degrees), a
distance factor to that pivot (``view.distance``) and the vertical field of view
(``view.yfov``, degrees). At (0, 0, 1, yfov₀) the camera is the scene's own.

Only the orbit is estimated by default. One photograph fixes a model and its view up to a
common scale: a facade twice as large twice as far away (or seen through a wider lens, for a
flat one) gives the same image. So ``distance`` and ``yfov`` are free only on request, and then
need a size held fixed in the properties to anchor the scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .camera import Camera
from .model import Model
from .psml import ParameterSet
from .psml.properties import Parameter

VIEW_NAMES = ("view.yaw", "view.pitch", "view.distance", "view.yfov")
DEFAULT_FREE = ("yaw", "pitch")


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` about the unit ``axis`` (Rodrigues)."""
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * (k @ k)


@dataclass(frozen=True, eq=False)
class OrbitView:
    """θv ↦ camera around ``base``; ``pivot`` is a world point on the base camera's optical axis."""

    base: Camera
    pivot: np.ndarray
    max_yaw: float = 15.0
    max_pitch: float = 10.0
    max_distance: float = 0.2  # ± fraction of the distance to the pivot
    max_fov: float = 10.0  # ± degrees
    free: tuple[str, ...] = DEFAULT_FREE  # the others stay at the scene's

    @classmethod
    def around(cls, camera: Camera, model: Model, **limits) -> OrbitView:
        """Pivot at the depth of the model's bounding-box centre: the rig orbits the object."""
        centre = model.bounds().mean(axis=0)
        fwd = -camera.pose[:3, 2]
        depth = max(float((centre - camera.eye) @ fwd), 1e-3)
        return cls(camera, camera.eye + depth * fwd, **limits)

    def __post_init__(self) -> None:
        unknown = set(self.free) - {n[5:] for n in VIEW_NAMES}
        if unknown:
            raise ValueError(f"unknown view parameter(s) {', '.join(sorted(unknown))}: "
                             f"choose from yaw, pitch, distance, yfov")  # fmt: skip

    @property
    def parameters(self) -> ParameterSet:
        fov0 = math.degrees(self.base.yfov)
        lo_f, hi_f = max(1.0, fov0 - self.max_fov), min(150.0, fov0 + self.max_fov)
        d = self.max_distance
        rows = [(0.0, -self.max_yaw, self.max_yaw), (0.0, -self.max_pitch, self.max_pitch),
                (1.0, 1 - d, 1 + d), (fov0, lo_f, hi_f)]  # fmt: skip
        return ParameterSet(tuple(
            Parameter(name, v, lo, hi, (hi - lo) / 1000, fixed=name[5:] not in self.free)
            for name, (v, lo, hi) in zip(VIEW_NAMES, rows)
        ))  # fmt: skip

    def camera(self, v: np.ndarray, like: Camera | None = None) -> Camera:
        """The camera at θv = (yaw, pitch, distance, yfov) with ``like``'s resolution."""
        yaw, pitch, dist, fov = (float(x) for x in v)
        like = like or self.base
        r = _rotation(np.array([0.0, 1.0, 0.0]), yaw) @ _rotation(self.base.pose[:3, 0], pitch)
        pose = self.base.pose.copy()
        pose[:3, :3] = r @ pose[:3, :3]
        pose[:3, 3] = self.pivot + dist * (r @ (self.base.eye - self.pivot))
        f = math.tan(self.base.yfov / 2) / math.tan(math.radians(fov) / 2)
        return replace(like, fx=like.fx * f, fy=like.fy * f, pose=pose)

    def table(self, v: np.ndarray) -> dict:
        """A scene's ``[camera]`` table for θv (DESIGN.md): paste it to fix the fitted view."""
        cam = self.camera(v)
        return {"width": cam.width, "height": cam.height, "eye": cam.eye.tolist(),
                "target": self.pivot.tolist(),  # the orbit keeps the camera aimed at it
                "up": cam.pose[:3, 1].tolist(), "fx": cam.fx, "fy": cam.fy, "cx": cam.cx,
                "cy": cam.cy, "znear": cam.znear, "zfar": cam.zfar}  # fmt: skip


def view_error(fitted: Camera, truth: Camera) -> dict[str, float]:
    """How far a fitted view is from the truth: optical-axis angle (°), eye offset, yfov (°)."""
    cos = float(np.clip(-fitted.pose[:3, 2] @ -truth.pose[:3, 2], -1.0, 1.0))
    return {"axis_deg": math.degrees(math.acos(cos)),
            "eye": float(np.linalg.norm(fitted.eye - truth.eye)),
            "yfov_deg": abs(math.degrees(fitted.yfov - truth.yfov))}  # fmt: skip
