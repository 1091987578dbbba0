"""The optimizer box: search θg to lower E. Every searcher yields one :class:`Iteration` at a
time, so a caller can step it, run it in a worker, draw it live, or stop it between iterations.
"""

from __future__ import annotations

from .base import Iteration, Optimizer


def make_optimizer(method: str, **settings) -> Optimizer:
    """An optimizer by name: ``gd`` (the paper's gradient descent), ``cmaes`` (global CMA-ES,
    coarse to fine, then a local pattern search), ``robust`` (the default: ``cmaes`` with
    restarts) or ``lbfgs`` (quasi-Newton on the exact gradient, local)."""
    from .cmaes import CoarseToFineCMA
    from .gd import GradientDescent
    from .lbfgs import LBFGS

    methods = {"gd": GradientDescent, "cmaes": CoarseToFineCMA, "lbfgs": LBFGS,
               "robust": lambda **kw: CoarseToFineCMA(**{"restarts": 1, **kw})}  # fmt: skip
    if method not in methods:
        raise ValueError(f"unknown method {method!r}: choose from {', '.join(methods)}")
    opt = methods[method](**settings)
    opt.name = method
    return opt


METHODS = ("robust", "cmaes", "gd", "lbfgs")
DEFAULT_METHOD = "robust"  # `workbench fit`'s, the API's and the page's: it fits every synthetic scene
__all__ = ["DEFAULT_METHOD", "METHODS", "Iteration", "Optimizer", "make_optimizer"]
