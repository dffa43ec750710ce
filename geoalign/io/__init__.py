"""File formats and the dataset store: GeoTIFF, LAS/LAZ, PLY, Parquet, packed LiDAR spins.

Every writer here is atomic (temp file + rename) and byte-deterministic for identical inputs;
every reader raises ``GeoalignError`` with the file name and the reason.
"""

from geoalign.io.atomic import atomic_dir, atomic_write, atomic_write_bytes, atomic_write_text, check_writable
from geoalign.io.pointcloud import read_laz, read_ply, read_ply_xyz, write_laz
from geoalign.io.raster import Raster, crs_string, read_raster, same_crs, write_raster
from geoalign.io.spins import SPIN_POINT_DTYPE, Spin, SpinReader, SpinWriter
from geoalign.io.store import (
    SCHEMA_VERSION,
    DatasetMeta,
    DatasetStore,
    GnssSeries,
    LidarInfo,
    OdometrySeries,
    RunInfo,
    Split,
    StoreWriter,
    points_in_polygon,
)
from geoalign.io.tables import (
    columns_to_poses,
    poses_to_columns,
    read_poses,
    read_table,
    read_table_metadata,
    write_poses,
    write_table,
)

__all__ = [
    "SCHEMA_VERSION",
    "SPIN_POINT_DTYPE",
    "DatasetMeta",
    "DatasetStore",
    "GnssSeries",
    "LidarInfo",
    "OdometrySeries",
    "Raster",
    "RunInfo",
    "Spin",
    "SpinReader",
    "SpinWriter",
    "Split",
    "StoreWriter",
    "atomic_dir",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_writable",
    "columns_to_poses",
    "crs_string",
    "points_in_polygon",
    "poses_to_columns",
    "read_laz",
    "read_ply",
    "read_ply_xyz",
    "read_poses",
    "read_raster",
    "read_table",
    "read_table_metadata",
    "same_crs",
    "write_laz",
    "write_poses",
    "write_raster",
    "write_table",
]
