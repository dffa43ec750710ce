"""LAS/LAZ point tiles of the aerial import: read, drop noise, move into the store's CRS in metres,
and rasterize the highest return per cell.

A tile's CRS comes from its header (laspy's ``parse_crs``, which prefers the WKT record when a file
carries both a WKT and a GeoTIFF record: the two can disagree, and the WKT is the newer, complete
one), else from ``--source-crs``; a tile with neither is refused. Heights in a projected CRS
without a vertical component take the unit of the file's GeoTIFF VerticalUnitsGeoKey when it has
one, else the horizontal unit (see ``geoalign.ingest.crs``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np
import pyproj

from geoalign.errors import GeoalignError
from geoalign.ingest.aerial_rasters import Grid
from geoalign.ingest.crs import epsg_unit_factor, parse_crs, source_frame, to_store_xy, xy_transformer
from geoalign.io.pointcloud import read_las_data
from geoalign.progress import Progress

LAS_SUFFIXES = (".las", ".laz")
NOISE_CLASSES = (7, 18)  # ASPRS low noise, high noise
_VERTICAL_UNITS_GEOKEY = 4099


@dataclass
class PointSet:
    """Kept points of all tiles in the store's CRS, metres, and what was dropped on the way."""

    xyz: np.ndarray  # (N, 3) float64
    classification: np.ndarray  # (N,) uint8
    dropped_noise: int = 0
    dropped_withheld: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        return self.dropped_noise + self.dropped_withheld


def _file_crs(las: laspy.LasData, path: Path, source_crs: str | None) -> pyproj.CRS:
    """The tile's CRS from its header (WKT preferred), else ``source_crs``, else a refusal."""
    try:
        crs = las.header.parse_crs(prefer_wkt=True)
    except Exception as exc:  # laspy surfaces pyproj and VLR errors in several types
        raise GeoalignError(f"{path}: unreadable CRS record in the LAS header ({exc})") from exc
    if crs is not None:
        return crs
    if source_crs is None:
        raise GeoalignError(f"{path}: has no CRS record; pass --source-crs")
    return parse_crs(source_crs, "--source-crs")


def declared_z_unit(header: laspy.LasHeader) -> float | None:
    """Metres per z unit from the GeoTIFF VerticalUnitsGeoKey, None without one (or user-defined)."""
    for vlr in header.vlrs:
        for key in getattr(vlr, "geo_keys", None) or ():
            if key.id == _VERTICAL_UNITS_GEOKEY and key.tiff_tag_location == 0:
                return epsg_unit_factor(int(key.value_offset))
    return None


def _keep_mask(las: laspy.LasData) -> tuple[np.ndarray, int, int]:
    """Points to keep: not noise (classes 7, 18), not flagged withheld."""
    cls = np.asarray(las.classification, dtype=np.uint8)
    noise = np.isin(cls, NOISE_CLASSES)
    withheld = np.asarray(las.withheld, dtype=bool) & ~noise
    return ~(noise | withheld), int(noise.sum()), int(withheld.sum())


def read_tile(
    path: Path, store: pyproj.CRS, *, source_crs: str | None, z_unit: str | None
) -> tuple[np.ndarray, np.ndarray, int, int, str | None]:
    """One tile's kept points (N,3) in the store's CRS and metres, their classes, the noise and
    withheld counts dropped, and a note when the height unit was assumed."""
    las = read_las_data(path)
    crs = _file_crs(las, path, source_crs)
    declared = declared_z_unit(las.header) if not crs.is_compound else None
    frame = source_frame(crs, name=path.name, z_unit=z_unit, declared_z=declared)
    keep, n_noise, n_withheld = _keep_mask(las)
    x, y = np.asarray(las.x)[keep], np.asarray(las.y)[keep]
    z = np.asarray(las.z, dtype=np.float64)[keep] * frame.z_factor
    e, n = to_store_xy(xy_transformer(frame.horizontal, store), x, y, name=str(path))
    xyz = np.column_stack([e, n, z])
    cls = np.asarray(las.classification, dtype=np.uint8)[keep]
    return xyz, cls, n_noise, n_withheld, frame.note


def read_tiles(
    paths: list[Path], store: pyproj.CRS, *, source_crs: str | None, z_unit: str | None, progress: Progress
) -> PointSet:
    """All tiles' kept points, concatenated; no point left at all is an error."""
    parts, classes = [], []
    points = PointSet(np.empty((0, 3)), np.empty(0, dtype=np.uint8))
    with progress.stage("reading LAS/LAZ tiles", len(paths)) as bar:
        for path in paths:
            xyz, cls, n_noise, n_withheld, note = read_tile(path, store, source_crs=source_crs, z_unit=z_unit)
            parts.append(xyz)
            classes.append(cls)
            points.dropped_noise += n_noise
            points.dropped_withheld += n_withheld
            if note:
                points.notes.append(note)
            bar.advance()
    points.xyz, points.classification = np.concatenate(parts), np.concatenate(classes)
    if not len(points.xyz):
        raise GeoalignError(f"{', '.join(p.name for p in paths)}: no points left after dropping noise and withheld")
    if points.dropped:
        points.notes.append(
            f"dropped {points.dropped_noise} noise (class 7/18) and {points.dropped_withheld} withheld point(s)"
        )
    return points


def crop_points(points: PointSet, grid: Grid) -> int:
    """Keep only points inside ``grid`` (the user's --bounds); returns how many were dropped."""
    xmin, ymin, xmax, ymax = grid.bounds
    x, y = points.xyz[:, 0], points.xyz[:, 1]
    inside = (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)
    points.xyz, points.classification = points.xyz[inside], points.classification[inside]
    return int((~inside).sum())


def rasterize_highest(xyz: np.ndarray, grid: Grid) -> np.ndarray:
    """(H, W) float32: the highest z per cell (cells half-open [lo, lo + r) on both axes), NaN empty."""
    xmin, ymin = grid.bounds[:2]
    col = np.floor((xyz[:, 0] - xmin) / grid.resolution).astype(np.int64)
    up = np.floor((xyz[:, 1] - ymin) / grid.resolution).astype(np.int64)
    row = grid.height - 1 - up
    inside = (col >= 0) & (col < grid.width) & (row >= 0) & (row < grid.height)
    flat = np.full(grid.height * grid.width, -np.inf)
    np.maximum.at(flat, row[inside] * grid.width + col[inside], xyz[inside, 2])
    flat[np.isneginf(flat)] = np.nan
    return flat.reshape(grid.height, grid.width).astype(np.float32)
