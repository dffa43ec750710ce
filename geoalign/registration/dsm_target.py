"""The DSM as a registration target: a 2.5D surface with vertical faces at height steps.

An airborne DSM sees roofs and ground but almost no walls, while a car's LiDAR sees mostly walls.
Registering one to the other then pulls the walls onto roof edges. So the target gets points down
every height step between neighbouring pixels, placed on the boundary between them: the walls have
counterparts. ``dsm_points_in_bounds`` crops the raw airborne points so both targets can be
compared (bench/bench_registration.py).
"""

from __future__ import annotations

import numpy as np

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


def build_dsm_target(
    raster: Raster,
    origin: np.ndarray,
    bounds_local: Bounds | None,
    cfg: RegistrationConfig,
    with_walls: bool = True,
) -> PreparedCloud:
    """The DSM surface (with walls) over ``bounds_local``, prepared once as a registration target."""
    return prepare(dsm_surface_points(raster, origin, bounds_local, with_walls=with_walls), cfg, role="target")
