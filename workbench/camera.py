"""The known view θv: a pinhole camera in the OpenGL convention.

Spaces: world (right-handed, y up) → camera (x right, y up, looking down −z) → pixels
(origin top-left, x right, y down, pixel centres at +0.5).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from .psml.errors import PSMLError

MAX_VALUE = 1e12  # camera numbers beyond this are a mistake (and overflow the projection)
MAX_PIXELS = 8192  # an image side


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics in pixels and a camera-to-world ``pose`` (4, 4)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    pose: np.ndarray
    znear: float = 0.05
    zfar: float = 1000.0

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), *, yfov_deg: float = 40.0,
                width: int = 640, height: int = 480, **kw) -> Camera:  # fmt: skip
        """A camera at ``eye`` looking at ``target``; square pixels, principal point centred."""
        if not 0 < yfov_deg < 180:
            raise ValueError(f"yfov_deg must be in (0, 180), got {yfov_deg}")
        fy = (height / 2) / math.tan(math.radians(yfov_deg) / 2)
        return cls(width, height, fy, fy, width / 2, height / 2, look_at_pose(eye, target, up), **kw)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix (pixels, y down)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def eye(self) -> np.ndarray:
        return self.pose[:3, 3].copy()

    @property
    def yfov(self) -> float:
        return 2 * math.atan(self.height / 2 / self.fy)

    @property
    def view(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix."""
        return np.linalg.inv(self.pose)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, 3) → pixel coordinates (n, 2) and depth in front of the camera (n,)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = (p - self.pose[:3, 3]) @ self.pose[:3, :3]
        depth = -cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cx + self.fx * cam[:, 0] / depth
            v = self.cy - self.fy * cam[:, 1] / depth
        return np.stack([u, v], axis=1), depth

    def scaled(self, factor: float) -> Camera:
        """The same view at ``factor`` times the resolution (for coarse-to-fine search)."""
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return replace(self, width=w, height=h, fx=self.fx * sx, fy=self.fy * sy,
                       cx=self.cx * sx, cy=self.cy * sy)  # fmt: skip

    def frustum_corners(self, distance: float) -> np.ndarray:
        """(4, 3) world corners of the image plane at ``distance``: TL, TR, BR, BL."""
        px = np.array([[0, 0], [self.width, 0], [self.width, self.height], [0, self.height]], float)
        x = (px[:, 0] - self.cx) / self.fx * distance
        y = -(px[:, 1] - self.cy) / self.fy * distance
        cam = np.stack([x, y, -np.full(4, distance)], axis=1)
        return cam @ self.pose[:3, :3].T + self.pose[:3, 3]

    def as_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "pose": self.pose.tolist(),
                "znear": self.znear, "zfar": self.zfar}  # fmt: skip


def look_at_pose(eye, target, up) -> np.ndarray:
    """Camera-to-world matrix looking from ``eye`` to ``target`` (OpenGL: −z forward)."""
    eye, target, up = (np.asarray(v, dtype=np.float64).reshape(3) for v in (eye, target, up))
    fwd = target - eye
    if np.linalg.norm(fwd) < 1e-12:
        raise ValueError("camera eye and target are the same point")
    z = -fwd / np.linalg.norm(fwd)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9 * max(1.0, np.linalg.norm(up)):
        raise ValueError("camera up vector is parallel to the viewing direction (or zero)")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def within(v, limit: float) -> bool:
    """Whether a TOML value is a number (not a bool) of magnitude ≤ ``limit``: a 400-digit integer
    overflows ``math.isfinite``, so integers are compared as they are."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    return abs(v) <= limit if isinstance(v, int) else math.isfinite(v) and abs(v) <= limit


def shown_value(v) -> str:
    """A TOML value as an error quotes it: a number short (``1e+13``, a 400-digit integer by its
    length), a list by its items, anything else by ``repr`` cut to 60 characters."""
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(shown_value(c) for c in v[:4]) + (", …]" if len(v) > 4 else "]")
    if isinstance(v, int) and not isinstance(v, bool):
        digits = str(abs(v))
        return str(v) if len(digits) <= 15 else f"{'-' if v < 0 else ''}{digits[:6]}… ({len(digits)} digits)"
    if isinstance(v, float):
        return f"{v:g}"
    text = repr(v)
    return text if len(text) <= 60 else text[:59] + "…"


def camera_from_dict(d: Mapping, file: str = "<camera>") -> Camera:
    """Build a camera from a scene's ``[camera]`` table (see DESIGN.md); errors name the file."""

    def num(key, default=None):
        if key not in d:
            if default is None:
                raise PSMLError(f"[camera] needs {key!r}", file=file)
            return default
        v = d[key]
        if not within(v, MAX_VALUE):
            raise PSMLError(f"[camera] {key} must be a finite number within ±{MAX_VALUE:.0e}, got {shown_value(v)}",
                            file=file)  # fmt: skip
        return float(v)

    def vec(key, default=None):
        v = d.get(key, default)
        if v is None:
            raise PSMLError(f"[camera] needs {key!r} = [x, y, z]", file=file)
        if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(within(c, MAX_VALUE) for c in v)):
            raise PSMLError(f"[camera] {key} must be three finite numbers, got {shown_value(v)}", file=file)
        return v

    def pixels(key):
        if key not in d:
            raise PSMLError(f"[camera] needs {key!r}", file=file)
        v = d[key]
        if not (within(v, MAX_PIXELS) and v == int(v) and v >= 1):
            raise PSMLError(f"[camera] {key} must be a whole number of pixels in 1..{MAX_PIXELS}, got {shown_value(v)}",
                            file=file)  # fmt: skip
        return int(v)

    width, height = pixels("width"), pixels("height")
    znear, zfar = num("znear", 0.05), num("zfar", 1000.0)
    if not 0 < znear < zfar or zfar / znear > 1e7:
        raise PSMLError(f"[camera] needs 0 < znear < zfar ≤ 10⁷ × znear (depth precision), got {znear}, {zfar}",
                        file=file)  # fmt: skip
    try:
        pose = look_at_pose(vec("eye"), vec("target"), vec("up", [0.0, 1.0, 0.0]))
        if "fx" in d:
            fx, fy = num("fx"), num("fy", num("fx"))
            cx, cy = num("cx", width / 2), num("cy", height / 2)
            if fx <= 0 or fy <= 0:
                raise ValueError(f"fx and fy must be > 0, got {fx}, {fy}")
            return Camera(width, height, fx, fy, cx, cy, pose, znear, zfar)
        return Camera.look_at(vec("eye"), vec("target"), vec("up", [0.0, 1.0, 0.0]),
                              yfov_deg=num("yfov_deg", 40.0), width=width, height=height,
                              znear=znear, zfar=zfar)  # fmt: skip
    except ValueError as e:
        raise PSMLError(f"degenerate camera: {e}", file=file) from None
