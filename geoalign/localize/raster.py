"""The localizer's two inputs: the online LiDAR raster and the aerial patch around the prior.

Both are square grids at ``cfg.grid_m``. Pixel ``(r, c)`` of an n-pixel grid is centred on the
frame point ``x = (r - (n-1)/2) * grid``, ``y = (c - (n-1)/2) * grid``: rows run along x (forward),
columns along y (left), so a shift or rotation in metres is the same shift or rotation in pixels
and no axis flip hides between code and maths. (Figures flip both axes to draw forward up.)

The online raster lives in the *levelled* vehicle frame at the sample time: origin on the road
below the vehicle, x along its heading, z up (roll and pitch removed, so heights compare with
the DSM's). Its channels are max height, min height, mean intensity and occupancy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster
from geoalign.localize.config import LocalizerConfig, check_modality

ONLINE_CHANNELS = ("max_height", "min_height", "intensity", "occupancy")


def aerial_channels(modality: str) -> tuple[str, ...]:
    """Channel names of the aerial patch for ``modality``."""
    return {"dsm": ("dsm",), "rgb": ("red", "green", "blue"), "rgb+dsm": ("dsm", "red", "green", "blue")}[
        check_modality(modality)
    ]


def levelled_frame(T_map_vehicle: np.ndarray) -> np.ndarray:
    """T_level_map: the inverse of the vehicle pose with roll and pitch removed."""
    yaw = np.arctan2(T_map_vehicle[1, 0], T_map_vehicle[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, s], [-s, c]]
    T[:3, 3] = -T[:3, :3] @ T_map_vehicle[:3, 3]
    return T


def accumulate_points(
    spins: list[tuple[np.ndarray, np.ndarray]],
    T_map_vehicle: np.ndarray,
    T_map_vehicle_now: np.ndarray,
    T_vehicle_lidar: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Spins ``[(xyz_lidar, intensity)]`` taken at poses (K,4,4), in the levelled frame of ``now``."""
    T_level_map = levelled_frame(T_map_vehicle_now)
    xyz, inten = [], []
    for (pts, intensity), T_mv in zip(spins, T_map_vehicle):
        T = T_level_map @ T_mv @ T_vehicle_lidar
        xyz.append(np.asarray(pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3])
        inten.append(np.asarray(intensity))
    if not xyz:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.uint8)
    return np.concatenate(xyz), np.concatenate(inten)


def rasterize(xyz: np.ndarray, intensity: np.ndarray, cfg: LocalizerConfig) -> np.ndarray:
    """(4, n, n) float32 online raster: max/min height (m), mean intensity (0-1), occupancy (0/1)."""
    n, g = cfg.raster_px, cfg.grid_m
    r = np.floor(xyz[:, 0] / g + n / 2).astype(np.int64)
    c = np.floor(xyz[:, 1] / g + n / 2).astype(np.int64)
    keep = (r >= 0) & (r < n) & (c >= 0) & (c < n)
    cell = r[keep] * n + c[keep]
    z = np.clip(xyz[keep, 2], *cfg.height_range_m).astype(np.float32)
    count = np.bincount(cell, minlength=n * n)
    zmax = np.full(n * n, -np.inf, dtype=np.float32)
    zmin = np.full(n * n, np.inf, dtype=np.float32)
    np.maximum.at(zmax, cell, z)
    np.minimum.at(zmin, cell, z)
    occ = count > 0
    inten = np.bincount(cell, weights=intensity[keep].astype(np.float64), minlength=n * n)
    out = np.zeros((4, n * n), dtype=np.float32)
    out[0, occ], out[1, occ] = zmax[occ], zmin[occ]  # empty cells: 0 = the vehicle's ground level
    out[2, occ] = inten[occ] / count[occ] / 255.0
    out[3] = occ
    return out.reshape(4, n, n)


def grid_offsets(n: int, grid_m: float) -> np.ndarray:
    """Frame coordinates (n,) of the pixel centres along one axis."""
    return (np.arange(n) - (n - 1) / 2) * grid_m


@dataclass(frozen=True, eq=False)
class AerialMaps:
    """The aerial rasters in a form ready for fast patch sampling (local map frame)."""

    dsm: Raster
    rgb: Raster | None
    origin: tuple[float, float, float]

    def channels_available(self, modality: str) -> None:
        if "rgb" in modality and self.rgb is None:
            raise GeoalignError(f"modality {modality!r} needs an orthophoto, and none was given")


@dataclass(frozen=True)
class AerialPatch:
    data: np.ndarray  # (C, P, P) float32, channels as aerial_channels(modality)
    nodata_fraction: float  # DSM pixels that were missing and filled with 0 (the vehicle's ground)


def _pixel_coords(raster: Raster, x_map: np.ndarray, y_map: np.ndarray, where: str) -> np.ndarray:
    """(2, ...) continuous (row, col) for map_coordinates; error if any point is off the raster."""
    row, col = raster.xy_to_rowcol(x_map, y_map)
    h, w = raster.shape
    if row.min() < -0.5 or col.min() < -0.5 or row.max() > h - 0.5 or col.max() > w - 0.5:
        cx, cy = float(np.mean(x_map)), float(np.mean(y_map))
        raise GeoalignError(
            f"the prior at map ({cx:.1f}, {cy:.1f}) is outside the aerial {where}: "
            f"its patch leaves the raster {tuple(round(b, 1) for b in raster.bounds())}"
        )
    return np.stack([np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)])


def aerial_patch(
    maps: AerialMaps,
    prior: np.ndarray,
    z_vehicle: float,
    modality: str,
    cfg: LocalizerConfig,
    size_px: int | None = None,
    strict: bool = True,
) -> AerialPatch:
    """The aerial patch around ``prior`` (x, y, yaw; local frame), rotated to the prior heading.

    DSM heights become heights above ``z_vehicle`` (local), clipped and divided by
    ``cfg.height_scale_m``; missing DSM pixels are filled with 0 (the vehicle's ground level) and
    counted; more than ``cfg.max_nodata_fraction`` of them is an error (``strict``; training items,
    whose samples were screened beforehand, pass ``strict=False``). RGB is bilinearly sampled
    (upsampled from its GSD to the grid) and scaled to [0, 1].
    """
    maps.channels_available(modality)
    n = size_px or cfg.patch_px
    off = grid_offsets(n, cfg.grid_m)
    px, py = np.meshgrid(off, off, indexing="ij")  # prior-frame x (rows), y (cols)
    c, s = np.cos(prior[2]), np.sin(prior[2])
    x_map = prior[0] + c * px - s * py + maps.origin[0]
    y_map = prior[1] + s * px + c * py + maps.origin[1]
    bands, nodata = [], 0.0
    if "dsm" in modality:
        coords = _pixel_coords(maps.dsm, x_map, y_map, "DSM")
        h = map_coordinates(maps.dsm.data[0], coords, order=1, mode="nearest", prefilter=False)
        missing = ~np.isfinite(h)
        nodata = float(missing.mean())
        if strict and nodata > cfg.max_nodata_fraction:
            raise GeoalignError(
                f"{100 * nodata:.0f}% of the DSM patch at map ({x_map.mean():.1f}, {y_map.mean():.1f}) "
                f"is missing (NaN); at most {100 * cfg.max_nodata_fraction:.0f}% is filled"
            )
        rel = np.clip(h - maps.origin[2] - z_vehicle, *cfg.dsm_range_m) / cfg.height_scale_m
        bands.append(np.where(missing, 0.0, rel))
    if "rgb" in modality:
        assert maps.rgb is not None  # channels_available() above raised otherwise
        coords = _pixel_coords(maps.rgb, x_map, y_map, "orthophoto")
        for b in range(3):
            v = map_coordinates(maps.rgb.data[b], coords, order=1, mode="nearest", prefilter=False, output=np.float32)
            bands.append(v / 255.0)
    return AerialPatch(np.stack(bands).astype(np.float32), nodata)
