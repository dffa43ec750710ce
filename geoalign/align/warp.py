"""Warp aerial rasters and points with a displacement field (aerial position a -> a + d(a)).

A warped raster keeps the input's grid: each output pixel centre v is pulled back to the aerial
position a with a + d(a) = v (``DisplacementField.invert``) and the input is sampled there
(bilinear). The DSM's heights also move by d_z. Work goes in blocks of rows, so a city-sized
raster never needs several full-size float64 copies at once.
"""

from __future__ import annotations

import numpy as np
from rasterio.transform import Affine

from geoalign.displacement import DisplacementField
from geoalign.io.raster import Raster


def warp_raster(
    raster: Raster, field: DisplacementField, origin: np.ndarray, add_dz: bool, block_rows: int = 256
) -> Raster:
    """``raster`` resampled through ``field`` (local frame; ``origin`` = its map coordinates).

    ``add_dz`` adds the field's vertical displacement to band 0 (a DSM). Pixels whose source lies
    off the data become NaN (float rasters) or the nodata value / 0 (integer rasters).
    """
    h, w = raster.shape
    out = np.empty_like(raster.data)
    cols = np.arange(w, dtype=np.float64)
    for r0 in range(0, h, block_rows):
        rows = np.arange(r0, min(r0 + block_rows, h), dtype=np.float64)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        x, y = raster.rowcol_to_xy(rr.ravel(), cc.ravel())
        v = np.column_stack([x - origin[0], y - origin[1]])
        a = field.invert(v)
        ax, ay = a[:, 0] + origin[0], a[:, 1] + origin[1]
        dz = field.displacement(a)[:, 2] if add_dz else None
        for b in range(raster.n_bands):
            values = raster.sample(ax, ay, band=b)
            if b == 0 and dz is not None:
                values = values + dz
            out[b, r0 : r0 + len(rows)] = _cast(values, raster).reshape(len(rows), w)
    return Raster(out, raster.transform, raster.crs, raster.nodata, raster.band_names)


def _cast(values: np.ndarray, like: Raster) -> np.ndarray:
    dtype = like.data.dtype
    nodata = like.nodata if like.nodata is not None and np.isfinite(like.nodata) else None  # finite or None
    if np.issubdtype(dtype, np.floating):
        return (np.where(np.isfinite(values), values, nodata) if nodata is not None else values).astype(dtype)
    info = np.iinfo(dtype)
    fill = nodata if nodata is not None else 0
    filled = np.where(np.isfinite(values), np.rint(values), fill)
    return np.clip(filled, info.min, info.max).astype(dtype)


def warp_points(xyz_local: np.ndarray, field: DisplacementField) -> np.ndarray:
    """Points (N,3) moved by the field: a -> a + d(a)."""
    return field.apply(np.asarray(xyz_local, dtype=np.float64))


def field_raster(field: DisplacementField, origin: np.ndarray, crs: str) -> Raster:
    """The field as a north-up GeoTIFF-ready raster (bands dx, dy, dz at the grid nodes, map
    coordinates); ``displacement.field_from_raster`` reads it back."""
    bands, (west, north, size) = field.north_up()
    transform = Affine(size, 0.0, west + origin[0], 0.0, -size, north + origin[1])
    return Raster(bands.astype(np.float32), transform, crs, None, ("dx", "dy", "dz"))
