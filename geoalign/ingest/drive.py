"""The one interface every drive-log adapter fills: ``DriveLog``. An adapter (kitti.py, av2.py,
rosbag.py, table.py) reads its format into one, and ``write_drive`` (drive_store.py) adds it to a
dataset store as a run. Adapters convert nothing to the map frame: GNSS stays WGS84, spins stay in
the LiDAR frame; the store's CRS is applied once, on write.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.meta import LidarInfo


@dataclass(frozen=True)
class GnssFixes:
    """Receiver fixes: WGS84 latitude/longitude (degrees) and ellipsoidal height (m), with the
    receiver's reported 1-sigma (east, north, up; m). Fixes without a solution are left out."""

    t: np.ndarray  # (N,) float64 s, strictly increasing
    lat_deg: np.ndarray  # (N,)
    lon_deg: np.ndarray  # (N,)
    height_m: np.ndarray  # (N,) above the WGS84 ellipsoid
    sigma: np.ndarray  # (N,3)

    def __post_init__(self) -> None:
        n = len(self.t)
        shapes = [np.shape(a) for a in (self.lat_deg, self.lon_deg, self.height_m)]
        if any(s != (n,) for s in shapes) or np.shape(self.sigma) != (n, 3):
            raise GeoalignError(
                f"GNSS fixes need t, lat, lon, height (N,) and sigma (N,3); got {n}, {shapes}, {np.shape(self.sigma)}"
            )
        values = np.column_stack([self.t, self.lat_deg, self.lon_deg, self.height_m, self.sigma])
        if n and not np.isfinite(values).all():
            raise GeoalignError("GNSS fixes contain NaN/inf values (drop fixes without a solution)")
        if n and (np.abs(self.lat_deg).max() > 90 or np.abs(self.lon_deg).max() > 180):
            raise GeoalignError("GNSS fixes: latitude/longitude out of range (expected WGS84 degrees)")
        if n and not (np.asarray(self.sigma) > 0).all():
            raise GeoalignError("GNSS fixes: sigma must be positive")
        if n > 1 and np.any(np.diff(self.t) <= 0):
            raise GeoalignError("GNSS fixes: timestamps must be strictly increasing")


@dataclass(frozen=True)
class Odometry:
    """Integrated odometry ``T_odom_vehicle`` (N,4,4) at times ``t`` (N,)."""

    t: np.ndarray
    T_odom_vehicle: np.ndarray
    source: str  # where it came from, e.g. "oxts velocities", "nav_msgs/Odometry", "lidar odometry"

    def __post_init__(self) -> None:
        n = len(self.t)
        if np.shape(self.T_odom_vehicle) != (n, 4, 4):
            raise GeoalignError(f"odometry needs t (N,) and T (N,4,4), got {n} and {np.shape(self.T_odom_vehicle)}")
        if n < 2 or np.any(np.diff(self.t) <= 0):
            raise GeoalignError("odometry needs at least 2 poses with strictly increasing times")


@dataclass(frozen=True)
class LidarSweep:
    """One LiDAR revolution in the LiDAR frame, de-skewed to its timestamp ``t``: every point is
    where it was at ``t`` (for logs that deliver raw spins, the adapter compensates the motion)."""

    t: float
    xyz: np.ndarray  # (M,3) float32/64, metres
    intensity: np.ndarray | None = None  # (M,) 0-255
    ring: np.ndarray | None = None  # (M,) laser channel 0-255


class SweepSource(Protocol):
    """The spins of a log, in time order, read lazily (a drive holds GBs of points)."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[LidarSweep]: ...


@dataclass
class ListSweeps:
    """Sweeps held in memory (tests, small logs)."""

    sweeps: list[LidarSweep]

    def __len__(self) -> int:
        return len(self.sweeps)

    def __iter__(self) -> Iterator[LidarSweep]:
        return iter(self.sweeps)


@dataclass(frozen=True)
class DriveLog:
    """One drive as an adapter read it. ``odometry`` may be None: the importer then computes LiDAR
    odometry from the spins (lidar_odometry.py)."""

    name: str  # a default run name (the importer's --run overrides it)
    gnss: GnssFixes
    odometry: Odometry | None
    sweeps: SweepSource
    T_vehicle_lidar: np.ndarray  # (4,4) the LiDAR extrinsic
    lidar: LidarInfo
    provenance: dict[str, Any] = field(default_factory=dict)  # format, source path, notes

    def __post_init__(self) -> None:
        T = np.asarray(self.T_vehicle_lidar, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise GeoalignError(f"{self.name}: T_vehicle_lidar must be a finite 4x4 matrix")
        if len(self.gnss.t) < 2:
            raise GeoalignError(f"{self.name}: the log has {len(self.gnss.t)} GNSS fix(es) with a solution; need >= 2")
        if len(self.sweeps) == 0:
            raise GeoalignError(f"{self.name}: the log has no LiDAR spins")
