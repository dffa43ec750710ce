"""Shared figure plumbing: every PNG the project writes goes through ``save_png`` (atomic)."""

from __future__ import annotations

from pathlib import Path

from geoalign.io.atomic import atomic_write


def save_png(fig, path: Path, dpi: int = 90) -> Path:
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
