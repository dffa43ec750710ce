"""The DSM as a registration target: a 2.5D surface with vertical faces at height steps.

An airborne DSM sees roofs and ground but almost no walls, while a car's LiDAR sees mostly walls.
Registering one to the other then pulls the walls onto roof edges. So the target gets points down
every height step between neighbouring pixels, placed on the boundary between them: the walls have
counterparts. ``dsm_points_in_bounds`` crops the raw airborne points so both targets can be
compared (bench/bench_registration.py).

Those walls sit on pixel edges, so a coarse DSM puts them up to half a pixel off, and a DSM of
the highest return per cell pushes roofs out by up to a cell. Where the airborne points are at
hand and the DSM is coarser than the registration's voxel, ``registration_dsm`` grids the points
again at the voxel, each cell taking its nearest point's height (``nearest_dsm``): a wall then falls
midway between a roof point and a ground point, and its error averages out along the wall.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from affine import Affine
from scipy.spatial import cKDTree

from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster
from geoalign.registration.config import RegistrationConfig
from geoalign.registration.gicp import PreparedCloud, prepare

Bounds = tuple[float, float, float, float]


def dsm_surface_points(
    raster: Raster,
    origin: np.ndarray,
    bounds_local: Bounds | None = None,
    with_walls: bool = True,
    wall_step_m: float = 0.5,
    min_step_m: float = 1.0,
) -> np.ndarray:
    """Local-frame points (N,3): one per valid pixel centre, plus wall points at height steps.

    ``origin`` is the local frame's map origin (E, N, H); ``bounds_local`` (xmin, ymin, xmax, ymax)
    crops the raster first (whole pixels). Walls are sampled every ``wall_step_m`` (or finer, so
    both ends are hit) from the higher pixel's height down to the lower one's wherever two
    4-neighbours differ by more than ``min_step_m``; NaN pixels give no points and no walls.
    """
    if wall_step_m <= 0 or min_step_m < 0:
        raise GeoalignError(f"wall_step_m must be > 0 and min_step_m >= 0, got {wall_step_m}, {min_step_m}")
    origin = np.asarray(origin, dtype=np.float64)
    r = raster
    if bounds_local is not None:
        xmin, ymin, xmax, ymax = bounds_local
        r = raster.crop(xmin + origin[0], ymin + origin[1], xmax + origin[0], ymax + origin[1])
    h = r.data[0].astype(np.float64)
    rows, cols = np.nonzero(np.isfinite(h))
    x, y = r.rowcol_to_xy(rows.astype(np.float64), cols.astype(np.float64))
    surface = np.column_stack([x, y, h[rows, cols]])
    parts = [surface]
    if with_walls:
        parts += [_walls(r, h, axis, wall_step_m, min_step_m) for axis in (0, 1)]
    return np.concatenate(parts) - origin


def _walls(r: Raster, h: np.ndarray, axis: int, step: float, min_step: float) -> np.ndarray:
    """Map-frame wall points between pixel (i, j) and its next neighbour along ``axis``."""
    a = h[:-1, :] if axis == 0 else h[:, :-1]
    b = h[1:, :] if axis == 0 else h[:, 1:]
    with np.errstate(invalid="ignore"):
        step_mask = np.abs(a - b) > min_step  # False where either side is NaN
    ri, ci = np.nonzero(step_mask)
    if len(ri) == 0:
        return np.zeros((0, 3))
    top = np.maximum(a[ri, ci], b[ri, ci])
    low = np.minimum(a[ri, ci], b[ri, ci])
    # the boundary between the two pixel centres, in continuous pixel coordinates
    rb = ri + (0.5 if axis == 0 else 0.0)
    cb = ci + (0.5 if axis == 1 else 0.0)
    xb, yb = r.rowcol_to_xy(rb.astype(np.float64), cb.astype(np.float64))
    n = np.ceil((top - low) / step).astype(np.int64)  # intervals per wall: spacing <= step
    counts = n + 1
    wall = np.repeat(np.arange(len(n)), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    z = top[wall] - (top - low)[wall] * k / n[wall]
    return np.column_stack([xb[wall], yb[wall], z])


def dsm_points_in_bounds(points_local: np.ndarray, bounds: Bounds) -> np.ndarray:
    """The points (N,3) whose x, y lie inside (xmin, ymin, xmax, ymax) (half-open on the max side)."""
    p = np.asarray(points_local, dtype=np.float64)
    xmin, ymin, xmax, ymax = bounds
    keep = (p[:, 0] >= xmin) & (p[:, 0] < xmax) & (p[:, 1] >= ymin) & (p[:, 1] < ymax)
    return p[keep]


def point_spacing(xyz: np.ndarray, cell_m: float = 1.0) -> float:
    """Horizontal point spacing (m): 1/√density, the density being the median count of points per
    occupied ``cell_m`` cell (robust to a car scan's dense near field and sparse far field, and to
    an airborne survey's no-return areas)."""
    if len(xyz) == 0:
        return float("inf")
    ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    _, counts = np.unique(ij, axis=0, return_counts=True)
    return float(cell_m / np.sqrt(np.median(counts)))


def nearest_dsm(
    points_local: np.ndarray,
    origin: np.ndarray,
    crs: str,
    cell_m: float,
    bounds_local: Bounds | None = None,
    max_distance_m: float | None = None,
) -> Raster:
    """A north-up DSM (map coordinates) over ``bounds_local`` (default: the points' extent) whose
    every cell takes the height of the point nearest its centre; NaN where none is within
    ``max_distance_m`` (default 1.5 point spacings: a cell of a gap-free survey lacks one with
    probability e^(-1.5²π) < 0.1 %, so what stays NaN is a real hole: water, a dark roof)."""
    p = np.asarray(points_local, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise GeoalignError(f"nearest_dsm needs (N, 3) points, got shape {p.shape}")
    if not cell_m > 0:
        raise GeoalignError(f"cell_m must be > 0, got {cell_m}")
    if max_distance_m is None:
        max_distance_m = 1.5 * point_spacing(p)
    if bounds_local is None:
        bounds_local = (*p[:, :2].min(axis=0), *(p[:, :2].max(axis=0) + cell_m))
    xmin, ymin, xmax, ymax = bounds_local
    x0, y1 = np.floor(xmin / cell_m) * cell_m, np.ceil(ymax / cell_m) * cell_m
    w, h = int(np.ceil((xmax - x0) / cell_m)), int(np.ceil((y1 - ymin) / cell_m))
    if w <= 0 or h <= 0:
        raise GeoalignError(f"empty bounds {bounds_local}")
    near = (p[:, 0] >= x0 - max_distance_m) & (p[:, 0] <= x0 + w * cell_m + max_distance_m)
    near &= (p[:, 1] >= y1 - h * cell_m - max_distance_m) & (p[:, 1] <= y1 + max_distance_m)
    z = np.full((h, w), np.nan, dtype=np.float32)
    kept = p[near]
    if len(kept):
        tree = cKDTree(kept[:, :2])
        cx = x0 + (np.arange(w) + 0.5) * cell_m
        rows = max(1, (1 << 20) // w)  # a million cells at a time
        for r0 in range(0, h, rows):
            gx, gy = np.meshgrid(cx, y1 - (np.arange(r0, min(h, r0 + rows)) + 0.5) * cell_m)
            dist, idx = tree.query(np.column_stack([gx.ravel(), gy.ravel()]), distance_upper_bound=max_distance_m)
            found = np.isfinite(dist)
            part = np.full(len(dist), np.nan)
            part[found] = kept[idx[found], 2] + origin[2]
            z[r0 : r0 + gx.shape[0]] = part.reshape(gx.shape)
    transform = Affine(cell_m, 0.0, x0 + origin[0], 0.0, -cell_m, y1 + origin[1])
    return Raster(z[None], transform, crs, float("nan"), ("dsm",))


# The covariance scale s of RegistrationConfig is calibrated on the simulator's exact 0.5 m DSM. A
# DSM gridded from airborne points by ``nearest_dsm`` places its walls less well, the sparser the
# points, and GICP's Hessian does not see it. These anchors are the factor s must be multiplied by
# for the mean (x, y, yaw) NEES of non-degenerate nodes registered from their true pose to match
# χ²₃, on tiny seed 0 (4 points/m²) and tiny seed 7 with the hard variant's airborne data (2
# points/m², dark roofs, no-return patches): s = 190.6 and 616 against 148.5 on the exact DSM
# (docs/notes/vehicle-to-map.md, "The covariance of a target gridded from points").
POINTS_COVARIANCE_ANCHORS = ((0.50, 1.28), (0.71, 4.15))  # (point spacing m, factor on s)


def points_covariance_factor(spacing_m: float) -> float:
    """The factor on the covariance scale for a target gridded from points ``spacing_m`` apart:
    log-log interpolated between ``POINTS_COVARIANCE_ANCHORS``; beyond them it grows with the
    spacing squared (a wall's placement error is a fraction of the spacing); never below 1."""
    (s0, f0), (s1, f1) = POINTS_COVARIANCE_ANCHORS
    if spacing_m <= s0:
        f = f0 * (spacing_m / s0) ** 2
    elif spacing_m >= s1:
        f = f1 * (spacing_m / s1) ** 2
    else:
        f = f0 * (spacing_m / s0) ** (np.log(f1 / f0) / np.log(s1 / s0))
    return float(max(1.0, f))


@dataclass(frozen=True)
class RegistrationDsm:
    """The DSM the registrations run against and what it is made of."""

    raster: Raster
    from_points: bool  # gridded from the airborne points (``nearest_dsm``), not the DSM as it is
    point_spacing_m: float | None  # of those points, where it is
    covariance_factor: float  # multiply RegistrationConfig.covariance_scale by this against it


def registration_dsm(
    dsm: Raster,
    read_points: Callable[[], np.ndarray] | None,
    origin: np.ndarray,
    voxel_m: float,
    bounds_local: Bounds | None = None,
) -> RegistrationDsm:
    """The DSM to register against: ``dsm`` itself, unless its pixels are coarser than the target
    ``voxel_m`` and there are airborne points (``read_points()``: local frame, called only then):
    then those points gridded by ``nearest_dsm`` at the voxel over ``bounds_local``, with the
    covariance factor their spacing needs. (A 1 m highest-return DSM of 2 points/m² against the
    same points gridded so at 0.5 m: each node registered from its true pose ends 0.22 m against
    0.13 m from it, median; docs/notes/vehicle-to-map.md.)"""
    points_local = read_points() if read_points is not None and max(dsm.resolution) > voxel_m else None
    if points_local is None or len(points_local) == 0:
        return RegistrationDsm(dsm, False, None, 1.0)
    spacing = point_spacing(points_local)
    raster = nearest_dsm(points_local, origin, dsm.crs, voxel_m, bounds_local, max_distance_m=1.5 * spacing)
    return RegistrationDsm(raster, True, spacing, points_covariance_factor(spacing))


def build_dsm_target(
    raster: Raster,
    origin: np.ndarray,
    bounds_local: Bounds | None,
    cfg: RegistrationConfig,
    with_walls: bool = True,
) -> PreparedCloud:
    """The DSM surface (with walls) over ``bounds_local``, prepared once as a registration target."""
    return prepare(dsm_surface_points(raster, origin, bounds_local, with_walls=with_walls), cfg, role="target")
