"""Shared figure plumbing: every PNG the project writes goes through ``save_png`` (atomic)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geoalign.io.atomic import atomic_write


def save_png(fig, path: str | os.PathLike, dpi: int = 90) -> Path:
    """Write ``fig`` to ``path`` atomically (parents created) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (imported late: matplotlib is slow to load)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


ARROW_SCALE = 0.02  # correction arrows drawn x50


def correction_arrows(ax, xy: np.ndarray, d: np.ndarray):
    """Horizontal corrections ``d`` (N,2) drawn at ``xy`` (N,2), x50, coloured by length."""
    return ax.quiver(
        xy[:, 0],
        xy[:, 1],
        d[:, 0],
        d[:, 1],
        np.linalg.norm(d, axis=1),
        angles="xy",
        scale_units="xy",
        scale=ARROW_SCALE,
        cmap="viridis",
        width=0.003,
    )
