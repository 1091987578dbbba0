"""Energies of many θ at once in worker processes: the perturbations of a numerical gradient.

Each worker holds its own copy of the problem (grammar, camera, likelihoods) and its own OSMesa
context, so derivation (pure Python) and rendering both run side by side. Workers are spawned,
not forked: a forked GL context is not safe to use.
"""

from __future__ import annotations

import signal
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

_BASE = None  # the worker's Objective
_SCALED: dict = {}


def _init(state: tuple) -> None:
    global _BASE
    # Ctrl-C reaches the whole process group: it is the parent's to act on (stop the fit and
    # write it); a worker that took it would break the pool under that fit
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cls, spec = state
    _BASE = cls.rebuild(spec)


def _energy(job: tuple[float, np.ndarray]) -> tuple[float, int]:
    factor, theta = job
    if factor != 1.0 and factor not in _SCALED:
        _SCALED[factor] = _BASE.scaled(factor)
    obj = _BASE if factor == 1.0 else _SCALED[factor]
    r0 = obj.renders
    e = obj.energy(theta)
    return e, obj.renders - r0


class EvaluatorPool:
    """``workers`` processes evaluating one problem's energy; see :meth:`Objective.energies`."""

    def __init__(self, objective, workers: int = 2) -> None:
        state = (type(objective), objective.spec())  # an Objective or a JointObjective
        self.workers = workers
        # the workers hold ``objective`` as it is: a request at factor f of the original problem
        # is f / this factor of theirs (built from a scaled objective, it is not scaled twice)
        self.factor = objective.factor
        self._pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init,
                                         initargs=(state,))  # fmt: skip
        # start every worker now (imports, GL context) rather than inside the first gradient
        list(self._pool.map(_energy, [(1.0, objective.params.values)] * workers))

    def energies(self, factor: float, thetas: list[np.ndarray]) -> list[tuple[float, int]]:
        """(E, renders) per θ at ``factor`` × the resolution of the original problem."""
        rel = factor / self.factor
        return list(self._pool.map(_energy, [(rel, np.asarray(t, float)) for t in thetas]))

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)

    def __enter__(self) -> EvaluatorPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
