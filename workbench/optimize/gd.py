"""The paper's search (III-D5): θ ← θ − γ∇E, stop when |ΔE| < ε or after ``max_iter``
iterations. The gradient is exact, from one render (``gradient="exact"``, the default:
:meth:`~workbench.objective.Objective.energy_and_gradient`), or the paper's numerical one,
perturbing one parameter at a time (``gradient="fd"``: M + 1 renders a step).

Parameters move in unit coordinates (each scaled to its bounds) and are clipped to the bounds;
fixed parameters never move.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..objective import Objective, supersample_factor
from .base import Iteration


@dataclass
class GradientDescent:
    gamma: float = 0.02  # step factor, in unit coordinates per (mean cost per pixel)
    eps: float | None = None  # stop when |ΔE| (mean cost per pixel) falls below this: 1e-6
    # for "fd", 1e-7 for "exact" (a step costs one render, so a finer stop is cheap)
    max_iter: int | None = None  # 200 for "fd", 300 for "exact"
    h: float = 0.005  # finite-difference step, fraction of each parameter's range
    gradient: str = "exact"  # or "fd", the paper's one-sided differences
    supersample: int = 1  # the exact gradient of the area-weighted energy at S × S sub-pixels
    name: str = "gd"

    def __post_init__(self) -> None:
        if self.gradient not in GRADIENTS:
            raise ValueError(f"unknown gradient {self.gradient!r}: choose from {', '.join(GRADIENTS)}")
        exact = self.gradient == "exact"
        supersample_factor(self.supersample)
        if self.supersample != 1 and not exact:
            raise ValueError("supersample applies to the exact gradient, not to gradient='fd'")
        if self.eps is None:
            self.eps = 1e-7 if exact else 1e-6
        if self.max_iter is None:
            self.max_iter = 300 if exact else 200

    def iterate(self, objective: Objective, theta0: np.ndarray) -> Iterator[Iteration]:
        if self.gradient == "exact":
            yield from self._exact(objective, theta0)
            return
        ps = objective.params
        free = np.flatnonzero(ps.free)
        u = ps.to_unit(np.asarray(theta0, float))
        e = objective.energy(ps.from_unit(u))
        yield Iteration(0, ps.from_unit(u), e, objective.evaluations, objective.renders)
        for it in range(1, self.max_iter + 1):
            # one-sided differences, stepping inwards at the upper bound; evaluated together so a
            # worker pool can run them side by side
            du = np.where(u[free] + self.h <= 1, self.h, -self.h)
            probes = []
            for i, d in zip(free, du):
                v = u.copy()
                v[i] += d
                probes.append(ps.from_unit(v))
            grad = np.zeros_like(u)
            grad[free] = (objective.energies(probes) - e) / du
            u = np.clip(u - self.gamma * grad, 0.0, 1.0)
            e_new = objective.energy(ps.from_unit(u))
            yield Iteration(it, ps.from_unit(u), e_new, objective.evaluations, objective.renders)
            converged = abs(e_new - e) < self.eps
            e = e_new
            if converged:
                return

    def _exact(self, objective: Objective, theta0: np.ndarray) -> Iterator[Iteration]:
        ps = objective.params
        span = np.where(ps.free, ps.upper - ps.lower, 0.0)  # dθ/du; fixed ones never move
        u = ps.to_unit(np.asarray(theta0, float))
        e, g = objective.energy_and_gradient(ps.from_unit(u), self.supersample)
        yield Iteration(0, ps.from_unit(u), e, objective.evaluations, objective.renders)
        for it in range(1, self.max_iter + 1):
            u = np.clip(u - self.gamma * g * span, 0.0, 1.0)
            e_new, g = objective.energy_and_gradient(ps.from_unit(u), self.supersample)
            yield Iteration(it, ps.from_unit(u), e_new, objective.evaluations, objective.renders)
            converged = abs(e_new - e) < self.eps
            e = e_new
            if converged:
                return


GRADIENTS = ("exact", "fd")
