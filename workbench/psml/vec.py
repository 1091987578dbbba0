"""Small vector helpers of a derivation, elementwise so one derivation and a batch of them
(:mod:`workbench.psml.batch`, a leading lane axis) compute every lane with the same bits."""

from __future__ import annotations

import math

import numpy as np


def _axis_rotation(axis: np.ndarray, deg) -> np.ndarray:
    """Right-hand rotation matrix about unit ``axis`` (acts on column vectors); ``axis`` (..., 3)
    and ``deg`` (...) batch, each lane computed as the scalar case is (``math`` per lane)."""
    if np.ndim(deg) == 0 and axis.ndim == 1:  # one derivation: plain floats, no numpy calls
        a = math.radians(deg)
        x, y, z = axis
        c, s, C = math.cos(a), math.sin(a), 1 - math.cos(a)
        return np.array([
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ])  # fmt: skip
    a = np.asarray(deg, dtype=np.float64) * (math.pi / 180.0)  # math.radians, exactly
    cos = np.vectorize(math.cos, otypes=[np.float64])(a)
    sin = np.vectorize(math.sin, otypes=[np.float64])(a)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    c, s, C = cos, sin, 1 - cos
    rows = [
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ]  # fmt: skip
    return np.stack([np.stack(np.broadcast_arrays(*r), axis=-1) for r in rows], axis=-2)


def _max0(v):
    """max(0.0, v), also for a batch's lanes (0.0 where v is ±0, as ``max`` gives)."""
    return np.maximum(0.0, v) if isinstance(v, np.ndarray) else max(0.0, v)


def _vecmat(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """v @ m for (..., 3) by (..., 3, 3), summed in a fixed order: elementwise, so a batch of
    derivations gives each lane exactly the bits its own derivation gives (BLAS might not)."""
    return v[..., 0:1] * m[..., 0, :] + v[..., 1:2] * m[..., 1, :] + v[..., 2:3] * m[..., 2, :]


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for (..., 3, 3) matrices, in the fixed order of :func:`_vecmat`."""
    return (a[..., :, 0:1] * b[..., 0:1, :] + a[..., :, 1:2] * b[..., 1:2, :]
            + a[..., :, 2:3] * b[..., 2:3, :])  # fmt: skip
