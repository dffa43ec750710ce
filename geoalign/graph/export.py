"""Trajectory export in the TUM and KITTI text formats (both read by evo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.geometry import quat_of
from geoalign.io.atomic import atomic_write_text


def tum_text(t: np.ndarray, T: np.ndarray) -> str:
    """'timestamp tx ty tz qx qy qz qw' per line."""
    q = quat_of(T)
    rows = np.column_stack([t, T[:, :3, 3], q])
    return "".join(
        f"{r[0]:.6f} " + " ".join(f"{v:.6f}" for v in r[1:4]) + " " + " ".join(f"{v:.9f}" for v in r[4:]) + "\n"
        for r in rows
    )


def kitti_text(T: np.ndarray) -> str:
    """The 3x4 upper part of each pose, row-major, 12 numbers per line."""
    return "".join(" ".join(f"{v:.9e}" for v in P[:3, :4].ravel()) + "\n" for P in T)


def write_trajectories(folder: Path, runs: list[str], t: list[np.ndarray], T: list[np.ndarray]) -> None:
    (Path(folder) / "tum").mkdir(parents=True, exist_ok=True)
    (Path(folder) / "kitti").mkdir(parents=True, exist_ok=True)
    for name, ti, Ti in zip(runs, t, T):
        atomic_write_text(Path(folder) / "tum" / f"{name}.txt", tum_text(ti, Ti))
        atomic_write_text(Path(folder) / "kitti" / f"{name}.txt", kitti_text(Ti))
        atomic_write_text(Path(folder) / "kitti" / f"{name}_times.txt", "".join(f"{x:.6f}\n" for x in ti))
