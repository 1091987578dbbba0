"""E(θ) over several views of one object: Σ_views E_view(θ) (the paper's future work).

Every view is an :class:`~workbench.objective.Objective` of its own camera and likelihoods; they
share the grammar, θg, the renderer and the counters. θ is θg followed by each estimated view's
θv, named ``view.NAME.yaw`` and so on. θg is derived once per θ, whatever the number of views,
and each view costs one render: an evaluation grows linearly with the views.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from .camera import Camera
from .energy import EnergyReport
from .likelihood import Likelihood
from .model import Model
from .objective import Objective, Problem, _Counters
from .psml import Grammar, ParameterSet
from .render import LabelRenderer, default_renderer
from .view import OrbitView

GAUGE_FIXED = ("distance", "yfov")  # never estimated in the first view: it fixes the world's scale


def combined(reports: Sequence[EnergyReport]) -> EnergyReport:
    """One report for several views: totals, per-label energies and pixel counts summed."""
    if len(reports) == 1:
        return reports[0]
    return EnergyReport(sum(r.total for r in reports),
                        {k: sum(r.per_label[k] for r in reports) for k in reports[0].per_label},
                        {k: sum(r.pixels[k] for r in reports) for k in reports[0].pixels})  # fmt: skip


class JointObjective(Problem):
    """Σ_views E(θ) as one problem with :class:`Objective`'s interface (mean cost per pixel
    over all views' pixels); ``parts`` are the views' own objectives, ``names`` their names."""

    def __init__(self, names: Sequence[str], parts: Sequence[Objective]) -> None:
        if len(names) != len(parts) or len(parts) < 2:
            raise ValueError("a joint objective needs two or more named views")
        p0 = parts[0]
        self.names, self.parts = tuple(names), tuple(parts)
        self.grammar, self.model_params, self.n_model = p0.grammar, p0.model_params, p0.n_model
        self.renderer, self._counts = p0.renderer, p0._counts
        self.label_ids, self.likelihood = p0.label_ids, p0.likelihood
        self.npix = sum(p.npix for p in parts)
        self.factor, self.pool = p0.factor, None
        rows, self._slices, at = list(self.model_params.params), [], self.n_model
        for name, p in zip(self.names, parts):
            extra = p.params.params[p.n_model :]
            rows += [replace(q, name=f"view.{name}.{q.name[5:]}") for q in extra]
            self._slices.append(slice(at, at + len(extra)))
            at += len(extra)
        self.params = ParameterSet(tuple(rows))

    @classmethod
    def of(cls, grammar: Grammar, views: Sequence[tuple[str, Camera, Likelihood, OrbitView | None]],
           params: ParameterSet | None = None, renderer: LabelRenderer | None = None) -> JointObjective:  # fmt: skip
        """One part per (name, camera, likelihood, view) sharing a renderer and counters."""
        renderer, counts = renderer or default_renderer(), _Counters()
        return cls([v[0] for v in views], [Objective(grammar, cam, lik, params, renderer, counts, view)
                                           for _, cam, lik, view in views])  # fmt: skip

    def spec(self) -> tuple:
        return (self.names, tuple(p.spec() for p in self.parts))

    @classmethod
    def rebuild(cls, spec: tuple) -> JointObjective:
        names, specs = spec
        renderer, counts = default_renderer(), _Counters()
        return cls(names, [Objective.rebuild(s, renderer, counts) for s in specs])

    @property
    def camera(self) -> Camera:
        return self.parts[0].camera

    @property
    def view(self) -> tuple[OrbitView | None, ...] | None:
        """Each part's orbit, or None when no view is estimated (as :attr:`Objective.view`)."""
        views = tuple(p.view for p in self.parts)
        return None if all(v is None for v in views) else views

    def part_theta(self, theta: np.ndarray, i: int) -> np.ndarray:
        """θ as view ``i``'s objective sees it: θg and that view's θv."""
        theta = np.asarray(theta, dtype=np.float64)
        return np.concatenate([theta[: self.n_model], theta[self._slices[i]]])

    def cameras_at(self, theta: np.ndarray) -> list[Camera]:
        return [p.camera_at(self.part_theta(theta, i)) for i, p in enumerate(self.parts)]

    def camera_at(self, theta: np.ndarray) -> Camera:
        """The first view's camera (see :meth:`cameras_at` for all)."""
        return self.parts[0].camera_at(self.part_theta(theta, 0))

    def label_maps(self, theta: np.ndarray, model: Model | None = None) -> list[np.ndarray]:
        model = model or self.model(theta)
        return [p.label_map(self.part_theta(theta, i), model) for i, p in enumerate(self.parts)]

    def label_map(self, theta: np.ndarray, model: Model | None = None) -> np.ndarray:
        """The first view's label map (see :meth:`label_maps` for all)."""
        return self.parts[0].label_map(self.part_theta(theta, 0), model)

    def _energy_of(self, theta: np.ndarray, model: Model | None) -> float:
        self._counts.add(evaluations=1)
        model = model or self.model(theta)
        return sum(p.total(self.part_theta(theta, i), model) for i, p in enumerate(self.parts)) / self.npix

    def _totals(self, thetas, models: list[Model]) -> np.ndarray:
        return sum(p._totals([self.part_theta(t, i) for t in thetas], models) for i, p in enumerate(self.parts))

    def views(self) -> list:
        return self.parts

    def _boundary_gradients(self, theta: np.ndarray, motion, supersample: int) -> tuple[float, np.ndarray]:
        """One render per view; θg's derivations (``motion``) are shared by every view."""
        total, grad, m = 0.0, np.zeros(len(theta)), self.n_model
        for i, p in enumerate(self.parts):
            t, g = p.boundary_gradient(self.part_theta(theta, i), motion, supersample)
            total += t
            grad[:m] += g[:m]
            grad[self._slices[i]] += g[m:]
        return total, grad

    def reports(self, theta: np.ndarray) -> list[EnergyReport]:
        """Each view's energy report at θ."""
        return [p.report(self.part_theta(theta, i)) for i, p in enumerate(self.parts)]

    def report(self, theta: np.ndarray) -> EnergyReport:
        """The joint report: totals, per-label energies and pixel counts summed over the views."""
        return combined(self.reports(theta))

    def scaled(self, factor: float) -> JointObjective:
        out = JointObjective(self.names, [p.scaled(factor) for p in self.parts])
        out.pool = self.pool
        return out

    def with_view_free(self, free: tuple[str, ...]) -> JointObjective:
        parts = [p if p.view is None else p.with_view_free(tuple(f for f in free if i or f not in GAUGE_FIXED))
                 for i, p in enumerate(self.parts)]  # fmt: skip
        out = JointObjective(self.names, parts)
        out.factor, out.pool = self.factor, self.pool
        return out
