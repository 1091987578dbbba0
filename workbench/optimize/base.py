"""What every searcher yields and the protocol it meets (kept apart from the package's
``__init__`` so the searchers import it without importing the package that imports them)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..objective import Objective


@dataclass(frozen=True)
class Iteration:
    """State after one iteration: θ (parameter vector), E (mean cost per pixel), counters."""

    index: int
    theta: np.ndarray
    energy: float
    evaluations: int
    renders: int


class Optimizer(Protocol):
    name: str

    def iterate(self, objective: Objective, theta0: np.ndarray) -> Iterator[Iteration]:
        """Yield iterations until converged; the first is θ0 itself (index 0)."""
        ...
