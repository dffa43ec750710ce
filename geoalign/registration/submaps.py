"""Accumulate LiDAR spins into submaps in the local frame.

A vehicle-to-map unary factor registers the spins of the next τ seconds, placed with the
self-consistent graph's poses, against the DSM. Spins are motion-compensated to their timestamps
(docs/data-format.md), so each spin is moved rigidly by the vehicle pose at its timestamp.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import small_gicp

from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses
from geoalign.io.spins import SpinReader

# Pose times are float64 seconds near 1.78e9: allow one microsecond of rounding at the ends.
_TIME_TOLERANCE_S = 1e-6


def poses_at(t_query: np.ndarray, t: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Poses (K,4,4) at ``t_query`` interpolated from samples (t, T); error outside their span."""
    tq = np.atleast_1d(np.asarray(t_query, dtype=np.float64))
    t = np.asarray(t, dtype=np.float64)
    if len(t) == 0:
        raise GeoalignError("no poses to interpolate")
    if len(tq) and (tq.min() < t[0] - _TIME_TOLERANCE_S or tq.max() > t[-1] + _TIME_TOLERANCE_S):
        raise GeoalignError(
            f"times [{tq.min():.3f}, {tq.max():.3f}] lie outside the poses' span [{t[0]:.3f}, {t[-1]:.3f}]"
        )
    if len(t) == 1:
        return np.repeat(np.asarray(T, dtype=np.float64)[:1], len(tq), axis=0)
    return interpolate_poses(tq, t, np.asarray(T, dtype=np.float64))


def accumulate_spins(
    reader: SpinReader,
    spin_indices: Sequence[int] | np.ndarray,
    T_local_vehicle_at_spin: np.ndarray,
    T_vehicle_lidar: np.ndarray,
    voxel: float | None,
    min_range: float = 2.0,
    max_range: float = 80.0,
) -> np.ndarray:
    """Points (N,3) float64 in the local frame from spins ``spin_indices`` at the given poses.

    Returns closer than ``min_range`` (the vehicle's own body, seen from the roof) or farther than
    ``max_range`` (sparse, noisy far returns) from the sensor are dropped; ``voxel`` (m) averages
    the points per voxel, None keeps them all.
    """
    idx = np.asarray(spin_indices, dtype=np.int64).ravel()
    T_lv = np.asarray(T_local_vehicle_at_spin, dtype=np.float64)
    if T_lv.shape != (len(idx), 4, 4):
        raise GeoalignError(f"need one pose (4,4) per spin: {len(idx)} spins, poses of shape {T_lv.shape}")
    if not 0 <= min_range < max_range:
        raise GeoalignError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
    T_local_lidar = T_lv @ np.asarray(T_vehicle_lidar, dtype=np.float64)
    chunks = [_spin_in_local(reader, int(k), T, min_range, max_range) for k, T in zip(idx, T_local_lidar)]
    points = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    if voxel is not None and len(points):
        points = voxel_downsample(points, voxel)
    return points


def _spin_in_local(reader: SpinReader, k: int, T_local_lidar: np.ndarray, rmin: float, rmax: float) -> np.ndarray:
    xyz = reader[k].xyz.astype(np.float64)
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    xyz = xyz[(r2 >= rmin * rmin) & (r2 <= rmax * rmax)]
    return xyz @ T_local_lidar[:3, :3].T + T_local_lidar[:3, 3]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point per voxel of size ``voxel`` (small_gicp, single-threaded: deterministic)."""
    if not voxel > 0:
        raise GeoalignError(f"voxel size must be positive, got {voxel}")
    # small_gicp keys voxels on 21 bits per axis: shift to the centroid so large local
    # coordinates stay in range, and shift back after.
    shift = np.floor(points.mean(axis=0))
    cloud = small_gicp.voxelgrid_sampling(points - shift, voxel, 1)
    return np.asarray(cloud.points())[:, :3] + shift


def submap_at_time(
    reader: SpinReader,
    t_pose: np.ndarray,
    T_local_vehicle: np.ndarray,
    T_vehicle_lidar: np.ndarray,
    t0: float,
    t1: float,
    voxel: float | None,
    min_range: float = 2.0,
    max_range: float = 80.0,
) -> np.ndarray:
    """The submap (N,3, local frame) of the spins stamped in [t0, t1], at interpolated poses."""
    ts = reader.timestamps
    idx = np.flatnonzero((ts >= t0) & (ts <= t1))
    if len(idx) == 0:
        raise GeoalignError(f"no spins in [{t0:.3f}, {t1:.3f}]")
    T = poses_at(ts[idx], t_pose, T_local_vehicle)
    return accumulate_spins(reader, idx, T, T_vehicle_lidar, voxel, min_range, max_range)
