"""Point clouds at the edges: LAS 1.4 / LAZ (aerial DSM points) and binary PLY (real scans)."""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path

import laspy
import numpy as np
import pyproj

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_write
from geoalign.io.raster import crs_string

# A fixed header date keeps LAZ bytes identical across runs (laspy defaults to today).
DEFAULT_LAS_DATE = _dt.date(2026, 1, 1)

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "<i2",
    "int16": "<i2",
    "ushort": "<u2",
    "uint16": "<u2",
    "int": "<i4",
    "int32": "<i4",
    "uint": "<u4",
    "uint32": "<u4",
    "float": "<f4",
    "float32": "<f4",
    "double": "<f8",
    "float64": "<f8",
}


def write_laz(
    path: str | os.PathLike,
    xyz_map: np.ndarray,
    crs: str,
    classification: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    scale: float = 0.001,
    date: _dt.date = DEFAULT_LAS_DATE,
) -> None:
    """Write points (N,3, map CRS) as LAS 1.4 point format 6, LAZ-compressed, CRS in the header."""
    xyz = np.asarray(xyz_map, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise GeoalignError(f"LAZ points must be (N, 3), got shape {xyz.shape}")
    if not np.all(np.isfinite(xyz)):
        raise GeoalignError(f"LAZ points contain {int((~np.isfinite(xyz)).any(axis=1).sum())} non-finite rows")
    if not scale > 0:
        raise GeoalignError(f"LAZ scale must be positive, got {scale}")
    n = len(xyz)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, scale)
    # Offsets on a whole metre so the integer grid (and the bytes) do not depend on float noise.
    header.offsets = np.floor(xyz.min(axis=0)) if n else np.zeros(3)
    span = (xyz.max(axis=0) - header.offsets) / scale if n else np.zeros(3)
    if np.any(span >= 2**31 - 1):
        raise GeoalignError(f"points span too large for LAS int32 coordinates at scale {scale}")
    try:
        header.add_crs(pyproj.CRS.from_user_input(crs))
    except pyproj.exceptions.CRSError as exc:
        raise GeoalignError(f"invalid CRS {crs!r} for LAZ: {exc}") from exc
    header.creation_date = date
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if classification is not None:
        las.classification = _checked(classification, n, np.uint8, "classification")
    if intensity is not None:
        las.intensity = _checked(intensity, n, np.uint16, "intensity")
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as fh:
            # Single-threaded lazrs: chunking identical to the parallel one, no thread-pool variance.
            las.write(fh, do_compress=True, laz_backend=laspy.LazBackend.Lazrs)


def _checked(values: np.ndarray, n: int, dtype: type, name: str) -> np.ndarray:
    """``values`` as ``dtype`` after checking its length and range."""
    v = np.asarray(values)
    if v.shape != (n,):
        raise GeoalignError(f"LAZ {name} must have shape ({n},), got {v.shape}")
    info = np.iinfo(dtype)
    if v.size and (v.min() < info.min or v.max() > info.max):
        raise GeoalignError(f"LAZ {name} outside [{info.min}, {info.max}]")
    return v.astype(dtype)


def read_las_data(path: Path) -> laspy.LasData:
    """The whole LAS/LAZ file (lazrs for .laz); a truncated or corrupt one is one error naming it."""
    backend = laspy.LazBackend.Lazrs if Path(path).suffix.lower() == ".laz" else None
    try:
        las = laspy.read(path, laz_backend=backend) if backend else laspy.read(path)
    except (laspy.errors.LaspyException, OSError, ValueError, RuntimeError, EOFError) as exc:  # lazrs: RuntimeError
        raise GeoalignError(f"{path}: not a readable LAS/LAZ file, truncated or corrupt? ({exc})") from exc
    if len(las.points) != las.header.point_count:
        raise GeoalignError(f"{path}: truncated: {len(las.points)} of {las.header.point_count} points readable")
    return las


def read_laz(path: str | os.PathLike) -> tuple[np.ndarray, str | None, dict[str, np.ndarray]]:
    """Points (N,3) float64, the header CRS ('AUTH:CODE'/WKT or None), and per-point extras."""
    path = Path(path)
    if not path.is_file():
        raise GeoalignError(f"point cloud not found: {path}")
    las = read_las_data(path)
    try:
        crs = las.header.parse_crs()
    except Exception as exc:  # laspy surfaces pyproj/VLR errors in several types
        raise GeoalignError(f"{path}: unreadable CRS in the LAS header ({exc})") from exc
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    extra: dict[str, np.ndarray] = {
        "classification": np.asarray(las.classification, dtype=np.uint8),
        "intensity": np.asarray(las.intensity, dtype=np.uint16),
    }
    return xyz, (crs_string(crs) if crs is not None else None), extra


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All vertex properties of a binary little-endian PLY file, as 1-D arrays by name."""
    path = Path(path)
    if not path.is_file():
        raise GeoalignError(f"PLY file not found: {path}")
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise GeoalignError(f"{path}: not a PLY file")
        n_vertex, props, in_vertex, first = None, [], False, True
        while True:
            raw = fh.readline()
            if not raw:
                raise GeoalignError(f"{path}: PLY header has no end_header")
            words = raw.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                if words[1:2] != ["binary_little_endian"]:
                    raise GeoalignError(
                        f"{path}: PLY format {' '.join(words[1:])} is not supported (need binary_little_endian)"
                    )
            elif words[0] == "element":
                if words[1] == "vertex":
                    if not first:
                        raise GeoalignError(f"{path}: PLY vertex element must come first")
                    n_vertex, in_vertex = int(words[2]), True
                else:
                    in_vertex = False  # later elements (faces) are not read
                first = False
            elif words[0] == "property" and in_vertex:
                if words[1] == "list" or words[1] not in _PLY_TYPES:
                    raise GeoalignError(f"{path}: unsupported PLY vertex property {' '.join(words[1:])}")
                props.append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] == "end_header":
                break
        if n_vertex is None or not props:
            raise GeoalignError(f"{path}: PLY file has no vertex element")
        dtype = np.dtype(props)
        body = fh.read(n_vertex * dtype.itemsize)
    if len(body) < n_vertex * dtype.itemsize:
        raise GeoalignError(f"{path}: PLY file is truncated ({len(body)} of {n_vertex * dtype.itemsize} data bytes)")
    rec = np.frombuffer(body, dtype=dtype, count=n_vertex)
    assert dtype.names is not None  # a structured dtype, built from props
    return {name: rec[name].copy() for name in dtype.names}


def read_ply_xyz(path: str | os.PathLike) -> np.ndarray:
    """The x, y, z vertex coordinates (N,3) float64 of a binary little-endian PLY file."""
    props = read_ply(path)
    missing = [k for k in ("x", "y", "z") if k not in props]
    if missing:
        raise GeoalignError(f"{path}: PLY vertices lack {', '.join(missing)}")
    return np.column_stack([props["x"], props["y"], props["z"]]).astype(np.float64)
