"""LiDAR odometry for drive logs that bring no odometry of their own (some ROS bags, tables).

Why kiss-icp: it is a maintained, published LiDAR odometry (Vizzo et al., RA-L 2023) that works
on any spinning LiDAR without per-sensor tuning: its correspondence threshold adapts to the
observed motion and it de-skews with a constant-velocity model. small_gicp, which the pipeline
uses for registration elsewhere, is a registration library only; an odometry around it would need
a hand-written local map, motion prediction and outlier handling, which kiss-icp already has.

Frames: kiss-icp tracks ``T_odom_lidar`` (the LiDAR frame at the first spin is its origin). The
vehicle's odometry is the conjugate ``T_odom_vehicle = T_vehicle_lidar · T_odom_lidar ·
T_vehicle_lidar⁻¹``, so its odom frame is the vehicle frame at the first spin (docs/frames.md).

Sweeps reach this module de-skewed to their timestamps (the ``LidarSweep`` contract), so kiss-icp's
own de-skew is off. One pre-filter is added: flat ground seen by a spinning LiDAR is a set of
rings whose pattern moves with the sensor, so point-to-point ICP (kiss-icp) on it is pulled towards
"no motion". On the simulator's flat roads (tiny preset, 1 deg azimuth), 60-spin windows were off
by up to 50 % of their distance with the ground kept and by 1-7 % with it dropped (thinning it to
1 point in 8 was no better). Points below ``GROUND_HEIGHT_M`` in the vehicle frame are therefore
left out; walls, poles and kerbs still hold height, roll and pitch (where too few points are left,
as in an open field, the ground is kept).

Speed: ~13 ms a spin of 13 k points on two CPU cores (kiss-icp's own threads).
"""

from __future__ import annotations

from collections.abc import Iterable, Sized
from typing import Any

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.ingest.drive import LidarSweep, Odometry
from geoalign.progress import NullProgress, Progress

SOURCE = "lidar odometry (kiss-icp)"
MAX_RANGE_M = 100.0  # kiss-icp's default; its voxel size follows as max_range / 100 = 1 m
MIN_RANGE_M = 1.0  # returns from the vehicle's own body and the sensor's housing
GROUND_HEIGHT_M = 0.3  # vehicle frame: z = 0 is the road below the vehicle
MIN_POINTS = 100  # fewer and ICP has nothing to hold on to: the motion prediction stands in


def default_config(*, max_range_m: float = MAX_RANGE_M, min_range_m: float = MIN_RANGE_M) -> Any:
    """The kiss-icp configuration used by ``lidar_odometry`` unless another is given."""
    from kiss_icp.config import load_config

    config = load_config(None)
    config.data.max_range = float(max_range_m)
    config.data.min_range = float(min_range_m)
    config.data.deskew = False  # sweeps are de-skewed already (LidarSweep)
    config.mapping.voxel_size = float(max_range_m) / 100.0  # kiss-icp's own rule
    return config


def drop_ground(xyz: np.ndarray, T_vehicle_lidar: np.ndarray) -> np.ndarray:
    """The LiDAR-frame points above the ground (vehicle z >= GROUND_HEIGHT_M); all of them when
    fewer than MIN_POINTS would be left."""
    T = np.asarray(T_vehicle_lidar, dtype=np.float64)
    above = xyz[xyz @ T[2, :3] + T[2, 3] >= GROUND_HEIGHT_M]
    return above if len(above) >= MIN_POINTS else xyz


def lidar_odometry(
    sweeps: Iterable[LidarSweep],
    T_vehicle_lidar: np.ndarray,
    *,
    progress: Progress | None = None,
    config: Any | None = None,
) -> Odometry:
    """``T_odom_vehicle`` at every sweep's time from kiss-icp on the sweeps (read one at a time).

    ``config`` is a ``kiss_icp.config.KISSConfig`` (default: ``default_config()``)."""
    from kiss_icp.kiss_icp import KissICP

    T_vl = np.asarray(T_vehicle_lidar, dtype=np.float64)
    if T_vl.shape != (4, 4) or not np.isfinite(T_vl).all():
        raise GeoalignError("lidar odometry: T_vehicle_lidar must be a finite 4x4 matrix")
    odometry = KissICP(config=config or default_config())
    total = len(sweeps) if isinstance(sweeps, Sized) else None
    times: list[float] = []
    poses: list[np.ndarray] = []
    with (progress or NullProgress()).stage("lidar odometry (kiss-icp)", total) as bar:
        for k, sweep in enumerate(sweeps):
            if times and not float(sweep.t) > times[-1]:
                raise GeoalignError(
                    f"lidar odometry: spin {k} at t={sweep.t} is not after the previous spin's {times[-1]}"
                )
            _register(odometry, sweep, T_vl)
            times.append(float(sweep.t))
            poses.append(np.array(odometry.last_pose, dtype=np.float64))
            bar.advance()
    if len(times) < 2:
        raise GeoalignError(f"lidar odometry needs at least 2 spins, got {len(times)}")
    T_lv = np.linalg.inv(T_vl)
    T_odom_vehicle = T_vl @ np.stack(poses) @ T_lv
    return Odometry(np.asarray(times), T_odom_vehicle, SOURCE)


def _register(icp: Any, sweep: LidarSweep, T_vehicle_lidar: np.ndarray) -> None:
    """One sweep into kiss-icp (``icp``: a KissICP); a sweep too sparse to register moves on the
    constant-velocity prediction."""
    xyz = np.asarray(sweep.xyz, dtype=np.float64)
    xyz = drop_ground(xyz[np.isfinite(xyz).all(axis=1)], T_vehicle_lidar)
    if len(xyz) < MIN_POINTS:
        icp.last_pose = icp.last_pose @ icp.last_delta
        return
    # kiss-icp takes per-point times for its de-skew; with de-skew off, none are needed
    icp.register_frame(np.ascontiguousarray(xyz), np.zeros(0))
