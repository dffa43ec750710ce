"""Real data into a dataset store: aerial products (LAS/LAZ tiles, GeoTIFF DSMs, orthophotos) and
drive logs (KITTI raw, Argoverse 2, ROS bags, tables + spin files), one adapter per format behind
one interface (``drive.DriveLog``). See docs/import.md."""

from __future__ import annotations

import os
from typing import Any

from geoalign.errors import GeoalignError
from geoalign.ingest.drive import DriveLog

# format -> (module, reader, the options it takes)
DRIVE_FORMATS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "kitti": ("geoalign.ingest.kitti", "read_kitti", ("drive",)),
    "av2": ("geoalign.ingest.av2", "read_av2", ()),
    "rosbag": ("geoalign.ingest.rosbag", "read_rosbag", ("lidar_topic", "gnss_topic", "odometry_topic")),
    "table": ("geoalign.ingest.table", "read_table_drive", ()),
}


def read_drive(fmt: str, path: str | os.PathLike, **options: Any) -> DriveLog:
    """The log at ``path`` read by the adapter of ``fmt``; options it does not take are an error."""
    import importlib

    if fmt not in DRIVE_FORMATS:
        raise GeoalignError(f"unknown drive format {fmt!r}; choose one of {', '.join(DRIVE_FORMATS)}")
    if not os.path.exists(path):
        raise GeoalignError(f"drive log not found: {path}")
    module, reader, takes = DRIVE_FORMATS[fmt]
    given = {k: v for k, v in options.items() if v is not None}
    extra = sorted(set(given) - set(takes))
    if extra:
        names = ", ".join("--" + k.replace("_", "-") for k in extra)
        raise GeoalignError(f"{names} do(es) not apply to --format {fmt}")
    return getattr(importlib.import_module(module), reader)(path, **given)
