"""Trajectory export in the TUM and KITTI text formats (both read by evo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.geometry import quat_of
from geoalign.io.atomic import atomic_write_text
from geoalign.types import TrajectorySet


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


def write_trajectories(folder: Path, trajectories: TrajectorySet) -> None:
    """``tum/<run>.txt``, ``kitti/<run>.txt`` and ``kitti/<run>_times.txt`` of every run."""
    (Path(folder) / "tum").mkdir(parents=True, exist_ok=True)
    (Path(folder) / "kitti").mkdir(parents=True, exist_ok=True)
    for tr in trajectories:
        atomic_write_text(Path(folder) / "tum" / f"{tr.run}.txt", tum_text(tr.t, tr.T))
        atomic_write_text(Path(folder) / "kitti" / f"{tr.run}.txt", kitti_text(tr.T))
        atomic_write_text(Path(folder) / "kitti" / f"{tr.run}_times.txt", "".join(f"{x:.6f}\n" for x in tr.t))
