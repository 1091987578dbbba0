"""energy.png: energy per iteration with small overlay snapshots along the curve (paper fig. 5g)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import printable, write_bytes_atomic
from .overlay import overlay


def energy_plot(scene, objective, history, path: Path, snapshots: int = 4) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.offsetbox import AnnotationBbox, OffsetImage

    its = np.array([h.index for h in history])
    es = np.array([h.energy for h in history]) * objective.npix
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=100)
    ax.plot(its, es, "-o", ms=2.5, lw=1.2, color="#1f77b4")
    ax.set_xlabel("iteration")
    ax.set_ylabel("energy  E(θg) = Σ −log p")
    ax.set_title(f"{printable(Path(scene.path).parent.name)}: {len(history) - 1} iterations")
    ax.grid(alpha=0.3)
    if len(history) > 1:
        ax.set_ylim(es.min() - 0.05 * np.ptp(es), es.max() + 0.45 * max(np.ptp(es), 1e-9))
    picks = sorted(set(np.linspace(0, len(history) - 1, min(snapshots, len(history))).astype(int)))
    zoom = 110 / max(scene.camera.width, 1)
    for k in picks:
        h = history[k]
        img = overlay(scene.image, objective.label_map(h.theta), scene.labels)
        box = AnnotationBbox(OffsetImage(img, zoom=zoom), (its[k], es[k]), xybox=(0, 45),
                             boxcoords="offset points", pad=0.2, arrowprops={"arrowstyle": "-"})  # fmt: skip
        ax.add_artist(box)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())
