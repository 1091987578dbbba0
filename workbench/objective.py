"""θ → E: grammar, renderer and energy chained for the optimizer, with counters and a cache.

This is the only place the boxes meet; each stays unaware of the others.
"""

from __future__ import annotations

import threading
from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace

import numpy as np

from . import gradient
from .camera import MAX_PIXELS, Camera
from .energy import EnergyFunction, EnergyReport
from .likelihood import Likelihood
from .model import Model, ModelBatch, terminal_arrays
from .psml import Grammar, ParameterSet, PSMLError
from .render import LabelRenderer, default_renderer
from .view import OrbitView


class _Counters:
    """Evaluations and renders, shared by an objective and its scaled siblings, locked."""

    def __init__(self) -> None:
        self.evaluations = self.renders = 0
        self.lock = threading.Lock()

    def add(self, evaluations: int = 0, renders: int = 0) -> None:
        with self.lock:
            self.evaluations += evaluations
            self.renders += renders


class Problem:
    """What every E(θ) shares, one view or many: parameters, derivation, counters, batches.

    A subclass sets ``grammar``, ``model_params``, ``params``, ``n_model``, ``npix``, ``factor``,
    ``pool``, ``renderer`` and ``_counts``, and defines ``_energy_of(theta, model)``,
    ``_totals(thetas, models)`` (the summed cost at many θ, the models derived), ``views()``
    with ``part_theta(theta, i)`` (each view's :class:`Objective` and its θ) and
    ``_boundary_gradients(theta, motion, supersample)`` (the summed E and dE/dθ of every view).
    """

    @property
    def evaluations(self) -> int:
        """Energy evaluations so far, at every resolution of this problem."""
        return self._counts.evaluations

    @property
    def renders(self) -> int:
        """GL label passes so far (an unchanged model is not rendered again)."""
        return self._counts.renders

    def values(self, theta: np.ndarray) -> dict[str, float]:
        return self.params.as_dict(theta)

    def model(self, theta: np.ndarray) -> Model:
        return self.grammar.derive(self.model_params.as_dict(np.asarray(theta)[: self.n_model]))

    def models(self, thetas) -> Sequence[Model]:
        """The models at many θ, derived as one batch (:meth:`Grammar.derive_models`: kept as
        arrays, which the renderer draws without building the models)."""
        return self.grammar.derive_models([self.model_params.as_dict(np.asarray(t)[: self.n_model]) for t in thetas])

    def energy(self, theta: np.ndarray) -> float:
        """Mean −log p per pixel at θ."""
        return self._energy_of(theta, None)

    def energies(self, thetas: list[np.ndarray]) -> np.ndarray:
        """E at many θ: in the worker pool when there is one, else derived as one batch
        (:meth:`models`) and rendered as one batch (one vertex upload, one wait)."""
        if len(thetas) < 2:
            return np.array([self._energy_of(t, None) for t in thetas])
        if self.pool is None:
            models = self.models(thetas)
            self._counts.add(evaluations=len(thetas))
            return self._totals(thetas, models) / self.npix
        out = self.pool.energies(self.factor, thetas)
        self._counts.add(len(out), sum(r for _, r in out))
        return np.array([e for e, _ in out])

    def fd_gradient(self, theta: np.ndarray, h: float = 0.005) -> np.ndarray:
        """The paper's gradient: one-sided differences of E, ``h`` of each range, inwards at the
        upper bound (one render per free parameter; fixed ones and empty ranges get 0)."""
        theta = np.asarray(theta, dtype=np.float64)
        ps = self.params
        span = ps.upper - ps.lower
        step = np.where(theta + h * span <= ps.upper, h * span, -h * span)
        free = np.flatnonzero(ps.free & (span > 0))
        es = self.energies([theta, *(_moved(theta, j, step[j]) for j in free)])
        out = np.zeros(len(theta))
        out[free] = (es[1:] - es[0]) / step[free]
        return out

    def _model_or_none(self, theta: np.ndarray) -> Model | None:
        try:
            return self.model(theta)
        except PSMLError:
            return None

    def _steps(self, theta: np.ndarray) -> np.ndarray:
        """Derivation steps for the gradient: a millionth of each range, inwards at a bound."""
        lo, hi = self.params.lower, self.params.upper
        h = 1e-6 * np.maximum(hi - lo, 1e-9)
        return np.where(theta + h <= hi, h, -h)

    def motion(self, theta: np.ndarray) -> Motion:
        """How every terminal moves with each θg parameter at θ: derivations only, no render.

        A parameter whose step changes the derivation's terminals (a repeat count jumps within
        the step; θ0 often is one: 17.5 / 3.5 floors) is stepped the other way; if that jumps
        too, ``ok`` is False for it and :meth:`_finish` uses a finite difference of E.
        """
        m = self.n_model
        inward = self._steps(theta)[:m]
        steps = inward.copy()
        try:  # θ and its M steps as one batch, read as arrays (no models built but θ's)
            batch = self.models([theta, *(_moved(theta, j, steps[j]) for j in range(m))])
            model = batch[0]
            key, arrays = batch.arrays(0)
            moved = [batch.arrays(j + 1) for j in range(m)]
            moved = [a if k == key else _same(model, batch[j + 1]) for j, (k, a) in enumerate(moved)]
        except PSMLError:  # θ itself is refused (raise), or a step is: find which, one by one
            model = self.model(theta)
            arrays = terminal_arrays(model.terminals)
            moved = [_same(model, self._model_or_none(_moved(theta, j, steps[j]))) for j in range(m)]
        for j in range(m):
            if moved[j] is None:
                steps[j] = -steps[j]
                moved[j] = _same(model, self._model_or_none(_moved(theta, j, steps[j])))
        geometry = gradient.Geometry.of(arrays)
        dO, dS, dA, ok = gradient.terminal_rates(geometry, moved, steps)
        return Motion(model, geometry, inward, dO, dS, dA, ok)

    def energy_and_gradient(self, theta: np.ndarray, supersample: int = 1) -> tuple[float, np.ndarray]:
        """E(θ) and dE/dθ (mean cost per pixel, per unit of each parameter) from one render.

        The boundary integral of :mod:`workbench.gradient`: the render shows each boundary's
        owner and depth, one derivation per parameter (no render, :meth:`motion`) shows how
        each terminal moves.

        ``supersample`` s > 1 renders at s × s the resolution and returns the area-weighted
        energy (:meth:`supersampled_energy`) and its gradient: closer to the continuous
        derivative (on the facade's worst θ 20 % off at s = 1, under 10 % at s = 4; docs/results.md)
        for about s² times the render's cost.
        """
        theta = np.asarray(theta, dtype=np.float64)
        s = self.check_supersample(supersample)
        if not hasattr(self.renderer, "render_ids"):  # a renderer without terminal ids
            return self.energy(theta), self.fd_gradient(theta)
        motion = self.motion(theta)
        self._counts.add(evaluations=1)
        total, grad = self._boundary_gradients(theta, motion, s)
        return self._finish(theta, total / self.npix, grad / self.npix, motion, s)

    def check_supersample(self, s: int) -> int:
        """``s`` as an int, or ValueError saying why it cannot be used here."""
        s = supersample_factor(s)
        if s > 1 and not hasattr(self.renderer, "render_ids"):
            raise ValueError("supersample needs terminal ids: the 'gl' renderer, not 'pyrender'")
        side = max(max(v.camera.width, v.camera.height) for v in self.views())
        if side * s > MAX_PIXELS:
            raise ValueError(f"supersample {s} makes a render {side * s} pixels a side, more than "
                             f"{MAX_PIXELS}: use {MAX_PIXELS // side} or less")  # fmt: skip
        return s

    def _finish(self, theta: np.ndarray, e: float, grad: np.ndarray, motion: Motion,
                supersample: int = 1) -> tuple[float, np.ndarray]:  # fmt: skip
        for j in np.flatnonzero(~motion.ok):  # the paper's one-sided difference, inwards at a bound
            h = motion.inward[j] * 1e3
            grad[j] = (self.supersampled_energy(_moved(theta, j, h), supersample) - e) / h
        return e, grad

    def supersampled_energy(self, theta: np.ndarray, supersample: int) -> float:
        """The area-weighted E at θ (mean per pixel): rendered at ``supersample`` × ``supersample``
        the resolution, each sub-pixel scored with its pixel's cost. What
        ``energy_and_gradient(θ, supersample)`` differentiates; at 1, :meth:`energy`."""
        theta = np.asarray(theta, dtype=np.float64)
        if self.check_supersample(supersample) == 1:
            return self.energy(theta)
        self._counts.add(evaluations=1)
        model = self.model(theta)
        return sum(p.supersampled_total(self.part_theta(theta, i), supersample, model)
                   for i, p in enumerate(self.views())) / self.npix  # fmt: skip


def supersample_factor(s) -> int:
    """``s`` as an int if it is a whole number in 1..8 (8 is already 64 × a render), else ValueError."""
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 1 <= s <= 8:
        raise ValueError(f"supersample must be a whole number in 1..8, got {s!r}")
    return int(s)


def _same(model: Model, moved: Model | None) -> dict[str, np.ndarray] | None:
    """``moved``'s terminal arrays if it has ``model``'s terminals (a step with a derivative)."""
    return None if moved is None or not gradient.same_terminals(model, moved) else terminal_arrays(moved.terminals)


@dataclass(frozen=True, eq=False)
class Motion:
    """d(terminal origins, sizes, axes)/dθg at one θ (:func:`gradient.terminal_rates`)."""

    model: Model
    geometry: gradient.Geometry  # the model's terminals as arrays
    inward: np.ndarray  # the derivation step per θg parameter
    dO: np.ndarray
    dS: np.ndarray
    dA: np.ndarray
    ok: np.ndarray  # False: the derivation jumps both ways, E's finite difference is used


class Objective(Problem):
    """E(θ) for a vector θ in ``params`` order. Thread-safe; counts evaluations and renders.

    ``energy`` returns the mean cost per pixel (E / pixels) so that step sizes and tolerances
    do not depend on the image size; :meth:`report` gives the paper's total E.

    With a ``view`` (:class:`~workbench.view.OrbitView`) θ = (θg, θv): its last entries move the
    camera too, so the view is estimated with the model. Several views of one object are a
    :class:`~workbench.joint.JointObjective` of Objectives.
    """

    def __init__(self, grammar: Grammar, camera: Camera, likelihood: Likelihood,
                 params: ParameterSet | None = None, renderer: LabelRenderer | None = None,
                 _counts: _Counters | None = None, view: OrbitView | None = None) -> None:  # fmt: skip
        if likelihood.shape != (camera.height, camera.width):
            raise ValueError(f"likelihood {likelihood.shape} does not match camera "
                             f"{camera.height}×{camera.width}")  # fmt: skip
        self.grammar, self.camera, self.likelihood = grammar, camera, likelihood
        self.model_params = params or grammar.parameters
        self.view = view
        self.params = (self.model_params if view is None else
                       ParameterSet(self.model_params.params + view.parameters.params))  # fmt: skip
        self.n_model = len(self.model_params)
        self.renderer = renderer or default_renderer()
        self.energy_fn = EnergyFunction(likelihood)
        self.label_ids = {lab: k for k, lab in enumerate(likelihood.labels)}
        self._counts = _counts if _counts is not None else _Counters()
        self._lock = threading.Lock()
        self._last: tuple[bytes, np.ndarray] | None = None
        self.npix = camera.width * camera.height
        self.factor = 1.0  # resolution relative to the problem as given
        self.pool = None  # an EvaluatorPool for energies(); set by fit(..., workers=N)

    def spec(self) -> tuple:
        """What a worker process needs to build this problem again (:meth:`rebuild`)."""
        return (self.grammar, self.camera, self.likelihood, self.model_params, self.view)

    @classmethod
    def rebuild(cls, spec: tuple, renderer: LabelRenderer | None = None, counts=None) -> Objective:
        *args, view = spec
        return cls(*args, renderer, counts, view=view)

    def camera_at(self, theta: np.ndarray) -> Camera:
        """The view at θ: the scene's own unless θv is being estimated."""
        if self.view is None:
            return self.camera
        return self.view.camera(np.asarray(theta)[self.n_model :], like=self.camera)

    def label_map(self, theta: np.ndarray, model: Model | None = None) -> np.ndarray:
        model = model or self.model(theta)
        camera = self.camera_at(theta)
        key = self._key(model, camera)
        with self._lock:
            if self._last is not None and self._last[0] == key:
                return self._last[1]
            lm = self.renderer.render(model, camera, self.label_ids)
            lm.flags.writeable = False  # kept for the next call at this θ: a caller's edit would change it
            self._counts.add(renders=1)
            self._last = (key, lm)
        return lm

    @staticmethod
    def _key(model: Model, camera: Camera) -> bytes:
        return model.fingerprint + camera.pose.tobytes() + np.float64(camera.fy).tobytes()

    def total(self, theta: np.ndarray, model: Model | None = None) -> float:
        """The paper's E at θ (a sum over pixels), not counted as an evaluation."""
        return self.energy_fn.total(self.label_map(theta, model))

    def _energy_of(self, theta: np.ndarray, model: Model | None) -> float:
        self._counts.add(evaluations=1)
        return self.total(theta, model) / self.npix

    def _totals(self, thetas, models: list[Model]) -> np.ndarray:
        """The paper's E at many θ of known models: one batched render when the renderer has
        ``render_models``, each label map the one :meth:`label_map` gives (tested)."""
        if not hasattr(self.renderer, "render_models"):
            return np.array([self.total(t, m) for t, m in zip(thetas, models)])
        cameras = [self.camera_at(t) for t in thetas]
        twin = None
        if isinstance(models, ModelBatch):  # twins (the same model and view) are rendered once
            first, twin = models.distinct([np.asarray(t)[self.n_model :].tobytes() for t in thetas])
            if len(first) == len(models):  # no twins: keep the batch as it is, no copies
                twin = None
            else:
                models, cameras = models.take(first), [cameras[i] for i in first]
        maps = self.renderer.render_models(models, cameras, self.label_ids)
        self._counts.add(renders=len(maps))
        totals = np.array([self.energy_fn.total(lm) for lm in maps])
        return totals if twin is None else totals[twin]

    def views(self) -> list[Objective]:
        return [self]

    def part_theta(self, theta: np.ndarray, i: int) -> np.ndarray:
        return theta

    def supersampled_total(self, theta: np.ndarray, supersample: int, model: Model | None = None) -> float:
        """This view's area-weighted E at θ (a sum, 1× pixels' units), not counted as an evaluation."""
        s = self.check_supersample(supersample)
        lm = self.renderer.render(model or self.model(theta), self.camera_at(theta).scaled(s), self.label_ids)
        self._counts.add(renders=1)
        return self.energy_fn.total_supersampled(lm, s)

    def _boundary_gradients(self, theta: np.ndarray, motion: Motion, supersample: int) -> tuple[float, np.ndarray]:
        return self.boundary_gradient(theta, motion, supersample)

    def boundary_gradient(self, theta: np.ndarray, motion: Motion, supersample: int = 1) -> tuple[float, np.ndarray]:
        """This view's total E and dE/dθ (θ's length, not per pixel) from one render, the
        terminals moving as ``motion`` says; at ``supersample`` > 1 the area-weighted E's."""
        model, m, s = motion.model, self.n_model, supersample
        camera = self.camera_at(theta)
        cam = camera if s == 1 else camera.scaled(s)
        lm, terms, depth = self.renderer.render_ids(model, cam, self.label_ids)
        self._counts.add(renders=1)
        if s == 1:
            with self._lock:  # label_map(θ) of the same θ need not render again
                lm.flags.writeable = False
                self._last = (self._key(model, camera), lm)
            total = self.energy_fn.total(lm)
        else:
            total = self.energy_fn.total_supersampled(lm, s)
        bd = gradient.find_boundary(lm, terms, depth, self.likelihood.cost, cam, factor=s)
        grad = np.zeros(len(theta))
        if not len(bd):
            return total, grad
        # edges and velocities in sub-pixels: a sub-pixel's cost is 1/s² of its pixel's
        grad[:m] = gradient.boundary_sum(bd, gradient.boundary_velocity(cam, motion.geometry, bd, motion.dO,
                                                                        motion.dS, motion.dA)) / s**2  # fmt: skip
        steps = self._steps(theta)
        for j in range(m, len(theta)):  # θv: the image of a fixed point moves
            a = self.camera_at(_moved(theta, j, steps[j])).scaled(s).project(bd.owner_point)[0]
            b = self.camera_at(_moved(theta, j, -steps[j])).scaled(s).project(bd.owner_point)[0]
            grad[j] = gradient.boundary_sum(bd, ((a - b) / (2 * steps[j]))[:, None])[0] / s**2
        return total, grad

    def report(self, theta: np.ndarray) -> EnergyReport:
        return self.energy_fn.report(self.label_map(theta))

    def scaled(self, factor: float) -> Objective:
        """The same problem at ``factor`` × resolution (shares the renderer)."""
        cam = self.camera.scaled(factor)
        return self._sibling(cam, self.likelihood.resized(cam.height, cam.width), self.view, factor)

    def with_view_free(self, free: tuple[str, ...]) -> Objective:
        """The same problem with only the view parameters ``free`` free (θ keeps its length)."""
        return self._sibling(self.camera, self.likelihood, replace(self.view, free=tuple(free)), 1.0)

    def holding(self, names: Collection[str]) -> Objective:
        """The same problem with the θg parameters ``names`` held where θ puts them, as
        ``KEY.fixed = true`` holds one (θ keeps its length; the counters and renderer are shared,
        so a search in stages counts as one)."""
        return self._sibling(self.camera, self.likelihood, self.view, 1.0, self.model_params.holding(names))

    def _sibling(self, camera: Camera, likelihood: Likelihood, view, factor: float,
                 params: ParameterSet | None = None) -> Objective:  # fmt: skip
        # shares the renderer, the counters and the worker pool: the pool's workers only need
        # θ, its length unchanged, and the resolution factor
        out = Objective(self.grammar, camera, likelihood, self.model_params if params is None else params, self.renderer,
                        self._counts, view)  # fmt: skip
        out.factor, out.pool = self.factor * factor, self.pool
        return out


def _moved(theta: np.ndarray, j: int, step: float) -> np.ndarray:
    out = theta.copy()
    out[j] += step
    return out
