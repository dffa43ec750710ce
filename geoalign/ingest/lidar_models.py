"""Spinning LiDARs by name, for logs that do not describe their sensor (ROS bags, tables):
``--lidar-model``. Elevations are the channels' nominal angles from the makers' data sheets."""

from __future__ import annotations

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.meta import LidarInfo


def _even(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.round(np.linspace(hi, lo, n), 3))


LIDAR_MODELS: dict[str, LidarInfo] = {
    "VLP-16": LidarInfo("Velodyne VLP-16", 16, _even(-15.0, 15.0, 16), 10.0, 0.2, 100.0, 0.03),
    "VLP-32C": LidarInfo("Velodyne VLP-32C", 32, _even(-25.0, 15.0, 32), 10.0, 0.2, 200.0, 0.03),
    "HDL-64E": LidarInfo("Velodyne HDL-64E", 64, _even(-24.8, 2.0, 64), 10.0, 0.09, 120.0, 0.02),
    "OS1-64": LidarInfo("Ouster OS1-64", 64, _even(-22.5, 22.5, 64), 10.0, 0.35, 120.0, 0.03),
    "Pandar40P": LidarInfo("Hesai Pandar40P", 40, _even(-25.0, 15.0, 40), 10.0, 0.2, 200.0, 0.02),
}


def lidar_model(name: str) -> LidarInfo:
    """The LiDAR called ``name`` (one of ``LIDAR_MODELS``)."""
    if name not in LIDAR_MODELS:
        raise GeoalignError(f"unknown LiDAR model {name!r}; choose one of {', '.join(LIDAR_MODELS)}")
    return LIDAR_MODELS[name]
