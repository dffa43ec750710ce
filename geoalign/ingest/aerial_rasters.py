"""Raster inputs of the aerial import: the store's north-up output grid, GeoTIFF DSMs and
orthophotos (GeoTIFF, or JPEG/PNG with a world file), warped into the store's CRS with GDAL.

Source transforms may be south-up or rotated: GDAL's warper inverts any affine transform, and the
output grid is always north-up. Nodata is whatever the file tags (an integer such as -9999, NaN,
an alpha band or an internal mask) plus NaN in float data; on output DSM nodata is NaN and RGB
nodata is 0 in all three bands (valid zeros are raised to 1 so that 0 only ever means no data).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyproj
import rasterio
import rasterio.crs
from affine import Affine
from rasterio.errors import NotGeoreferencedWarning, RasterioError
from rasterio.warp import Resampling, reproject

from geoalign.errors import GeoalignError
from geoalign.ingest.crs import SourceFrame, parse_crs, source_frame, to_store_xy, xy_transformer
from geoalign.io.aerial_checks import IMPLAUSIBLE_HEIGHT_M
from geoalign.io.raster import Raster, crs_string

RASTER_SUFFIXES = (".tif", ".tiff")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
WORLD_SUFFIXES = (".jgw", ".jpgw", ".pgw", ".pngw", ".wld")
MAX_CELLS = 200_000_000  # 0.8 GB of float32: beyond this a wrong unit or CRS is the likely cause
_EPS = 1e-6  # in cells: float noise when snapping edges that already sit on the grid


@dataclass(frozen=True)
class Grid:
    """A north-up grid in the store's CRS: top-left corner, size and square cell size."""

    xmin: float
    ymax: float
    width: int
    height: int
    resolution: float

    @property
    def transform(self) -> Affine:
        return Affine(self.resolution, 0.0, self.xmin, 0.0, -self.resolution, self.ymax)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        r = self.resolution
        return self.xmin, self.ymax - self.height * r, self.xmin + self.width * r, self.ymax

    @classmethod
    def snap(cls, bounds: tuple[float, float, float, float], resolution: float, *, points: bool) -> Grid:
        """The grid on multiples of ``resolution`` that covers ``bounds``; with ``points`` a point on
        the max edge still gets a cell (cells are half-open [lo, lo + r))."""
        xmin, ymin, xmax, ymax = bounds
        if not (xmax >= xmin and ymax >= ymin):
            raise GeoalignError(f"empty bounds {bounds}: need xmin <= xmax and ymin <= ymax")
        lo_x, lo_y = math.floor(xmin / resolution + _EPS), math.floor(ymin / resolution + _EPS)
        if points:
            hi_x, hi_y = math.floor(xmax / resolution) + 1, math.floor(ymax / resolution) + 1
        else:
            hi_x = max(math.ceil(xmax / resolution - _EPS), lo_x + 1)
            hi_y = max(math.ceil(ymax / resolution - _EPS), lo_y + 1)
        width, height = hi_x - lo_x, hi_y - lo_y
        if width * height > MAX_CELLS:
            raise GeoalignError(
                f"the grid would be {width} x {height} cells at {resolution} m over {bounds}; "
                "pass --bounds or a coarser --resolution (or check the input's CRS and units)"
            )
        return cls(lo_x * resolution, hi_y * resolution, width, height, resolution)


def fill_small_gaps(dsm: np.ndarray, *, passes: int = 3, min_neighbours: int = 5) -> tuple[np.ndarray, int]:
    """Fill small holes: an empty cell with at least ``min_neighbours`` of its 8 neighbours valid
    takes the lowest of them (a hole in a highest-return DSM is mostly ground seen past an edge),
    repeated ``passes`` times, so holes up to about 2 * passes cells across close while the edge of
    a large void (water, no coverage) lacks the neighbours and stays NaN. Returns the count filled."""
    out = np.array(dsm, dtype=np.float32, copy=True)
    filled = 0
    for _ in range(passes):
        padded = np.pad(out, 1, constant_values=np.nan)
        h, w = out.shape
        shifts = [padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w] for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
        neighbours = np.stack([s for i, s in enumerate(shifts) if i != 4])
        count = np.isfinite(neighbours).sum(axis=0)
        target = np.isnan(out) & (count >= min_neighbours)
        if not target.any():
            break
        lowest = np.where(np.isfinite(neighbours), neighbours, np.inf).min(axis=0)
        out[target] = lowest[target]
        filled += int(target.sum())
    return out, filled


@dataclass(frozen=True)
class SourceRaster:
    """One raster input read into memory: (bands, H, W) pixels, its transform and frame."""

    path: Path
    data: np.ndarray  # DSM: float32 metres with NaN; RGB: uint8 with 0 = no data
    transform: Affine
    frame: SourceFrame


def _read_pixels(path: Path, bands: int, *, need: int) -> tuple[np.ma.MaskedArray, Affine, str | None, int]:
    """The first ``bands`` bands (masked where the file marks no data), transform, CRS WKT and band count."""
    try:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"), warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)  # world files are read by us
            with rasterio.open(path) as ds:
                if ds.count < need:
                    raise GeoalignError(f"{path}: has {ds.count} band(s), needs {need}")
                data = ds.read(list(range(1, min(ds.count, bands) + 1)), masked=True)
                wkt = ds.crs.to_wkt() if ds.crs else None
                return data, ds.transform, wkt, ds.count
    except RasterioError as exc:
        raise GeoalignError(f"{path}: not a readable raster, truncated or corrupt? ({exc})") from exc


def _frame(path: Path, wkt: str | None, *, source_crs: str | None, z_unit: str | None) -> SourceFrame:
    """The input's frame from its own CRS, else ``source_crs``, else a refusal naming the file."""
    if wkt is not None:
        crs = parse_crs(wkt, str(path))
    elif source_crs is not None:
        crs = parse_crs(source_crs, "--source-crs")
    else:
        raise GeoalignError(f"{path}: has no CRS; pass --source-crs")
    return source_frame(crs, name=path.name, z_unit=z_unit)


def read_dsm_tif(path: Path, *, source_crs: str | None, z_unit: str | None) -> SourceRaster:
    """Band 1 of a GeoTIFF DSM as float32 metres, NaN where the file marks no data."""
    data, transform, wkt, count = _read_pixels(path, 1, need=1)
    if transform.is_identity and wkt is None:
        raise GeoalignError(f"{path}: GeoTIFF has no georeferencing (no transform, no CRS)")
    frame = _frame(path, wkt, source_crs=source_crs, z_unit=z_unit)
    heights = np.asarray(data.filled(0), dtype=np.float64) * frame.z_factor
    heights[np.ma.getmaskarray(data) | ~np.isfinite(heights)] = np.nan
    low = heights[heights < -IMPLAUSIBLE_HEIGHT_M]
    if low.size:  # only tagged nodata is honoured; an untagged one would become real pits
        raise GeoalignError(
            f"{path}: heights down to {low.min():g} m look like an untagged nodata value; "
            "tag it (e.g. gdal_edit.py -a_nodata VALUE)"
        )
    if count > 1:
        note = f"heights from band 1 of {path.name} ({count} bands)"
        frame = dataclasses.replace(frame, note=f"{frame.note}; {note}" if frame.note else note)
    return SourceRaster(path, heights.astype(np.float32), transform, frame)


def _pixel_to_map(transform: Affine, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map coordinates of pixel-corner coordinates (affine's stubs type only float operands)."""
    xs, ys = cast(Any, transform) @ (cols, rows)
    return np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)


def footprint(source: SourceRaster, store: pyproj.CRS) -> tuple[float, float, float, float]:
    """Bounds in the store's CRS of a raster's outer edges (sampled, as a projection bends them)."""
    h, w = source.data.shape[1:]
    t = np.linspace(0.0, 1.0, 17)
    cols = np.concatenate([t * w, np.full_like(t, w), t * w, np.zeros_like(t)])
    rows = np.concatenate([np.zeros_like(t), t * h, np.full_like(t, h), t * h])
    xs, ys = _pixel_to_map(source.transform, cols, rows)
    e, n = to_store_xy(xy_transformer(source.frame.horizontal, store), xs, ys, name=source.path.name)
    return float(e.min()), float(n.min()), float(e.max()), float(n.max())


def _warp(source: SourceRaster, grid: Grid, store: pyproj.CRS, *, nodata: float) -> np.ndarray:
    """``source`` warped bilinearly onto ``grid`` (same band count and dtype), ``nodata`` where it has none."""
    out = np.full((source.data.shape[0], grid.height, grid.width), nodata, dtype=source.data.dtype)
    reproject(
        source=source.data,
        destination=out,
        src_transform=source.transform,
        src_crs=rasterio.crs.CRS.from_wkt(source.frame.horizontal.to_wkt()),
        src_nodata=nodata,
        dst_transform=grid.transform,
        dst_crs=rasterio.crs.CRS.from_wkt(store.to_wkt()),
        dst_nodata=nodata,
        resampling=Resampling.bilinear,
    )
    return out


def warp_dsm(sources: list[SourceRaster], grid: Grid, store: pyproj.CRS) -> np.ndarray:
    """The (H, W) float32 mosaic of DSM rasters on ``grid`` (bilinear; the highest where tiles overlap)."""
    out = np.full((grid.height, grid.width), np.nan, dtype=np.float32)
    for source in sources:
        out = np.fmax(out, _warp(source, grid, store, nodata=float("nan"))[0])
    return out


def read_world_file(path: Path) -> Affine:
    """A world file's six lines A D B E C F (C, F: centre of the top-left pixel) as a GDAL transform."""
    try:
        values = [float(v) for v in path.read_text().split()]
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise GeoalignError(f"{path}: not a readable world file ({exc})") from exc
    if len(values) != 6:
        raise GeoalignError(f"{path}: a world file has 6 numbers (A D B E C F), found {len(values)}")
    a, d, b, e, c, f = values
    # GDAL's transform starts at the pixel's outer corner, half a pixel before its centre
    return Affine(a, b, c - 0.5 * a - 0.5 * b, d, e, f - 0.5 * d - 0.5 * e)


def find_world_file(image: Path) -> Path:
    """The world file beside ``image`` (same stem, .jgw/.pgw/.wld/...), or an error naming it."""
    for suffix in WORLD_SUFFIXES:
        for candidate in (image.with_suffix(suffix), image.with_suffix(suffix.upper())):
            if candidate.is_file():
                return candidate
    raise GeoalignError(f"{image}: no world file beside it ({', '.join(WORLD_SUFFIXES)}); it cannot be placed")


def _as_uint8(data: np.ma.MaskedArray, path: Path) -> np.ndarray:
    """(3, H, W) uint8 with 0 = no data; non-uint8 data only when it is plainly 0..255 integers."""
    mask = np.ma.getmaskarray(data).any(axis=0)
    values = np.asarray(data.filled(0))
    if values.dtype != np.uint8:
        valid = values[:, ~mask].astype(np.float64)
        if valid.size and not (np.isfinite(valid).all() and valid.min() >= 0 and valid.max() <= 255):
            raise GeoalignError(
                f"{path}: orthophoto is {values.dtype} with values {np.nanmin(valid):g}..{np.nanmax(valid):g}; "
                "convert it to 8-bit RGB (e.g. gdal_translate -ot Byte -scale)"
            )
        if valid.size and not np.array_equal(valid, np.round(valid)):
            raise GeoalignError(f"{path}: orthophoto is {values.dtype} with fractional values; convert it to 8-bit RGB")
        values = values.astype(np.uint8)
    out = np.maximum(values, 1)  # keep 0 for no data
    out[:, mask] = 0
    return out


def read_rgb(path: Path, *, source_crs: str | None) -> SourceRaster:
    """An orthophoto's first three bands: a GeoTIFF, or a JPEG/PNG placed by its world file."""
    suffix = path.suffix.lower()
    if suffix not in RASTER_SUFFIXES + IMAGE_SUFFIXES:
        raise GeoalignError(f"{path}: unsupported orthophoto format (GeoTIFF, or JPEG/PNG with a world file)")
    data, transform, wkt, _ = _read_pixels(path, 3, need=3)
    if suffix in IMAGE_SUFFIXES:
        transform = read_world_file(find_world_file(path))
        if source_crs is None:
            raise GeoalignError(f"{path}: a world file has no CRS; pass --source-crs")
        wkt = None  # a .aux.xml or .prj GDAL may have found is not part of the contract
    elif transform.is_identity:
        raise GeoalignError(f"{path}: GeoTIFF has no georeferencing (no transform)")
    frame = _frame(path, wkt, source_crs=source_crs, z_unit=None)
    return SourceRaster(path, _as_uint8(data, path), transform, frame)


def native_gsd(source: SourceRaster, store: pyproj.CRS) -> float:
    """The orthophoto's pixel size in store metres at its centre (the smaller side), to 1 mm."""
    h, w = source.data.shape[1:]
    cols = np.array([w / 2, w / 2 + 1, w / 2])
    rows = np.array([h / 2, h / 2, h / 2 + 1])
    xs, ys = _pixel_to_map(source.transform, cols, rows)
    e, n = to_store_xy(xy_transformer(source.frame.horizontal, store), xs, ys, name=source.path.name)
    step = min(math.hypot(e[1] - e[0], n[1] - n[0]), math.hypot(e[2] - e[0], n[2] - n[0]))
    return max(round(step, 3), 0.001)


def warp_rgb(sources: list[SourceRaster], store: pyproj.CRS, clip: tuple[float, float, float, float]) -> Raster:
    """Orthophotos mosaicked (first one wins) on a north-up grid at the finest native GSD, so no
    detail is lost, over their footprint cut to ``clip`` (the DSM's extent)."""
    gsd = min(native_gsd(s, store) for s in sources)
    boxes = [footprint(s, store) for s in sources]
    box = (
        max(min(b[0] for b in boxes), clip[0]),
        max(min(b[1] for b in boxes), clip[1]),
        min(max(b[2] for b in boxes), clip[2]),
        min(max(b[3] for b in boxes), clip[3]),
    )
    if box[0] >= box[2] or box[1] >= box[3]:
        names = ", ".join(s.path.name for s in sources)
        raise GeoalignError(f"{names}: the orthophoto does not overlap the DSM's extent {clip}")
    grid = Grid.snap(box, gsd, points=False)
    out = np.zeros((3, grid.height, grid.width), dtype=np.uint8)
    for source in sources:
        tile = _warp(source, grid, store, nodata=0)
        empty = (out == 0).all(axis=0)
        out[:, empty] = tile[:, empty]
    return Raster(out, grid.transform, crs_string(store), None, ("red", "green", "blue"))
