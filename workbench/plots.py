"""energy.png: energy per iteration, with overlay snapshots of numbered points on the curve (paper fig. 5g)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import printable, write_bytes_atomic
from .overlay import overlay


def energy_plot(scene, objective, history, path: Path, snapshots: int = 4, supersample: int = 1) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    its = np.array([h.index for h in history])
    es = np.array([h.energy for h in history]) * objective.npix
    picks = sorted(set(np.linspace(0, len(history) - 1, min(snapshots, len(history))).astype(int)))
    # the snapshots in a row of their own above the curve, numbered where they sit on it: drawn
    # on the plot they hid its axis labels and whatever the curve did under them
    fig = plt.figure(figsize=(8, 5.4), dpi=100)
    grid = fig.add_gridspec(2, max(len(picks), 1), height_ratios=(1.0, 1.7))
    ax = fig.add_subplot(grid[1, :])
    # a search that ended on a point it turned down repeats its answer last, under that
    # iteration's number (fit()): a star, not a line back along the curve
    answer = len(its) > 1 and its[-1] <= its[-2]
    curve = slice(0, len(its) - 1) if answer else slice(None)
    ax.plot(its[curve], es[curve], "-o", ms=2.5, lw=1.2, color="#1f77b4")
    if answer:
        ax.plot(its[-1:], es[-1:], "*", ms=11, color="#2ca02c", label="the answer")
        ax.legend(loc="upper right", fontsize=8)
    if es.size and es.min() > 0 and es.max() > 4 * es.min():  # a fall over decades reads on a log scale
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("energy  E(θg) = Σ −log p" if supersample == 1 else
                  f"area-weighted E at {supersample} × {supersample} (what the search descended)")  # fmt: skip
    ax.grid(alpha=0.3)
    fig.suptitle(f"{printable(Path(scene.path).parent.name)}: {int(its.max()) if its.size else 0} iterations")
    for n, k in enumerate(picks, 1):
        h = history[k]
        ax.plot(its[k], es[k], "o", ms=7, mfc="none", mec="#d62728", mew=1.5)
        ax.annotate(str(n), (its[k], es[k]), xytext=(5, 5), textcoords="offset points", color="#d62728")
        thumb = fig.add_subplot(grid[0, n - 1])
        thumb.imshow(overlay(scene.image, objective.label_map(h.theta), scene.labels))
        what = "the answer, iteration" if answer and k == len(its) - 1 else "iteration"
        thumb.set_title(f"{n}: {what} {its[k]}, E {es[k]:,.0f}", fontsize=8)
        thumb.set_axis_off()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())
