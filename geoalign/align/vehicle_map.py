"""The vehicle LiDAR map: every run's spins placed with the self-consistent poses, one cloud.

Map-to-vehicle registers the DSM to this map, so the map must hold only what stands still. Spins
are taken every ``spin_stride``-th and grouped into chunks of ``chunk_spins``; a voxel survives
only if points of at least ``min_chunks`` different chunks fell into it. A passing car or a
pedestrian occupies a voxel for a fraction of a second (one chunk); a wall is hit from many
places along the street (many chunks). Isolated noise returns are removed the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.store import DatasetStore
from geoalign.progress import NullProgress, Progress
from geoalign.registration.submaps import accumulate_spins, poses_at


@dataclass(frozen=True)
class VehicleMapConfig:
    voxel_m: float = 0.5  # the DSM's pixel: finer adds points, not accuracy
    spin_stride: int = 3  # every 3rd spin (0.3 s; ~3 m at city speed: still 20x overlap at 60 m)
    chunk_spins: int = 5  # strided spins per chunk (~1.5 s of driving)
    min_chunks: int = 3  # a voxel needs points from this many chunks (static, not noise)
    min_range_m: float = 2.0
    max_range_m: float = 60.0

    def __post_init__(self) -> None:
        if not (self.voxel_m > 0 and self.spin_stride >= 1 and self.chunk_spins >= 1 and self.min_chunks >= 1):
            raise GeoalignError(f"invalid VehicleMapConfig: {self}")


class _VoxelCounter:
    """Per voxel: the sum of its points, their count and the number of chunks that hit it.

    Chunks are buffered and folded every ``fold_every``: memory follows the map, not the spins.
    """

    def __init__(self, voxel: float, fold_every: int = 16) -> None:
        self.voxel, self.fold_every = voxel, fold_every
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def add_chunk(self, points: np.ndarray) -> None:
        if len(points) == 0:
            return
        keys, inverse, count = np.unique(_voxel_keys(points, self.voxel), return_inverse=True, return_counts=True)
        sums = np.zeros((len(keys), 3))
        np.add.at(sums, inverse, points)
        self.parts.append((keys, sums, count, np.ones(len(keys), dtype=np.int64)))
        if len(self.parts) >= self.fold_every:
            self.parts = [self._folded()]

    def _folded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self.parts:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
        keys, sums, counts, chunks = (np.concatenate(c) for c in zip(*self.parts))
        uniq, inverse = np.unique(keys, return_inverse=True)
        total = np.column_stack([np.bincount(inverse, weights=sums[:, i], minlength=len(uniq)) for i in range(3)])
        n = np.bincount(inverse, weights=counts, minlength=len(uniq)).astype(np.int64)
        c = np.bincount(inverse, weights=chunks, minlength=len(uniq)).astype(np.int64)
        return uniq, total, n, c

    def static_points(self, min_chunks: int) -> np.ndarray:
        """Mean point (N,3) of every voxel hit by at least ``min_chunks`` chunks."""
        _, sums, counts, chunks = self._folded()
        keep = chunks >= min_chunks
        return sums[keep] / counts[keep, None]


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per voxel: 21 bits per axis, offset so local coordinates within ±500 km fit."""
    v = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    if np.any(v < 0) or np.any(v >= (1 << 21)):
        raise GeoalignError(f"points lie too far from the local origin for {voxel} m voxel keys")
    return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]


def build_vehicle_map(
    store: DatasetStore,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    cfg: VehicleMapConfig,
    progress: Progress | None = None,
) -> np.ndarray:
    """Static points (N,3) in the local frame from every run in ``poses`` ({run: (t, T)}).

    Spins outside a run's pose span are skipped. Raises when no point survives.
    """
    progress = progress or NullProgress()
    counter = _VoxelCounter(cfg.voxel_m)
    plan = {run: _spins_in_span(store, run, t)[:: cfg.spin_stride] for run, (t, _) in poses.items()}
    with progress.stage("vehicle map", sum(len(idx) for idx in plan.values())) as stage:
        for run, idx in plan.items():
            t, T = poses[run]
            reader = store.spins(run)
            for start in range(0, len(idx), cfg.chunk_spins):
                chunk = idx[start : start + cfg.chunk_spins]
                T_spins = poses_at(reader.timestamps[chunk], t, T)
                counter.add_chunk(
                    accumulate_spins(
                        reader,
                        chunk,
                        T_spins,
                        store.meta.T_vehicle_lidar,
                        voxel=None,
                        min_range=cfg.min_range_m,
                        max_range=cfg.max_range_m,
                    )
                )
                stage.advance(len(chunk))
    points = counter.static_points(cfg.min_chunks)
    if len(points) == 0:
        raise GeoalignError(
            "the vehicle map is empty: no LiDAR point was seen by "
            f"{cfg.min_chunks} chunks of spins (runs: {', '.join(poses) or 'none'})"
        )
    return points


def _spins_in_span(store: DatasetStore, run: str, t: np.ndarray) -> np.ndarray:
    ts = store.spins(run).timestamps
    if len(t) == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero((ts >= t[0]) & (ts <= t[-1]))
