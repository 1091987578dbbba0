"""dE/dθ from one label render: the boundary integral.

The label map is piecewise constant in θ, but E(θ) = Σ_L ∫_{R_L(θ)} D_L (D_L = −log p_L) is not:
moving the boundary between regions A and B by δ along its normal n (from A to B) turns an area
δ·dl of B into A, so

    dE/dθ_j = ∮ (D_A − D_B) · (v_j · n) dl,

where v_j is the image-plane velocity of the boundary under θ_j. On the pixel grid the boundary
is the set of pixel edges between differently labelled neighbours: each is one pixel long with a
normal along x or y, so the integral is a sum over those edges.

A boundary moves with the *front* surface beside it (an occlusion edge is the silhouette of the
nearer terminal; a silhouette against the background is the terminal's). The render gives, per
pixel, the terminal it shows and its depth, so each edge knows its owner and the 3D point on it.
The owner's velocity field comes from the derivation alone: a terminal maps its scope's
coordinates u to ``origin + (u · size) @ axes``, so deriving at θ + h·e_j (no render) gives the
rate of change of every terminal's origin, size and axes, and with them the velocity of any point
on it; the camera's Jacobian takes that to the image. A view parameter θv moves the image of a
fixed point instead.

Where this is not exact (the caller falls back or accepts it; docs/results.md, "Exact gradient"):
a step in θ_j that changes the derivation's discrete choices (a repeat count, a condition: the
energy jumps, there is no derivative); a terminal appearing or vanishing; clip planes of curved
primitives cut by splits (their cut moves, the material field does not show it); the near and
far clipping planes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .model import Model


@dataclass(frozen=True)
class Boundary:
    """The pixel edges between differently labelled neighbours, one row each.

    ``axis`` 0: an edge between (i, j) and (i, j + 1), normal +x; 1: between (i, j) and
    (i + 1, j), normal +y (image rows grow downwards). ``weight`` is D_A − D_B at the edge, A
    the first pixel's label. Per side k (0 the first pixel, 1 the second): ``terminal[k]``
    (−1: background), ``point[k]`` the world point of its surface at the edge and ``slope[k]``
    the image gradient (d/dx, d/dy) of its window depth (NaN where not seen).

    ``owner`` is the side whose terminal the edge moves with: the nearer one at an occlusion
    edge, where the other surface goes on behind. ``touching`` marks edges where the two
    surfaces meet at an angle. If either surface goes on past the edge, behind the other (a
    block's side face meeting a lower neighbour's top, a wall meeting a window's reveal), the
    edge is where the surfaces intersect and moves with both; if both end there (a dome on its
    tower, glued), it moves with either (``beyond`` tells which).
    """

    axis: np.ndarray
    weight: np.ndarray
    terminal: np.ndarray  # (2, n)
    point: np.ndarray  # (2, n, 3)
    beyond: np.ndarray  # (2, n, 3): each surface extended a pixel past the edge
    slope: np.ndarray  # (2, n, 2)
    owner: np.ndarray  # (n,) 0 or 1
    touching: np.ndarray  # (n,) bool

    def __len__(self) -> int:
        return len(self.axis)

    @property
    def owner_terminal(self) -> np.ndarray:
        return np.where(self.owner == 0, self.terminal[0], self.terminal[1])

    @property
    def owner_point(self) -> np.ndarray:
        return np.where((self.owner == 0)[:, None], self.point[0], self.point[1])


@dataclass(frozen=True)
class Geometry:
    """Every terminal's frame, ``origin`` and ``size`` (T, 3) and ``axes`` (T, 3, 3, orthonormal
    rows), and its solid's extent in scope units, ``lo`` and ``hi`` (T, 3): primitive and clip
    planes together."""

    origin: np.ndarray
    size: np.ndarray
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def of(cls, arrays: Mapping[str, np.ndarray]) -> Geometry:
        """From :func:`~workbench.model.terminal_arrays` (or a batch's, ``ModelBatch.arrays``)."""
        a = arrays
        lo, hi = np.maximum(a["prim_lo"], a["clip_lo"]), np.minimum(a["prim_hi"], a["clip_hi"])
        return cls(a["origin"], a["size"], a["axes"], lo, hi)


def unproject(camera: Camera, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points (n, 3) at pixel positions (n, 2) (x right, y down) and window depths (n,)."""
    n, f = camera.znear, camera.zfar
    z_ndc = 2.0 * depth.astype(np.float64) - 1.0
    # inverse of the projection's z row: z_ndc = ((f + n) z + 2fn) / ((n − f)(−z))
    d = (2.0 * f * n / (n - f)) / (z_ndc + (f + n) / (n - f))  # distance along −z
    cam = np.stack([(pixels[:, 0] - camera.cx) * d / camera.fx,
                    -(pixels[:, 1] - camera.cy) * d / camera.fy, -d], axis=1)  # fmt: skip
    return camera.pose[:3, 3] + cam @ camera.pose[:3, :3].T


def depth_rate(camera: Camera, points: np.ndarray) -> np.ndarray:
    """d(window depth)/d(world point) (n, 3)."""
    n, f = camera.znear, camera.zfar
    z = ((points - camera.pose[:3, 3]) @ camera.pose[:3, :3])[:, 2]
    # window depth = (z_ndc + 1) / 2 with z_ndc = −(f + n)/(n − f) − 2fn / ((n − f) z)
    dd_dz = f * n / ((n - f) * -1.0) / z**2 * -1.0
    return dd_dz[:, None] * camera.pose[:3, 2][None]


def _slope(terminals: np.ndarray, depth: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """(n, 2) image gradient (d/dx, d/dy) of the window depth at pixels (i, j) within their own
    terminal: central where both neighbours show it, one-sided where one does, NaN where none."""
    H, W = depth.shape
    t = terminals[i, j]
    d = depth[i, j].astype(np.float64)
    out = np.empty((len(i), 2))
    for k, (di, dj) in enumerate(((0, 1), (1, 0))):
        sides = []
        for sgn in (1, -1):
            ni, nj = i + sgn * di, j + sgn * dj
            ok = (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
            ni, nj = np.clip(ni, 0, H - 1), np.clip(nj, 0, W - 1)
            ok &= terminals[ni, nj] == t
            sides.append(np.where(ok, sgn * (depth[ni, nj] - d), np.nan))
        f, b = sides
        out[:, k] = np.where(np.isnan(f), b, np.where(np.isnan(b), f, 0.5 * (f + b)))
    return out


# pixel offsets around an axis-0 edge between (i, j) and (i, j + 1), symmetric about its midpoint
_DI, _DJ = np.mgrid[-2:3, -1:3]
_WEIGHT = np.exp(-(_DI**2 + (_DJ - 0.5) ** 2) / (2 * 1.5**2))


def _edge_normal(lab: np.ndarray, i: np.ndarray, j: np.ndarray, axis: int) -> np.ndarray:
    """(n, 2) unit image normals (x, y) of the label boundary at each pixel edge, from the first
    pixel's side to the second: the first moment of the label sign (+1: the first pixel's label)
    over a window symmetric about the edge's midpoint. Only good enough to tell the two sides of
    a boundary apart (as a sum's normal it was worse than the edge's own: exact along the axes,
    up to 20° off on a straight line at 45°, a blend at corners). Where the window cannot tell,
    the edge's own normal."""
    H, W = lab.shape
    di, dj = (_DI, _DJ) if axis == 0 else (_DJ, _DI)
    ni = np.clip(i[:, None, None] + di, 0, H - 1)
    nj = np.clip(j[:, None, None] + dj, 0, W - 1)
    sign = np.where(lab[ni, nj] == lab[i, j][:, None, None], 1.0, -1.0) * _WEIGHT
    ci, cj = di - 0.5 * axis, dj - 0.5 * (1 - axis)  # offsets from the midpoint
    n = -np.stack([(sign * cj).sum((1, 2)), (sign * ci).sum((1, 2))], axis=1)
    norm = np.linalg.norm(n, axis=1)
    ok = (norm > 1e-9) & (n[:, axis] > 0.0)
    return np.where(ok[:, None], n / np.where(ok, norm, 1.0)[:, None], np.eye(2)[axis])


def find_boundary(label_map: np.ndarray, terminals: np.ndarray, depth: np.ndarray,
                  cost: np.ndarray, camera: Camera, factor: int = 1) -> Boundary:  # fmt: skip
    """Every labelled edge of one render (``terminals`` −1 where background; ``cost`` (L, H, W)).

    ``factor`` > 1: the render is ``factor`` × ``factor`` the cost's resolution (supersampled),
    each of its pixels scored with the cost pixel it lies in."""
    lab = label_map.astype(np.intp)
    W = lab.shape[1]
    parts = []
    for axis in (0, 1):
        # flatnonzero and divmod: the same pixels in the same order as a 2-D nonzero, ~8× faster
        if axis == 0:
            i, j = np.divmod(np.flatnonzero(label_map[:, :-1] != label_map[:, 1:]), W - 1)
            qi, qj = i, j + 1
        else:
            i, j = np.divmod(np.flatnonzero(label_map[:-1, :] != label_map[1:, :]), W)
            qi, qj = i + 1, j
        a, b = lab[i, j], lab[qi, qj]
        ci, cj, cqi, cqj = (i, j, qi, qj) if factor == 1 else (i // factor, j // factor, qi // factor, qj // factor)
        # D at the edge: the mean of the two pixels' costs, for each side's label
        weight = 0.5 * (cost[a, ci, cj] + cost[a, cqi, cqj]) - 0.5 * (cost[b, ci, cj] + cost[b, cqi, cqj])
        px = np.stack([j + 0.5, i + 0.5], axis=1).astype(np.float64)
        px[:, axis] += 0.5
        si, sj = np.concatenate([i, qi]), np.concatenate([j, qj])  # both sides, read at once
        t_s, g_s = terminals[si, sj], _slope(terminals, depth, si, sj)
        d_s = np.where(t_s >= 0, depth[si, sj].astype(np.float64), np.inf)  # background: far
        side = []
        for k, toward in ((0, 0.5), (1, -0.5)):
            sl = slice(k * len(i), (k + 1) * len(i))
            # a planar face's window depth is affine in the image: extrapolate half a pixel
            side.append((t_s[sl], d_s[sl] + toward * np.nan_to_num(g_s[sl, axis]), g_s[sl]))
        (t0, d0, g0), (t1, d1, g1) = side
        owner = (d1 < d0).astype(np.intp)
        scale = np.nan_to_num(np.abs(g0).sum(1) + np.abs(g1).sum(1), nan=0.0)
        touching = (t0 >= 0) & (t1 >= 0) & np.isfinite(g0).all(1) & np.isfinite(g1).all(1)
        touching &= np.abs(d0 - d1) <= 2.0 * scale + 1e-7
        # meeting at an angle: the depth slopes differ (coplanar neighbours share the edge)
        touching &= np.abs(g0 - g1).sum(1) > 0.05 * scale
        # each surface a pixel past the edge (the boundary lies up to half a pixel either side of
        # it), along the boundary's own normal, not the pixel edge's: across a staircase edge of a
        # slanted boundary the grid's axis runs along the boundary. Only touching edges use it.
        normal = np.tile(np.eye(2)[axis], (len(i), 1))
        normal[touching] = _edge_normal(lab, i[touching], j[touching], axis)
        past = [(px + 2 * toward * normal, d_e + 2 * toward * (np.nan_to_num(g) * normal).sum(1))
                for toward, (_, d_e, g) in zip((0.5, -0.5), side)]  # fmt: skip
        keep = (t0 >= 0) | (t1 >= 0)  # both background: no edge (a label missing from the map)

        def at(p, d, keep=keep):
            return unproject(camera, p[keep], np.where(np.isfinite(d), d, 1.0)[keep])

        parts.append((np.full(keep.sum(), axis), weight[keep], np.stack([t0[keep], t1[keep]]),
                      np.stack([at(px, d0), at(px, d1)]), np.stack([at(*past[0]), at(*past[1])]),
                      np.stack([g0[keep], g1[keep]]), owner[keep], touching[keep]))  # fmt: skip
    cols = tuple(zip(*parts))
    stacked = [np.concatenate(x, axis=1 if k in (2, 3, 4, 5) else 0) for k, x in enumerate(cols)]
    axis, weight, term, point, beyond, slopes, owner, touching = stacked
    return Boundary(axis, weight.astype(np.float64), term, point.reshape(2, -1, 3), beyond.reshape(2, -1, 3),
                    slopes.reshape(2, -1, 2), owner, touching)  # fmt: skip


def screen_velocity(camera: Camera, points: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """Image velocities (n, M, 2) of world points (n, 3) moving at ``rates`` (n, M, 3)."""
    R = camera.pose[:3, :3]
    cam = (points - camera.pose[:3, 3]) @ R
    dcam = rates @ R
    d = -cam[:, 2:3]
    x, y = cam[:, 0:1], cam[:, 1:2]
    du = camera.fx * (dcam[..., 0] / d + x * dcam[..., 2] / d**2)
    dv = -camera.fy * (dcam[..., 1] / d + y * dcam[..., 2] / d**2)
    return np.stack([du, dv], axis=-1)


def terminal_rates(geometry: Geometry, moved: Sequence[Mapping[str, np.ndarray] | None], steps: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """d(origin), d(size), d(axes) of every terminal per parameter j, from the terminal arrays of
    the model at θ + steps[j]·e_j (``moved[j]``; None where that step changed the derivation's
    terminals, their number, kind or label: there is no derivative there): arrays (M, T, 3),
    (M, T, 3), (M, T, 3, 3), and ``ok`` (M,), False where ``moved[j]`` is None."""
    T, M = len(geometry.origin), len(moved)
    dO, dS, dA = np.zeros((M, T, 3)), np.zeros((M, T, 3)), np.zeros((M, T, 3, 3))
    ok = np.array([a is not None for a in moved], bool)
    for j in np.flatnonzero(ok):
        a, h = moved[j], steps[j]
        dO[j], dS[j], dA[j] = ((a[f] - getattr(geometry, f)) / h for f in ("origin", "size", "axes"))
    return dO, dS, dA, ok


def point_rates(geometry: Geometry, terminal: np.ndarray, point: np.ndarray, dO: np.ndarray,
                dS: np.ndarray, dA: np.ndarray) -> np.ndarray:  # fmt: skip
    """World velocities (n, M, 3) of points (n, 3) that move with their ``terminal`` (n,).

    A point at scope coordinates u is ``origin + (u ⊙ size) @ axes``, so its velocity is
    [1, u, u ⊙ size] times the stacked rates [dO; dS ⊙ axes; dA] of its terminal: one (7, 3M)
    matrix per terminal, built before the points gather them (≈ 3× faster than gathering dO,
    dS, dA per point)."""
    t, A = terminal, geometry.axes[terminal]
    s = geometry.size[t]
    u = np.matmul((point - geometry.origin[t])[:, None, :], A.transpose(0, 2, 1))[:, 0] / np.where(s > 0, s, 1.0)
    M, T = dO.shape[:2]
    K = np.concatenate([dO[:, :, None, :], dS[..., None] * geometry.axes[None], dA], axis=2)  # (M, T, 7, 3)
    K = K.transpose(1, 2, 0, 3).reshape(T, 7, M * 3)
    w = np.concatenate([np.ones((len(t), 1)), u, u * s], axis=1)
    return np.matmul(w[:, None, :], K[t])[:, 0].reshape(len(t), M, 3)


def boundary_velocity(camera: Camera, geometry: Geometry, boundary: Boundary, dO: np.ndarray,
                      dS: np.ndarray, dA: np.ndarray) -> np.ndarray:  # fmt: skip
    """Image velocities (n, M, 2) of the edges under each model parameter.

    An occlusion or coplanar edge moves with its owner's surface point. A contact edge is where
    the depths g = d₀ − d₁ of the two surfaces cross: it moves at −(∂g/∂θ)·∇g/|∇g|², with each
    ∂d/∂θ the change of that surface's depth at a fixed pixel (the point's own depth change less
    the depth slope times its image motion).
    """
    def rates(k, rows):
        t, x = boundary.terminal[k][rows], boundary.point[k][rows]
        V = point_rates(geometry, t, x, dO, dS, dA)
        return x, V, screen_velocity(camera, x, V)

    owner = boundary.owner_terminal
    out = screen_velocity(camera, boundary.owner_point,
                          point_rates(geometry, owner, boundary.owner_point, dO, dS, dA))  # fmt: skip
    rows = np.flatnonzero(boundary.touching)
    if len(rows):  # glued edges, where both surfaces end, move with their owner
        ends = [_leaves(geometry, boundary.terminal[k][rows], boundary.point[k][rows], boundary.beyond[k][rows])
                for k in (0, 1)]  # fmt: skip
        rows = rows[~(ends[0] & ends[1])]
    if len(rows):
        dd = []
        for k in (0, 1):
            x, V, v = rates(k, rows)
            g = boundary.slope[k][rows]
            dd.append(np.einsum("nk,nmk->nm", depth_rate(camera, x), V) - np.einsum("nk,nmk->nm", g, v))
        grad = boundary.slope[0][rows] - boundary.slope[1][rows]  # ∇g, from side 0 into side 1
        g_theta = dd[0] - dd[1]
        out[rows] = -g_theta[..., None] * grad[:, None, :] / (grad**2).sum(1)[:, None, None]
    return out


def _leaves(geometry: Geometry, terminal: np.ndarray, point: np.ndarray, beyond: np.ndarray) -> np.ndarray:
    """Whether each surface ends at the edge: its extension past the edge leaves the terminal."""
    O, S, A = geometry.origin[terminal], geometry.size[terminal], geometry.axes[terminal]
    lo, hi = geometry.lo[terminal], geometry.hi[terminal]
    s = np.where(S > 0, S, 1.0)

    def scope(x):
        return np.matmul((x - O)[:, None, :], A.transpose(0, 2, 1))[:, 0] / s

    u, v = scope(point), scope(beyond)
    # an eighth of the step (a pixel), in each axis's units: depth noise across a face stays
    # far below it, and a surface that ends between the two pixel centres goes out by 4× it
    tol = 0.125 * np.linalg.norm(beyond - point, axis=1)[:, None] / s + 1e-9
    def outside(x):
        return np.maximum(np.maximum(lo - x, x - hi), 0.0)

    # the edge point itself may sit up to half a pixel outside; what counts is going further out
    return (outside(v) - outside(u) > tol).any(1)


def boundary_sum(boundary: Boundary, velocity: np.ndarray) -> np.ndarray:
    """Σ over edges of (D_A − D_B)·(v · n), per parameter: ``velocity`` (n, M, 2) → (M,)."""
    vn = np.take_along_axis(velocity, boundary.axis[:, None, None], axis=2)[..., 0]
    return boundary.weight @ vn


def same_terminals(a: Model, b: Model) -> bool:
    return len(a.terminals) == len(b.terminals) and all(
        s.primitive == t.primitive and s.label == t.label and s.void == t.void
        for s, t in zip(a.terminals, b.terminals))  # fmt: skip
