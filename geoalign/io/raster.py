"""Georeferenced rasters: an in-memory ``Raster`` plus GeoTIFF read/write via rasterio.

Pixel coordinates used here are continuous (row, col) with pixel centres at integer values, so
``round(row)`` is the index of the pixel that contains a point and bilinear sampling needs no
half-pixel shifts at the call site.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyproj
import rasterio
import rasterio.crs
from affine import Affine
from rasterio.errors import RasterioError

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_write


def crs_string(crs: object) -> str:
    """A compact, stable text form of a CRS: 'AUTH:CODE' when it has one, WKT otherwise."""
    try:
        c = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise GeoalignError(f"invalid CRS {crs!r}: {exc}") from exc
    auth = c.to_authority(min_confidence=90)
    return f"{auth[0]}:{auth[1]}" if auth else c.to_wkt()


def same_crs(a: object, b: object) -> bool:
    """True when two CRS descriptions denote the same CRS (axis order ignored)."""
    try:
        return pyproj.CRS.from_user_input(a).equals(pyproj.CRS.from_user_input(b), ignore_axis_order=True)
    except pyproj.exceptions.CRSError:
        return False


@dataclass(frozen=True, eq=False)
class Raster:
    """A (bands, H, W) array with its affine pixel-to-map transform, CRS and nodata."""

    data: np.ndarray
    transform: Affine
    crs: str
    nodata: float | None = None
    band_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        if data.ndim == 2:
            data = data[None]
        if data.ndim != 3:
            raise GeoalignError(f"raster data must be (bands, H, W), got shape {data.shape}")
        object.__setattr__(self, "data", data)
        names = tuple(self.band_names) or tuple(f"band{i + 1}" for i in range(data.shape[0]))
        if len(names) != data.shape[0]:
            raise GeoalignError(f"{len(names)} band names for {data.shape[0]} bands")
        object.__setattr__(self, "band_names", names)
        if not isinstance(self.transform, Affine):
            object.__setattr__(self, "transform", Affine(*tuple(self.transform)[:6]))

    @property
    def shape(self) -> tuple[int, int]:
        """Grid size (H, W); the band count is ``n_bands``."""
        return int(self.data.shape[1]), int(self.data.shape[2])

    @property
    def n_bands(self) -> int:
        """Number of bands."""
        return int(self.data.shape[0])

    @property
    def resolution(self) -> tuple[float, float]:
        """Pixel size (x, y) in map units, both positive."""
        t = self.transform
        return math.hypot(t.a, t.d), math.hypot(t.b, t.e)

    def band(self, name: str) -> np.ndarray:
        """The (H, W) array of the band called ``name``."""
        if name not in self.band_names:
            raise GeoalignError(f"raster has no band {name!r} (bands: {', '.join(self.band_names)})")
        return self.data[self.band_names.index(name)]

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the outer pixel edges, in map coordinates."""
        h, w = self.shape
        cols = np.array([0, w, w, 0], dtype=np.float64)
        rows = np.array([0, 0, h, h], dtype=np.float64)
        # cast: affine's stubs type only float tuples, but it applies to arrays element-wise too
        xs, ys = cast(Any, self.transform) @ (cols, rows)
        return float(np.min(xs)), float(np.min(ys)), float(np.max(xs)), float(np.max(ys))

    def xy_to_rowcol(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (row, col) of map points; pixel centres sit at integer values."""
        col, row = ~self.transform @ (np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        return np.asarray(row) - 0.5, np.asarray(col) - 0.5

    def rowcol_to_xy(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map coordinates of continuous (row, col); integers give pixel centres."""
        t = cast(Any, self.transform)  # see bounds(): the stubs miss array operands
        x, y = t @ (np.asarray(col, dtype=np.float64) + 0.5, np.asarray(row, dtype=np.float64) + 0.5)
        return np.asarray(x), np.asarray(y)

    def _missing(self, v: np.ndarray) -> np.ndarray:
        """Bool mask of values that are NaN or equal to nodata."""
        miss = np.isnan(v) if np.issubdtype(v.dtype, np.floating) else np.zeros(v.shape, dtype=bool)
        if self.nodata is not None and not math.isnan(self.nodata):
            miss |= v == self.nodata
        return miss

    def valid_mask(self, band: int = 0) -> np.ndarray:
        """(H, W) bool: pixels that hold data (not NaN, not nodata)."""
        return ~self._missing(self.data[band])

    def sample(self, x: np.ndarray, y: np.ndarray, band: int = 0, order: int = 1) -> np.ndarray:
        """Values at map points (float64): bilinear (order=1) or nearest (order=0), NaN off-data."""
        if order not in (0, 1):
            raise GeoalignError(f"sample order must be 0 (nearest) or 1 (bilinear), got {order}")
        if not 0 <= band < self.n_bands:
            raise GeoalignError(f"band {band} out of range for a {self.n_bands}-band raster")
        shape = np.broadcast_shapes(np.shape(x), np.shape(y))
        row, col = self.xy_to_rowcol(np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel())
        h, w = self.shape
        # Inside the raster footprint; the outer half pixel is clamped to the edge pixel.
        inside = (row >= -0.5) & (row <= h - 0.5) & (col >= -0.5) & (col <= w - 0.5)
        out = np.full(row.shape, np.nan)
        r = np.clip(row[inside], 0.0, h - 1.0)
        c = np.clip(col[inside], 0.0, w - 1.0)
        # Gather only the needed pixels: no full-band copy per call on a large DSM.
        values = self.data[band]
        if order == 0:
            v = values[np.floor(r + 0.5).astype(np.intp), np.floor(c + 0.5).astype(np.intp)]
            out[inside] = np.where(self._missing(v), np.nan, v)
        else:
            out[inside] = self._bilinear(values, r, c)
        return out.reshape(shape)

    def _bilinear(self, values: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Bilinear interpolation at in-range (r, c); NaN if a neighbour with weight > 0 is missing."""
        h, w = values.shape
        r0 = np.minimum(np.floor(r).astype(np.intp), max(h - 2, 0))
        c0 = np.minimum(np.floor(c).astype(np.intp), max(w - 2, 0))
        r1, c1 = np.minimum(r0 + 1, h - 1), np.minimum(c0 + 1, w - 1)
        fr, fc = r - r0, c - c0
        acc = np.zeros(r.shape)
        bad = np.zeros(r.shape, dtype=bool)
        for rr, cc, wgt in (
            (r0, c0, (1 - fr) * (1 - fc)),
            (r0, c1, (1 - fr) * fc),
            (r1, c0, fr * (1 - fc)),
            (r1, c1, fr * fc),
        ):
            v = values[rr, cc]
            miss = self._missing(v)
            bad |= miss & (wgt > 0)
            acc += np.where(miss, 0.0, v.astype(np.float64)) * wgt
        acc[bad] = np.nan
        return acc

    def crop(self, xmin: float, ymin: float, xmax: float, ymax: float) -> Raster:
        """The pixels whose footprint overlaps the map box, with the matching transform."""
        if not (xmax > xmin and ymax > ymin):
            raise GeoalignError(f"empty crop box ({xmin}, {ymin}, {xmax}, {ymax})")
        inv = ~self.transform
        cols, rows = inv @ (np.array([xmin, xmax, xmax, xmin]), np.array([ymin, ymin, ymax, ymax]))
        # Round away float noise so a box on pixel edges does not grab an extra row/column.
        cols, rows = np.round(cols, 6), np.round(rows, 6)
        h, w = self.shape
        c0, c1 = max(int(np.floor(cols.min())), 0), min(int(np.ceil(cols.max())), w)
        r0, r1 = max(int(np.floor(rows.min())), 0), min(int(np.ceil(rows.max())), h)
        if c0 >= c1 or r0 >= r1:
            raise GeoalignError(
                f"crop box ({xmin}, {ymin}, {xmax}, {ymax}) does not overlap the raster {self.bounds()}"
            )
        return Raster(
            data=self.data[:, r0:r1, c0:c1].copy(),
            transform=self.transform @ Affine.translation(c0, r0),
            crs=self.crs,
            nodata=self.nodata,
            band_names=self.band_names,
        )


def read_raster(path: str | os.PathLike) -> Raster:
    """Read a GeoTIFF; float pixels equal to nodata become NaN (and nodata is then NaN)."""
    path = Path(path)
    if not path.is_file():
        raise GeoalignError(f"raster not found: {path}")
    try:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(path) as ds:
            if ds.driver != "GTiff":
                raise GeoalignError(f"{path}: not a GeoTIFF (GDAL reads it as {ds.driver})")
            if ds.crs is None:
                raise GeoalignError(f"{path}: GeoTIFF has no CRS; set one (e.g. gdal_edit.py -a_srs EPSG:...)")
            data = ds.read()
            transform, crs_wkt, nodata = ds.transform, ds.crs.to_wkt(), ds.nodata
            names = tuple(d if d else f"band{i + 1}" for i, d in enumerate(ds.descriptions))
    except RasterioError as exc:
        raise GeoalignError(f"{path}: not a readable GeoTIFF ({exc})") from exc
    if np.issubdtype(data.dtype, np.floating) and nodata is not None:
        if not math.isnan(nodata):
            data[data == nodata] = np.nan
        nodata = float("nan")
    return Raster(data=data, transform=transform, crs=crs_string(crs_wkt), nodata=nodata, band_names=names)


def write_raster(path: str | os.PathLike, raster: Raster, compress: str = "deflate", block: int = 256) -> None:
    """Write a tiled, compressed GeoTIFF atomically; identical inputs give identical bytes."""
    if block % 16:
        raise GeoalignError(f"GeoTIFF tile size must be a multiple of 16, got {block}")
    data = np.ascontiguousarray(raster.data)
    h, w = raster.shape
    profile = {
        "driver": "GTiff",
        "width": w,
        "height": h,
        "count": raster.n_bands,
        "dtype": data.dtype.name,
        "crs": rasterio.crs.CRS.from_user_input(raster.crs),
        "transform": raster.transform,
        "nodata": raster.nodata,
        "tiled": True,
        "blockxsize": block,
        "blockysize": block,
        "compress": compress,
        "interleave": "band",
    }
    if compress.lower() in ("deflate", "lzw", "zstd"):
        profile["predictor"] = 3 if np.issubdtype(data.dtype, np.floating) else 2
    with atomic_write(path) as tmp:
        try:
            # No PAM sidecar (.aux.xml) and no TIFFTAG_DATETIME: the bytes depend on the data only.
            with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(tmp, "w", **profile) as ds:
                ds.write(data)
                for i, name in enumerate(raster.band_names, start=1):
                    ds.set_band_description(i, name)
        except RasterioError as exc:
            raise GeoalignError(f"cannot write GeoTIFF {path}: {exc}") from exc
