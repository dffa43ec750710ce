"""A drive as plain tables and spin files: the adapter for logs no other adapter reads.

Layout of the folder (``read_table_drive``)::

    gnss.csv | gnss.parquet        t, lat, lon, height, and sigma_e, sigma_n, sigma_u or sigma
    odometry.csv | odometry.parquet   optional: t, x, y, z, qx, qy, qz, qw (T_odom_vehicle)
    spins/                         one file per spin: .pcd .ply .las .laz .bin (spin_files.py),
                                   named by its time ('1780000000.100.pcd', or nanoseconds), or
                                   listed in spins/times.csv (columns file, t)
    rig.yaml                       optional: the sensor rig

Units: t in seconds (float64, one clock for all files); lat/lon WGS84 degrees; height above the
WGS84 ellipsoid (m); sigma the receiver's 1-sigma in metres (east, north, up; one ``sigma`` column
is used for all three). GNSS rows with an empty lat, lon or height are fixes without a solution
and are left out. Spin points are in the LiDAR frame, de-skewed to the spin's time.

``rig.yaml``::

    T_vehicle_lidar: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1]]  # default: identity
    lidar: VLP-16          # a name from lidar_models.py, or a mapping of LidarInfo fields:
    # lidar: {model: ..., channels: 16, elevations_deg: [...], rate_hz: 10, azimuth_resolution_deg: 0.2,
    #         max_range_m: 100, range_noise_m: 0.03, min_range_m: 0.5}

Without ``lidar`` the LiDAR is ``spin_files.UNKNOWN_LIDAR``; fields left out of a mapping take its
values. Without an odometry table the log's odometry is None, and ``write_drive`` computes LiDAR
odometry from the spins.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import yaml

from geoalign.errors import GeoalignError
from geoalign.ingest.drive import DriveLog, GnssFixes, Odometry
from geoalign.ingest.spin_files import UNKNOWN_LIDAR, SpinFolder
from geoalign.io.meta import LidarInfo
from geoalign.io.tables import POSE_COLUMNS, columns_to_poses, read_table

GNSS_COLUMNS = ("t", "lat", "lon", "height")
SIGMA_COLUMNS = ("sigma_e", "sigma_n", "sigma_u")
RIG_FILE = "rig.yaml"


def read_table_drive(path: str | os.PathLike, *, name: str | None = None) -> DriveLog:
    """The drive in the folder ``path`` (layout in the module docstring)."""
    folder = Path(path)
    if not folder.is_dir():
        raise GeoalignError(f"drive folder not found: {folder}")
    gnss_path = find_table(folder, "gnss", required=True)
    assert gnss_path is not None
    gnss, dropped = read_gnss_table(gnss_path)
    odo_path = find_table(folder, "odometry", required=False)
    odometry = read_odometry_table(odo_path) if odo_path is not None else None
    T_vehicle_lidar, lidar = read_rig(folder / RIG_FILE)
    sweeps = SpinFolder(folder / "spins") if (folder / "spins").is_dir() else None
    if sweeps is None:
        raise GeoalignError(f"{folder}: no spins/ folder (one spin file per LiDAR revolution)")
    provenance = {"format": "table", "source": str(folder.resolve()), "gnss_without_fix": dropped}
    return DriveLog(name or folder.name, gnss, odometry, sweeps, T_vehicle_lidar, lidar, provenance)


def find_table(folder: Path, stem: str, *, required: bool) -> Path | None:
    """``<stem>.parquet`` or ``<stem>.csv`` in ``folder`` (both: an error, it is ambiguous)."""
    found = [folder / f"{stem}{ext}" for ext in (".parquet", ".csv") if (folder / f"{stem}{ext}").is_file()]
    if len(found) > 1:
        raise GeoalignError(f"{folder}: both {stem}.parquet and {stem}.csv; keep one")
    if not found and required:
        raise GeoalignError(f"{folder}: missing {stem}.csv or {stem}.parquet")
    return found[0] if found else None


def read_columns(path: Path) -> dict[str, np.ndarray]:
    """All columns of a CSV or Parquet table as numpy arrays (empty CSV cells become NaN)."""
    if path.suffix == ".parquet":
        return read_table(path)
    try:
        table = pacsv.read_csv(path)
    except (pa.ArrowException, OSError) as exc:
        raise GeoalignError(f"{path}: not a readable CSV table ({exc})") from exc
    return {n: _as_numpy(table.column(n)) for n in table.column_names}


def _as_numpy(column: pa.ChunkedArray) -> np.ndarray:
    if pa.types.is_integer(column.type) or pa.types.is_floating(column.type) or pa.types.is_null(column.type):
        return np.asarray(column.cast(pa.float64()).fill_null(np.nan).to_numpy(), dtype=np.float64)
    return np.asarray(column.to_numpy(zero_copy_only=False))


def _numeric(cols: dict[str, np.ndarray], names: tuple[str, ...], path: Path) -> list[np.ndarray]:
    """The named columns as float64; one error names every missing or non-numeric one."""
    missing = [n for n in names if n not in cols]
    if missing:
        raise GeoalignError(f"{path}: missing column(s) {', '.join(missing)} (has {', '.join(cols)})")
    try:
        return [np.asarray(cols[n], dtype=np.float64) for n in names]
    except (TypeError, ValueError) as exc:
        raise GeoalignError(f"{path}: a column of {', '.join(names)} is not numeric ({exc})") from exc


def read_gnss_table(path: Path) -> tuple[GnssFixes, int]:
    """The fixes of a GNSS table and how many rows without a solution were left out."""
    cols = read_columns(path)
    t, lat, lon, height = _numeric(cols, GNSS_COLUMNS, path)
    if all(c in cols for c in SIGMA_COLUMNS):
        sigma = np.column_stack(_numeric(cols, SIGMA_COLUMNS, path))
    elif "sigma" in cols:
        sigma = np.repeat(_numeric(cols, ("sigma",), path)[0][:, None], 3, axis=1)
    else:
        raise GeoalignError(f"{path}: needs sigma_e, sigma_n, sigma_u or one sigma column (1-sigma, m)")
    fixed = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(height)
    try:
        fixes = GnssFixes(t[fixed], lat[fixed], lon[fixed], height[fixed], sigma[fixed])
    except GeoalignError as exc:
        raise GeoalignError(f"{path}: {exc}") from exc
    return fixes, int((~fixed).sum())


def read_odometry_table(path: Path) -> Odometry:
    """T_odom_vehicle from an odometry table (t, x, y, z, qx, qy, qz, qw)."""
    cols = read_columns(path)
    numeric = dict(zip(POSE_COLUMNS, _numeric(cols, POSE_COLUMNS, path)))
    t, T = columns_to_poses(numeric, where=str(path))
    try:
        return Odometry(t, T, f"odometry table ({path.name})")
    except GeoalignError as exc:
        raise GeoalignError(f"{path}: {exc}") from exc


def read_rig(path: Path) -> tuple[np.ndarray, LidarInfo]:
    """T_vehicle_lidar and the LiDAR of ``rig.yaml`` (identity and UNKNOWN_LIDAR when absent)."""
    if not path.is_file():
        return np.eye(4), UNKNOWN_LIDAR
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise GeoalignError(f"{path}: invalid YAML ({exc})") from exc
    if not isinstance(data, dict) or set(data) - {"T_vehicle_lidar", "lidar"}:
        raise GeoalignError(f"{path}: expected a mapping with T_vehicle_lidar and/or lidar")
    T = rigid_transform(data.get("T_vehicle_lidar", np.eye(4).tolist()), f"{path}: T_vehicle_lidar")
    return T, _rig_lidar(data.get("lidar"), path)


def rigid_transform(value: Any, where: str) -> np.ndarray:
    """``value`` as a rigid 4x4 transform (float64), or an error saying why it is not one."""
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeoalignError(f"{where}: not a 4x4 matrix of numbers ({exc})") from exc
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise GeoalignError(f"{where}: need a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise GeoalignError(f"{where}: not a rigid transform (rotation and last row [0, 0, 0, 1])")
    return T


def _rig_lidar(value: Any, path: Path) -> LidarInfo:
    """The LiDAR of rig.yaml: a model name, a mapping of LidarInfo fields, or absent."""
    if value is None:
        return UNKNOWN_LIDAR
    if isinstance(value, str):
        from geoalign.ingest.lidar_models import lidar_model

        try:
            return lidar_model(value)
        except GeoalignError as exc:
            raise GeoalignError(f"{path}: {exc}") from exc
    fields = {f.name for f in dataclasses.fields(LidarInfo)}
    if not isinstance(value, dict) or set(value) - fields:
        extra = sorted(set(value) - fields) if isinstance(value, dict) else []
        raise GeoalignError(
            f"{path}: lidar must be a model name or a mapping of {', '.join(sorted(fields))}"
            + (f" (unknown: {', '.join(extra)})" if extra else "")
        )
    return _lidar_from_mapping(value, fields, path)


def _lidar_from_mapping(value: dict[str, Any], fields: set[str], path: Path) -> LidarInfo:
    """UNKNOWN_LIDAR with the fields of ``value``, checked."""
    merged = dataclasses.asdict(UNKNOWN_LIDAR) | value
    numbers = [k for k in fields - {"model", "elevations_deg"} if not _non_negative(merged[k])]
    if numbers:
        raise GeoalignError(f"{path}: lidar: {', '.join(sorted(numbers))} must be non-negative number(s)")
    elevations = merged["elevations_deg"]
    if (
        not isinstance(merged["channels"], int)
        or not isinstance(elevations, list | tuple)
        or len(elevations) != merged["channels"]
    ):
        raise GeoalignError(f"{path}: lidar needs channels and elevations_deg with one angle per channel")
    merged |= {k: float(merged[k]) for k in fields - {"model", "channels", "elevations_deg"}}
    merged["elevations_deg"] = tuple(float(e) for e in elevations)
    return LidarInfo(**merged)


def _non_negative(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v)) and v >= 0
