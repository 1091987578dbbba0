"""Quasi-Newton search on the exact gradient: SciPy's L-BFGS-B inside the bounds.

Runs in unit coordinates (each free parameter scaled to its bounds) on
:meth:`~workbench.objective.Objective.energy_and_gradient`, one render per evaluation. SciPy
drives its own loop, so it runs in a helper thread and hands each accepted iterate over; closing
the generator stops it at the next evaluation.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..objective import Objective, supersample_factor
from .base import Iteration


class _Stopped(Exception):
    pass


@dataclass
class LBFGS:
    max_iter: int = 200
    ftol: float = 1e-9  # relative decrease of E below which SciPy stops
    gtol: float = 1e-7
    supersample: int = 1  # the exact gradient of the area-weighted energy at S × S sub-pixels
    name: str = "lbfgs"

    def __post_init__(self) -> None:
        supersample_factor(self.supersample)

    def iterate(self, objective: Objective, theta0: np.ndarray) -> Iterator[Iteration]:
        from scipy.optimize import minimize

        ps = objective.params
        free = np.flatnonzero(ps.free)
        span = (ps.upper - ps.lower)[free]
        u0 = ps.to_unit(np.asarray(theta0, float))
        out: queue.Queue = queue.Queue(maxsize=1)
        stop = threading.Event()
        cache: dict[bytes, tuple[float, np.ndarray]] = {}

        def theta(x):
            u = u0.copy()
            u[free] = np.clip(x, 0.0, 1.0)
            return ps.from_unit(u)

        def fun(x):
            if stop.is_set():
                raise _Stopped
            e, g = objective.energy_and_gradient(theta(x), self.supersample)
            cache.clear()
            cache[x.tobytes()] = (e, g)
            return e, g[free] * span

        def hand_over(item):  # blocks until taken, unless the generator was closed meanwhile
            while not stop.is_set():
                try:
                    out.put(item, timeout=0.05)
                    return
                except queue.Full:
                    pass
            raise _Stopped

        def callback(intermediate_result):
            if stop.is_set():
                raise _Stopped
            x = intermediate_result.x
            e = cache[x.tobytes()][0] if x.tobytes() in cache else objective.supersampled_energy(theta(x), self.supersample)
            hand_over(("it", theta(x), e))

        def run():
            try:
                minimize(fun, u0[free], jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(free),
                         callback=callback, options={"maxiter": self.max_iter, "ftol": self.ftol,
                                                     "gtol": self.gtol})  # fmt: skip
                hand_over(("done", None, None))
            except _Stopped:
                pass
            except BaseException as err:  # re-raised in the caller's thread
                try:
                    hand_over(("error", err, None))
                except _Stopped:
                    pass

        e0 = objective.supersampled_energy(theta(u0[free]), self.supersample)  # what it descends
        yield Iteration(0, theta(u0[free]), e0, objective.evaluations, objective.renders)
        if not len(free):  # everything held: nothing to search (SciPy refuses an empty problem)
            return
        worker = threading.Thread(target=run, daemon=True, name="lbfgs")
        worker.start()
        index = 0
        try:
            while True:
                kind, a, b = out.get()
                if kind == "done":
                    return
                if kind == "error":
                    raise a
                index += 1
                yield Iteration(index, a, b, objective.evaluations, objective.renders)
        finally:
            stop.set()  # the worker stops at its next evaluation, callback or hand-over
            worker.join()
