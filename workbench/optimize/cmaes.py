"""A global-then-local searcher for the paper's fragile descent.

1. CMA-ES (the ``cma`` package) over the unit box at a quarter of the resolution, where each
   energy costs a fraction of a full render and the pixel-quantised landscape is smoother
   (``coarse_evals=0`` skips it: after coordinate sweeps it may find nothing lower);
2. CMA-ES again at half resolution from the best point with a smaller step;
3. a compass (pattern) search at full resolution, with random diagonal moves when no axis move
   helps: derivative-free, so the discrete jumps of repeat counts cannot send it astray, and it
   only ever accepts lower energies (``pattern_pick="combine"`` also tries every coordinate's
   better axis move at once: bench artdeco's ``FIT``);
4. while it helps (``fine_rounds``), a narrow CMA-ES at full resolution and the compass search
   again: CMA-ES follows coupled, weakly observed valleys where the compass search stalls.
``restarts`` repeats stage 1 from fresh random starts and keeps the best; ``polish="lbfgs"``
runs L-BFGS-B on the exact gradient before each compass search (docs/results.md: measured, not the default).
"""

from __future__ import annotations

import warnings
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..objective import Objective
from .base import Iteration


@dataclass
class CoarseToFineCMA:
    coarse_scale: float = 0.25
    coarse_evals: int = 800  # 0: no stage 1 (after coordinate sweeps it may find nothing better)
    mid_scale: float = 0.5
    mid_evals: int = 400
    sigma0: float = 0.3
    restarts: int = 0
    sweeps: int = 0  # coordinate sweeps before CMA-ES: each parameter scanned over its whole range
    sweep_points: int = 17
    sweep_starts: int = 1  # the sweeps run from θ0 and from sweep_starts − 1 random points
    pattern_step: float = 0.02  # first compass step, fraction of each range
    pattern_min: float = 5e-4
    # "first": the first axis move that lowers E, as a serial compass search; "combine": also
    # every coordinate's better axis move at once, taken when it beats the best single move
    pattern_pick: str = "first"
    fine_rounds: int = 2  # compass search, then a narrow full-resolution CMA-ES, while it helps
    fine_evals: int = 300
    fine_sigma: float = 0.01
    polish: str = "pattern"  # or "lbfgs": L-BFGS-B on the exact gradient before each compass search
    max_iter: int = 10_000
    seed: int = 0
    name: str = "cmaes"

    def __post_init__(self) -> None:
        if self.pattern_pick not in ("first", "combine"):
            raise ValueError(f"pattern_pick is 'first' or 'combine', not {self.pattern_pick!r}")

    def _cma(self, obj, u0, sigma, evals, seed, free) -> Iterator[tuple[np.ndarray, float]]:
        import cma

        ps = obj.params
        n = len(free)
        x0 = np.clip(u0[free], 0.0, 1.0)
        opts = {"bounds": [0.0, 1.0], "maxfevals": evals, "seed": seed + 1, "verbose": -9,
                "tolx": 1e-4, "tolfun": 1e-7, "CMA_stds": None}  # fmt: skip
        if n == 1:  # cma needs ≥ 2 dimensions: add a dummy coordinate
            x0 = np.array([x0[0], 0.5])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            es = cma.CMAEvolutionStrategy(x0, sigma, opts)
            while not es.stop():
                xs = es.ask()
                full = [self._embed(u0, free, x[:n]) for x in xs]
                es.tell(xs, list(obj.energies([ps.from_unit(u) for u in full])))  # a generation at once
                best = es.result.xbest
                if best is not None:
                    yield self._embed(u0, free, np.asarray(best)[:n]), float(es.result.fbest)

    def _cma_end(self, obj, u0, sigma, evals, seed, free) -> np.ndarray:
        """The best point of a whole CMA-ES run (``u0`` if it stops at once)."""
        last = deque(self._cma(obj, u0, sigma, evals, seed, free), maxlen=1)
        return last[0][0] if last else u0

    @staticmethod
    def _embed(u0, free, x) -> np.ndarray:
        u = u0.copy()
        u[free] = np.clip(x, 0.0, 1.0)
        return u

    def iterate(self, objective: Objective, theta0: np.ndarray) -> Iterator[Iteration]:
        ps = objective.params
        free = np.flatnonzero(ps.free)
        rng = np.random.default_rng(self.seed)
        it = 0

        def emit(u, e=None):  # e: u's full-resolution energy when already known
            nonlocal it
            e = objective.energy(ps.from_unit(u)) if e is None else e
            it += 1
            return Iteration(it, ps.from_unit(u), e, objective.evaluations, objective.renders), e

        u_best = np.clip(ps.to_unit(np.asarray(theta0, float)), 0, 1)
        e_best = objective.energy(ps.from_unit(u_best))
        yield Iteration(0, ps.from_unit(u_best), e_best, objective.evaluations, objective.renders)
        if len(free) == 0:
            return
        stages = [(self.coarse_scale, self.coarse_evals, self.sigma0)]
        coarse = objective.scaled(self.coarse_scale)
        mid = objective.scaled(self.mid_scale)
        if self.sweeps:
            ends = []
            for k in range(self.sweep_starts):
                start = u_best if k == 0 else self._embed(u_best, free, rng.random(len(free)))
                u = self._sweep(coarse, start, free)
                ends.append((coarse.energy(ps.from_unit(u)), k, u))
            u_best = min(ends, key=lambda t: t[:2])[2]
            rec, e_best = emit(u_best)
            yield rec
        for restart in range(self.restarts + 1 if self.coarse_evals > 0 else 0):  # 0: the sweeps' point goes on
            start = u_best if restart == 0 else self._embed(u_best, free, rng.random(len(free)))
            _, evals, sigma = stages[0]
            u_stage = start
            for k, (u, _) in enumerate(self._cma(coarse, start,
                                                 sigma, evals, self.seed + restart, free)):  # fmt: skip
                u_stage = u
                if k % 10 == 0:
                    rec, e = emit(u)
                    if e < e_best:
                        u_best, e_best = u, e
                    yield rec
            rec, e = emit(u_stage)
            if e < e_best:
                u_best, e_best = u_stage, e
            yield rec
        u_mid = self._cma_end(mid, u_best, 0.05, self.mid_evals, self.seed + 99, free)
        rec, e = emit(u_mid)
        if e < e_best:
            u_best, e_best = u_mid, e
        yield rec
        for polish in range(self.fine_rounds + 1):
            if self.polish == "lbfgs":
                from .lbfgs import LBFGS

                for step in LBFGS(max_iter=100).iterate(objective, ps.from_unit(u_best)):
                    if step.energy < e_best - 1e-12:
                        u_best, e_best = ps.to_unit(step.theta), step.energy
                        rec, _ = emit(u_best, e_best)
                        yield rec
            for rec in self._pattern(objective, u_best, e_best, free, emit):
                yield rec
            u_best, e_best = ps.to_unit(rec.theta), rec.energy
            if polish == self.fine_rounds:
                break
            # a narrow CMA-ES at full resolution: it follows the coupled, weakly observed valleys
            # (a handle's depth against its reach) where the compass search stalls on a bump
            u_fine = self._cma_end(objective, u_best, self.fine_sigma, self.fine_evals,
                                   self.seed + 55 + polish, free)  # fmt: skip
            rec, e = emit(u_fine)
            yield rec
            if e >= e_best - 1e-12:
                break
            u_best, e_best = u_fine, e

    def propose(self, objective: Objective, theta0: np.ndarray) -> np.ndarray:
        """The coarse global stage alone (CMA-ES at ``coarse_scale`` from θ0, and the restarts
        from random points): a cheap guess of the basin, e.g. one view's guess for a joint fit."""
        ps = objective.params
        free = np.flatnonzero(ps.free)
        coarse = objective.scaled(self.coarse_scale)
        rng = np.random.default_rng(self.seed)
        u0 = np.clip(ps.to_unit(np.asarray(theta0, float)), 0, 1)
        best = (coarse.energy(ps.from_unit(u0)), u0)
        for restart in range(self.restarts + 1 if len(free) else 0):
            start = u0 if restart == 0 else self._embed(u0, free, rng.random(len(free)))
            u = self._cma_end(coarse, start, self.sigma0, self.coarse_evals, self.seed + restart, free)
            e = coarse.energy(ps.from_unit(u))
            if e < best[0]:
                best = (e, u)
        return ps.from_unit(best[1])

    def _sweep(self, obj: Objective, u: np.ndarray, free: np.ndarray) -> np.ndarray:
        """Scan each free coordinate over a grid of its whole range, keep the best, repeat: global
        along every axis, so repeat counts and band positions jump straight to their basin."""
        ps = obj.params
        grid = np.linspace(0.0, 1.0, self.sweep_points)
        u = u.copy()
        e = obj.energy(ps.from_unit(u))
        for _ in range(self.sweeps):
            for i in free:
                cands = np.repeat(u[None], len(grid), axis=0)
                cands[:, i] = grid
                es = obj.energies([ps.from_unit(c) for c in cands])
                k = int(np.argmin(es))
                if es[k] < e:  # ties keep the current point
                    u, e = cands[k], float(es[k])
        return u

    def _pattern(self, objective, u, e, free, emit) -> Iterator[Iteration]:
        """Compass search: try ±step on each free coordinate; when none helps, try as many random
        diagonal directions (coupled parameters, e.g. a part's size and offset, often only
        improve together on a pixel-quantised energy); double the step after a success, halve it
        after a failure.

        The first move that lowers E is taken, as in a serial search, but all moves of a step
        are evaluated at once (:meth:`_first_better`): a batch of close θ derives and renders in
        one pass, so the moves a serial search would not have tried cost less than the serial
        evaluations they replace. The path is the serial search's, to the bit. With
        ``pattern_pick="combine"`` a step takes :meth:`_combined`'s move instead (the diagonal
        moves stay first-better).
        """
        rng = np.random.default_rng(self.seed + 7)
        step = self.pattern_step
        while step >= self.pattern_min:
            moves = []
            for i in free:
                for sign in (1.0, -1.0):
                    v = u.copy()
                    v[i] = np.clip(v[i] + sign * step, 0.0, 1.0)
                    if v[i] != u[i]:
                        moves.append(v)
            if self.pattern_pick == "first":
                k, ev = self._first_better(objective, moves, e)
                v = None if k is None else moves[k]
            else:
                v, ev = self._combined(objective, moves, e, u)
            if v is None and len(free) > 1:
                state = rng.bit_generator.state
                n = 2 * len(free)
                d = [rng.choice([-1.0, 0.0, 1.0], len(free)) for _ in range(n)]
                moves = [self._embed(u, free, u[free] + step * dj) for dj in d]
                k, ev = self._first_better(objective, moves, e)
                v = None if k is None else moves[k]
                rng.bit_generator.state = state  # draw only the directions a serial search draws
                for _ in range(n if k is None else k + 1):
                    rng.choice([-1.0, 0.0, 1.0], len(free))
            if v is not None:
                u, e = v, ev
            # expand after a success (a crawl at a step too small to move a pixel edge ends early
            # on a quantised energy), contract after a failure
            step = min(2 * step, self.pattern_step) if v is not None else step / 2
            rec, _ = emit(u, e)
            yield rec

    @staticmethod
    def _combined(objective, moves: list[np.ndarray], e: float, u: np.ndarray) -> tuple[np.ndarray | None, float]:
        """The axis move of least E, or every coordinate's better improving move at once where
        that lowers E more (one more evaluation): a facade's parts (margins, storeys, windows,
        balconies) are nearly separable, so their moves often add up. (None, e) when no move helps."""
        if not moves:
            return None, e
        es = objective.energies([objective.params.from_unit(v) for v in moves])
        better = np.flatnonzero(es < e - 1e-12)
        if not len(better):
            return None, e
        best = int(better[np.argmin(es[better])])
        delta, gain = np.zeros_like(u), np.zeros_like(u)
        for j in better:  # per coordinate, its move of larger gain
            i = int(np.argmax(np.abs(moves[j] - u)))
            if e - es[j] > gain[i]:
                delta[i], gain[i] = moves[j][i] - u[i], e - es[j]
        if np.count_nonzero(delta) > 1:
            v = np.clip(u + delta, 0.0, 1.0)
            ev = objective.energy(objective.params.from_unit(v))
            if ev < es[best]:
                return v, ev
        return moves[best], float(es[best])

    @staticmethod
    def _first_better(objective, moves: list[np.ndarray], e: float) -> tuple[int | None, float]:
        """The first move, in order, whose E is below ``e``, and its E (all moves are evaluated
        as one batch: on the facade that was faster than batches of 4 or 8 growing, 10.2 s
        against 12.7 s and 11.9 s of compass search)."""
        if not moves:
            return None, e
        es = objective.energies([objective.params.from_unit(v) for v in moves])
        better = np.flatnonzero(es < e - 1e-12)
        return (int(better[0]), float(es[better[0]])) if len(better) else (None, e)
