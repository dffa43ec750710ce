"""One tracker input: a 0.5 s window of spins with the odometry at each spin, and a replay of a
stored run as such windows (what a ROS node would assemble from its topics)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses
from geoalign.io.store import DatasetStore
from geoalign.localize.config import LocalizerConfig
from geoalign.localize.raster import AerialMaps, grid_offsets


@dataclass(frozen=True)
class TrackWindow:
    """Spins (oldest first) with ``T_odom_vehicle`` at each spin's time; the window's time and
    pose are those of its last spin. ``z``: the vehicle's height in the local map frame when the
    caller knows it (else the tracker reads the ground from the DSM)."""

    t: float
    spins: list[tuple[np.ndarray, np.ndarray]]  # (xyz in the LiDAR frame (M,3), intensity (M,))
    odometry: np.ndarray  # (K,4,4)
    z: float | None = None
    spin: int = -1  # the last spin's index in its run, when replayed from a store

    def __post_init__(self) -> None:
        if not self.spins or self.odometry.shape != (len(self.spins), 4, 4):
            raise GeoalignError(
                f"a window needs spins and one odometry pose per spin, got {len(self.spins)} and {self.odometry.shape}"
            )


def window_spins(t_spins: np.ndarray, k: int, cfg: LocalizerConfig) -> np.ndarray:
    """Spin indices k-(spins-1)..k inside the last ``window_s`` seconds (as the training samples)."""
    j = np.arange(max(k - cfg.spins + 1, 0), k + 1)
    return j[t_spins[j] > t_spins[k] - cfg.window_s - 1e-6]


def replay_windows(
    store: DatasetStore, run: str, cfg: LocalizerConfig, *, first_spin: int | None = None, last_spin: int | None = None
) -> Iterator[TrackWindow]:
    """Consecutive, non-overlapping windows of ``run`` (every ``cfg.spins`` spins), with the run's
    own odometry interpolated at the spin times."""
    if run not in store.run_names:
        raise GeoalignError(f"unknown run {run!r}; the store has {', '.join(store.run_names)}")
    reader = store.spins(run)
    odo = store.read_odometry(run)
    t_spins = reader.timestamps
    start = cfg.spins - 1 if first_spin is None else max(int(first_spin), cfg.spins - 1)
    stop = len(t_spins) - 1 if last_spin is None else min(int(last_spin), len(t_spins) - 1)
    covered = (t_spins >= odo.t[0]) & (t_spins <= odo.t[-1])
    for k in range(start, stop + 1, cfg.spins):
        idx = window_spins(t_spins, k, cfg)
        if not covered[idx].all():
            continue
        spins = []
        for j in idx:
            s = reader[int(j)]
            spins.append((s.xyz, s.intensity))
        T = interpolate_poses(t_spins[idx], odo.t, odo.T_odom_vehicle)
        yield TrackWindow(float(t_spins[k]), spins, T, spin=k)


def ground_height(
    maps: AerialMaps, online: np.ndarray, pose: np.ndarray, cfg: LocalizerConfig, flat_m: float = 0.3
) -> float:
    """The vehicle's height in the local map frame, from the ground it sees: over the online
    raster's flat ground cells (max and min height within ``flat_m`` of the vehicle's ground),
    the median of the DSM height there minus the cell's own height. Hundreds of road cells make
    it robust to a wrong cell or two (trees over the road, a car); NaN with no ground in view."""
    from scipy.ndimage import map_coordinates

    zmax, zmin, occupied = online[0], online[1], online[3] > 0
    ground = occupied & (np.abs(zmax) < flat_m) & (np.abs(zmin) < flat_m)
    if ground.sum() < 10:
        return float("nan")
    off = grid_offsets(cfg.raster_px, cfg.grid_m)
    r, c = np.nonzero(ground)
    px, py = off[r], off[c]
    cos, sin = np.cos(pose[2]), np.sin(pose[2])
    x = pose[0] + cos * px - sin * py + maps.origin[0]
    y = pose[1] + sin * px + cos * py + maps.origin[1]
    row, col = maps.dsm.xy_to_rowcol(x, y)
    h, w = maps.dsm.shape
    inside = (row >= 0) & (row <= h - 1) & (col >= 0) & (col <= w - 1)
    if inside.sum() < 10:
        return float("nan")
    dsm = map_coordinates(maps.dsm.data[0], np.stack([row[inside], col[inside]]), order=1, prefilter=False)
    diff = dsm - zmin[r[inside], c[inside]]
    diff = diff[np.isfinite(diff)]
    if len(diff) < 10:
        return float("nan")
    return float(np.median(diff)) - maps.origin[2]
