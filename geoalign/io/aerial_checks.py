"""What ``DatasetStore.open`` checks in a store's aerial products before any stage reads them.

Each check returns problems as short phrases (empty when the file is fine). They catch data that
opens but is silently wrong: heights in feet, a numeric nodata that would become walls of
-9999 m, a GeoTIFF truncated after its header, a LAZ file whose points cannot be read.
``geoalign import aerial`` writes files that pass them all.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pyproj
import rasterio
from rasterio.windows import Window

from geoalign.io.raster import same_crs

IMPLAUSIBLE_HEIGHT_M = 1000.0  # below -1000 m: a numeric nodata nobody tagged (-9999, -32768)


def raster_problems(path: Path, rel: str, crs: str, *, bands: int, dtype: str) -> list[str]:
    """A readable GeoTIFF in the store's CRS with ``bands`` bands of ``dtype`` ("float" or "uint8")."""
    try:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(path) as ds:
            problems = _header_problems(ds, rel, crs, bands=bands, dtype=dtype)
            if not problems:
                problems += _read_problems(ds, rel, dtype=dtype)
            return problems
    except rasterio.errors.RasterioError as exc:
        return [f"{rel}: not a readable GeoTIFF ({exc})"]


def _header_problems(ds, rel: str, crs: str, *, bands: int, dtype: str) -> list[str]:
    if ds.crs is None or not same_crs(ds.crs.to_wkt(), crs):
        return [f"{rel}: CRS {ds.crs.to_string() if ds.crs else 'missing'} differs from dataset.yaml's {crs}"]
    if ds.count < bands:
        return [f"{rel}: has {ds.count} band(s), needs {bands}"]
    problems = []
    kind = np.dtype(ds.dtypes[0]).kind
    if dtype == "float" and kind != "f":
        problems.append(f"{rel}: heights are {ds.dtypes[0]}, need float32 with NaN nodata")
    if dtype == "uint8" and ds.dtypes[0] != "uint8":
        problems.append(f"{rel}: bands are {ds.dtypes[0]}, need uint8")
    if dtype == "float" and ds.nodata is not None and not np.isnan(ds.nodata):
        problems.append(f"{rel}: nodata is {ds.nodata:g}, need NaN (a numeric nodata becomes real heights)")
    unit = _vertical_unit(ds.crs)
    if dtype == "float" and unit not in (None, "metre", "meter"):
        problems.append(f"{rel}: heights are in {unit} (its vertical CRS), need metres")
    return problems


def _vertical_unit(crs: rasterio.crs.CRS) -> str | None:
    """The unit of the CRS's vertical axis, None when it has none."""
    c = pyproj.CRS.from_wkt(crs.to_wkt())
    vertical = [a for a in c.axis_info if a.direction in ("up", "down")]
    return vertical[0].unit_name if vertical else None


def _read_problems(ds, rel: str, *, dtype: str) -> list[str]:
    """Decode the last block (a file truncated after its header fails there) and a coarse overview."""
    try:
        h, w = ds.height, ds.width
        ds.read(1, window=Window(max(w - 16, 0), max(h - 16, 0), min(16, w), min(16, h)))
        overview = ds.read(1, out_shape=(min(h, 64), min(w, 64))).astype(np.float64)
    except rasterio.errors.RasterioError as exc:
        return [f"{rel}: the GeoTIFF's pixels cannot be read, the file may be truncated ({exc})"]
    if dtype == "float":
        low = overview[np.isfinite(overview) & (overview < -IMPLAUSIBLE_HEIGHT_M)]
        if low.size:
            return [f"{rel}: heights of {low.min():g} m look like an untagged nodata value; mark it NaN"]
        if not np.isfinite(overview).any() and not np.isfinite(ds.read(1)).any():  # a sparse DSM: look at all of it
            return [f"{rel}: the DSM has no valid heights"]
    return []


def laz_problems(path: Path, rel: str, crs: str) -> list[str]:
    """A LAS/LAZ whose header and first points read, in the store's CRS when it names one."""
    try:
        with laspy.open(path) as fh:
            header = fh.header
            file_crs = header.parse_crs()
            if header.point_count == 0:
                return [f"{rel}: holds no points"]
            next(fh.chunk_iterator(min(1000, header.point_count)))
    except Exception as exc:  # laspy and lazrs raise several types for a damaged file
        return [f"{rel}: not a readable LAS/LAZ file ({type(exc).__name__}: {exc})"]
    if file_crs is not None and not same_crs(file_crs.to_wkt(), crs):
        return [f"{rel}: CRS {file_crs.name} differs from dataset.yaml's {crs}"]
    return []
