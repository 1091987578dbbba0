"""The paper's search (III-D5): numerical gradient by perturbing one parameter at a time,
θ ← θ − γ∇E, stop when |ΔE| < ε or after ``max_iter`` iterations.

Parameters move in unit coordinates (each scaled to its bounds) and are clipped to the bounds;
fixed parameters never move.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..objective import Objective
from .base import Iteration


@dataclass
class GradientDescent:
    gamma: float = 0.02  # step factor, in unit coordinates per (mean cost per pixel)
    eps: float = 1e-6  # stop when |ΔE| (mean cost per pixel) falls below this
    max_iter: int = 200
    h: float = 0.005  # finite-difference step, fraction of each parameter's range
    name: str = "gd"

    def iterate(self, objective: Objective, theta0: np.ndarray) -> Iterator[Iteration]:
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
