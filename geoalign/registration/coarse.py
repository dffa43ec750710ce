"""Coarse search: a wide x, y, yaw start for GICP from correlating rasters of what both views see.

A car's LiDAR sees the ground, walls and the lower part of trees; an airborne DSM sees the ground,
roofs and canopy tops. What they share, rasterized on one grid about the source's centroid:

- **height above local ground** (clipped): ~0 on streets in both, high at the car's walls and at
  the DSM's buildings just behind them;
- **height steps**: the DSM's steps between neighbouring pixels (building outlines, widened by one
  cell) against the car's wall footprint (cells whose points span a tall vertical extent).

For every yaw in ``±search_yaw_deg`` the rotated source rasters are correlated with the DSM crop
by FFT, as a masked normalized cross-correlation (Padfield 2012): cells the source did not see
and NaN pixels of the DSM take no part, so holes and roofs the car cannot see do not bias the
score. The peak is refined to sub-cell (and sub-step in yaw) by parabolas, and the result is
declined when it is not distinctive: a straight street without cross features has a ridge of
equal scores along it, not a peak.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
from scipy import ndimage

from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster

_VAR_FLOOR = {"height": 0.25**2, "step": 0.05**2}  # per-cell variance floors (channel units²)


@dataclass(frozen=True)
class CoarseConfig:
    search_m: float = 5.0  # translation search half-width
    search_yaw_deg: float = 3.0  # yaw search half-width
    yaw_step_deg: float = 0.5
    cell_m: float = 0.5  # raster cell of the search
    # distinctiveness gate: the peak's score over the best score farther than peak_exclusion_m
    # from it (any yaw); a corridor's ridge gives 1.00, the tiny world's 60 m submaps 1.05-1.35
    min_peak_ratio: float = 1.1
    peak_exclusion_m: float = 1.5
    min_score: float = 0.2  # the peak's correlation (mean of the two channels' NCC)
    min_points: int = 500  # a source with fewer points is declined
    min_cells: int = 200  # ... and one that covers fewer grid cells
    max_radius_m: float = 100.0  # source points farther from its centroid are left out
    ground_window_m: float = 8.0  # source ground: lowest point within this window
    dsm_ground_window_m: float = 40.0  # DSM ground: opening with this window (wider than buildings)
    height_cap_m: float = 8.0  # heights above ground are clipped here (the car sees walls low)
    min_step_m: float = 0.5  # DSM steps below this are no edge
    min_extent_m: float = 1.5  # source cells spanning less vertically are no wall
    min_overlap: float = 0.5  # a shift must overlap this share of the source cells
    # weights of the channels' NCC in the score: (height above ground, height steps); the steps
    # give the sharp peak, the heights the broad context
    channel_weights: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        if not (self.search_m >= 0 and self.search_yaw_deg >= 0 and self.yaw_step_deg > 0 and self.cell_m > 0):
            raise GeoalignError(
                "CoarseConfig needs search_m >= 0, search_yaw_deg >= 0, yaw_step_deg > 0 and cell_m > 0, got "
                f"{self.search_m}, {self.search_yaw_deg}, {self.yaw_step_deg}, {self.cell_m}"
            )
        if not (self.min_peak_ratio >= 1 and 0 < self.min_overlap <= 1 and self.peak_exclusion_m > 0):
            raise GeoalignError(
                "CoarseConfig needs min_peak_ratio >= 1, 0 < min_overlap <= 1 and peak_exclusion_m > 0, got "
                f"{self.min_peak_ratio}, {self.min_overlap}, {self.peak_exclusion_m}"
            )


@dataclass(frozen=True)
class CoarseResult:
    # 4x4, local frame: apply as T_correction @ (source placed at start); rotation about the
    # source's xy centroid (``centre``)
    T_correction: np.ndarray
    dx_m: float
    dy_m: float
    dyaw_deg: float
    score: float  # correlation at the peak (mean masked NCC of the channels)
    peak_ratio: float  # score / best score farther than peak_exclusion_m (inf: none positive)
    accepted: bool
    reason: str  # "" when accepted
    centre: np.ndarray  # (3,) the source's xy centroid (z = 0), local frame
    second_offset_m: float = float("nan")  # distance of the runner-up peak from the best one


def correction_matrix(dx: float, dy: float, dyaw_rad: float, centre: np.ndarray) -> np.ndarray:
    """4x4: rotate by ``dyaw_rad`` about ``centre`` (x, y), then translate by (dx, dy)."""
    c, s = np.cos(dyaw_rad), np.sin(dyaw_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    cx, cy = float(centre[0]), float(centre[1])
    T[0, 3] = cx + dx - (c * cx - s * cy)
    T[1, 3] = cy + dy - (s * cx + c * cy)
    return T


def coarse_search(source_local: np.ndarray, dsm: Raster, origin: np.ndarray, cfg: CoarseConfig) -> CoarseResult:
    """The x, y, yaw correction that best aligns ``source_local`` (N,3, local frame, placed at the
    start guess) with the DSM around it; declined (``accepted`` False, ``reason``) when the
    source is too small, the DSM crop is empty, or the peak is weak or not distinctive."""
    pts = np.asarray(source_local, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeoalignError(f"source points must be (N, 3), got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    centre = np.zeros(3)
    if len(pts) < cfg.min_points:
        return _declined(centre, f"too few source points ({len(pts)} < {cfg.min_points})")
    centre[:2] = pts[:, :2].mean(axis=0)
    rel = pts[:, :2] - centre[:2]
    near = np.einsum("ij,ij->i", rel, rel) <= cfg.max_radius_m**2
    pts, rel = pts[near], rel[near]
    grid_centre = _snap_to_pixels(dsm, origin, centre)
    columns = _source_columns(rel, pts[:, 2], cfg)
    radius = float(np.sqrt(np.einsum("ij,ij->i", rel, rel).max())) if len(rel) else 0.0
    half = int(np.ceil(radius / cfg.cell_m)) + 1  # template: (2 half + 1)² cells about the centre
    k = int(np.ceil(cfg.search_m / cfg.cell_m)) + 1  # shifts -k..k cells (one spare for refinement)
    half += int(np.ceil(np.hypot(*(centre[:2] - grid_centre)) / cfg.cell_m))
    dsm_grid = _dsm_channels(dsm, origin, grid_centre, half + k, cfg)
    if dsm_grid is None:
        return _declined(centre, "DSM crop around the source has no data")
    yaws = _yaw_steps(cfg)
    maps: list[np.ndarray] = []
    n_cells = 0
    for yaw in yaws:
        template = _rasterize_columns(columns, np.radians(yaw), centre[:2] - grid_centre, half, cfg)
        n_cells = max(n_cells, int(template[0].sum()))
        maps.append(_masked_ncc(template, dsm_grid, k, cfg))
    if n_cells < cfg.min_cells:
        return _declined(centre, f"source covers {n_cells} cells < {cfg.min_cells}")
    scores = np.stack(maps)  # (yaws, 2k+1, 2k+1); index [k, k] is no shift
    if not np.isfinite(scores).any():
        return _declined(centre, "no shift overlaps enough DSM data")
    return _peak(scores, yaws, k, centre, cfg)


def _declined(centre: np.ndarray, reason: str) -> CoarseResult:
    return CoarseResult(np.eye(4), 0.0, 0.0, 0.0, float("nan"), float("nan"), False, reason, centre)


def _snap_to_pixels(dsm: Raster, origin: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The DSM pixel centre nearest ``centre`` (local x, y) for a north-up DSM, so the search grid
    samples pixel centres and nearest sampling shifts nothing; ``centre`` itself otherwise."""
    t = dsm.transform
    if t.b != 0 or t.d != 0:
        return np.asarray(centre[:2], dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    row, col = dsm.xy_to_rowcol(np.array([centre[0] + o[0]]), np.array([centre[1] + o[1]]))
    x, y = dsm.rowcol_to_xy(np.round(row), np.round(col))
    return np.array([float(x[0]) - o[0], float(y[0]) - o[1]])


def _yaw_steps(cfg: CoarseConfig) -> np.ndarray:
    n = int(np.floor(cfg.search_yaw_deg / cfg.yaw_step_deg + 1e-9))
    return np.arange(-n, n + 1) * cfg.yaw_step_deg


@dataclass(frozen=True)
class _Columns:
    """The source aggregated into fine xy columns (about the centroid): each column's centre,
    its highest point above local ground, and its vertical extent."""

    xy: np.ndarray  # (M, 2)
    height: np.ndarray  # (M,) clipped height above ground of the column's highest point
    extent: np.ndarray  # (M,) max z - min z in the column


def _source_columns(rel: np.ndarray, z: np.ndarray, cfg: CoarseConfig) -> _Columns:
    """Columns of half a search cell (so rotating them loses little), with the ground taken as
    the lowest point within ``ground_window_m`` (the car sees the ground nearly everywhere)."""
    fine = cfg.cell_m / 2
    ij = np.floor(rel / fine).astype(np.int64)
    ij -= ij.min(axis=0)
    shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    zmax = np.full(shape[0] * shape[1], -np.inf)
    zmin = np.full(shape[0] * shape[1], np.inf)
    np.maximum.at(zmax, flat, z)
    np.minimum.at(zmin, flat, z)
    win = max(int(round(cfg.ground_window_m / fine)), 1)
    ground = ndimage.minimum_filter(zmin.reshape(shape), size=win, mode="nearest").ravel()
    seen = np.flatnonzero(np.isfinite(zmax))
    xy = (np.column_stack(np.unravel_index(seen, shape)) + 0.5) * fine + np.floor(rel / fine).min(axis=0) * fine
    height = np.clip(zmax[seen] - ground[seen], 0.0, cfg.height_cap_m)
    return _Columns(xy=xy, height=height, extent=zmax[seen] - zmin[seen])


def _rasterize_columns(
    cols: _Columns, yaw: float, offset: np.ndarray, half: int, cfg: CoarseConfig
) -> tuple[np.ndarray, ...]:
    """The source rotated by ``yaw`` about its centroid, on a (2 half + 1)² grid centred
    ``offset`` away from the centroid: (observed mask, height above ground, wall indicator),
    rows along +y."""
    c, s = np.cos(yaw), np.sin(yaw)
    cell, min_extent = cfg.cell_m, cfg.min_extent_m
    x = c * cols.xy[:, 0] - s * cols.xy[:, 1] + offset[0]
    y = s * cols.xy[:, 0] + c * cols.xy[:, 1] + offset[1]
    n = 2 * half + 1
    col = np.floor(x / cell + 0.5).astype(np.int64) + half
    row = np.floor(y / cell + 0.5).astype(np.int64) + half
    ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    flat = row[ok] * n + col[ok]
    height = np.full(n * n, -np.inf)
    extent = np.full(n * n, -np.inf)
    np.maximum.at(height, flat, cols.height[ok])
    np.maximum.at(extent, flat, cols.extent[ok])
    seen = np.isfinite(height)
    height[~seen] = 0.0
    wall = np.where(seen, np.clip((extent - min_extent) / 2.0, 0.0, 1.0), 0.0)
    return seen.reshape(n, n).astype(np.float64), height.reshape(n, n), wall.reshape(n, n)


@dataclass(frozen=True)
class _DsmGrid:
    """FFTs of the DSM's channels on the search grid (its mask, value and value² per channel)."""

    shape: tuple[int, int]  # FFT size
    size: int  # DSM grid cells per side
    W: np.ndarray  # FFT of the valid mask
    G: tuple[np.ndarray, ...]  # FFT of mask·g per channel
    G2: tuple[np.ndarray, ...]  # FFT of mask·g² per channel


def _dsm_channels(dsm: Raster, origin: np.ndarray, centre: np.ndarray, half: int, cfg: CoarseConfig) -> _DsmGrid | None:
    """The DSM resampled (nearest) on the (2 half + 1)² grid about ``centre``, as its two
    channels; None when that crop holds no data."""
    origin = np.asarray(origin, dtype=np.float64)
    n = 2 * half + 1
    pad = int(np.ceil(cfg.dsm_ground_window_m / cfg.cell_m / 2))  # context for the ground estimate
    m = n + 2 * pad
    offs = (np.arange(m) - half - pad) * cfg.cell_m
    X, Y = np.meshgrid(offs + centre[0] + origin[0], offs + centre[1] + origin[1])
    h = dsm.sample(X, Y, order=0)  # rows along +y, like the source's grid
    valid = np.isfinite(h)
    inner = (slice(pad, pad + n), slice(pad, pad + n))
    if not valid[inner].any():
        return None
    height = _dsm_height_above_ground(h, valid, cfg)
    step = _dsm_steps(h, cfg)
    wall = ndimage.maximum_filter(np.nan_to_num(step, nan=0.0), size=3)  # half-pixel tolerance
    wall = np.clip(wall / 2.0, 0.0, 1.0)
    v = valid[inner].astype(np.float64)
    channels = [np.where(v > 0, height[inner], 0.0), np.where(v > 0, wall[inner], 0.0)]
    shape = _fft_shape(n)
    W = _rfft(v, shape)
    G = tuple(_rfft(v * g, shape) for g in channels)
    G2 = tuple(_rfft(v * g * g, shape) for g in channels)
    return _DsmGrid(shape=shape, size=n, W=W, G=G, G2=G2)


def _dsm_height_above_ground(h: np.ndarray, valid: np.ndarray, cfg: CoarseConfig) -> np.ndarray:
    """Height above a ground taken as the DSM's grey opening over ``dsm_ground_window_m``: it
    removes buildings and trees narrower than the window and keeps the terrain's shape."""
    win = max(int(round(cfg.dsm_ground_window_m / cfg.cell_m)), 1)
    low = ndimage.minimum_filter(np.where(valid, h, np.inf), size=win, mode="nearest")
    ground = ndimage.maximum_filter(np.where(np.isfinite(low), low, -np.inf), size=win, mode="nearest")
    with np.errstate(invalid="ignore"):
        out = np.clip(h - ground, 0.0, cfg.height_cap_m)
    return np.where(valid & np.isfinite(ground), out, 0.0)


def _dsm_steps(h: np.ndarray, cfg: CoarseConfig) -> np.ndarray:
    """Per pixel, the largest height step to a 4-neighbour above ``min_step_m`` (0 below; NaN
    neighbours give none)."""
    step = np.zeros_like(h)
    with np.errstate(invalid="ignore"):
        dy = np.abs(np.diff(h, axis=0))
        dx = np.abs(np.diff(h, axis=1))
    dy = np.nan_to_num(dy, nan=0.0)
    dx = np.nan_to_num(dx, nan=0.0)
    for d, a, b in (
        (dy, (slice(None, -1), slice(None)), (slice(1, None), slice(None))),
        (dx, (slice(None), slice(None, -1)), (slice(None), slice(1, None))),
    ):
        step[a] = np.maximum(step[a], d)
        step[b] = np.maximum(step[b], d)
    return np.where(step >= cfg.min_step_m, step, 0.0)


def _rfft(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Single-precision real FFT, zero-padded to ``shape``: twice as fast as double, and its
    ~1e-7 relative error is far below the variance floors of the NCC."""
    return scipy.fft.rfft2(a.astype(np.float32), s=shape)


def _fft_shape(n: int) -> tuple[int, int]:
    p = scipy.fft.next_fast_len(n, real=True)
    return p, p


def _masked_ncc(template: tuple[np.ndarray, ...], dsm: _DsmGrid, k: int, cfg: CoarseConfig) -> np.ndarray:
    """Mean masked NCC of the channels for shifts -k..k cells (2k+1, 2k+1); NaN where the overlap
    is below ``min_overlap`` of the source's cells."""
    mask, *channels = template
    shape = dsm.shape
    lags = slice(0, 2 * k + 1)

    def corr(a_hat: np.ndarray, b_hat: np.ndarray) -> np.ndarray:
        # Σ_x a(x) b(x + s) for s = 0..2k; s = k is no shift (the DSM grid is k cells wider per side)
        return scipy.fft.irfft2(np.conj(a_hat) * b_hat, s=shape)[lags, lags].astype(np.float64)

    M = _rfft(mask, shape)
    overlap = corr(M, dsm.W)
    enough = overlap >= cfg.min_overlap * mask.sum()
    total = np.zeros((2 * k + 1, 2 * k + 1))
    o = np.maximum(overlap, 1.0)
    for i, (f, floor, weight) in enumerate(zip(channels, _VAR_FLOOR.values(), cfg.channel_weights)):
        F = _rfft(mask * f, shape)
        F2 = _rfft(mask * f * f, shape)
        sf, sg = corr(F, dsm.W), corr(M, dsm.G[i])
        sff, sgg, sfg = corr(F2, dsm.W), corr(M, dsm.G2[i]), corr(F, dsm.G[i])
        num = sfg - sf * sg / o
        vf = np.maximum(sff - sf * sf / o, 0.0) + floor * o
        vg = np.maximum(sgg - sg * sg / o, 0.0) + floor * o
        total += weight * num / np.sqrt(vf * vg)
    return np.where(enough, total / sum(cfg.channel_weights), np.nan)


def _peak(scores: np.ndarray, yaws: np.ndarray, k: int, centre: np.ndarray, cfg: CoarseConfig) -> CoarseResult:
    """The best (yaw, shift), refined by parabolas, and the distinctiveness verdict."""
    filled = np.where(np.isfinite(scores), scores, -np.inf)
    iy, ir, ic = np.unravel_index(int(np.argmax(filled)), filled.shape)
    best = float(filled[iy, ir, ic])
    # runner-up: the best score at a shift farther than peak_exclusion_m, at any yaw
    r, c = np.mgrid[0 : 2 * k + 1, 0 : 2 * k + 1]
    far = np.hypot(r - ir, c - ic) * cfg.cell_m > cfg.peak_exclusion_m
    per_shift = filled.max(axis=0)
    second = float(per_shift[far].max()) if far.any() else -np.inf
    ratio = best / second if second > 0 else float("inf")
    if far.any() and np.isfinite(second):
        jr, jc = np.unravel_index(int(np.argmax(np.where(far, per_shift, -np.inf))), per_shift.shape)
        second_offset = float(np.hypot(jr - ir, jc - ic) * cfg.cell_m)
    else:
        second_offset = float("nan")
    dr = _parabola(filled[iy, ir - 1, ic], best, filled[iy, ir + 1, ic]) if 0 < ir < 2 * k else 0.0
    dc = _parabola(filled[iy, ir, ic - 1], best, filled[iy, ir, ic + 1]) if 0 < ic < 2 * k else 0.0
    by_yaw = filled[:, ir, ic]
    dyaw = _parabola(by_yaw[iy - 1], best, by_yaw[iy + 1]) if 0 < iy < len(yaws) - 1 else 0.0
    dx = (ic - k + dc) * cfg.cell_m
    dy = (ir - k + dr) * cfg.cell_m
    yaw_deg = float(yaws[iy] + dyaw * cfg.yaw_step_deg)
    reason = ""
    if max(abs(ir - k), abs(ic - k)) * cfg.cell_m > cfg.search_m:
        reason = f"peak at the edge of the ±{cfg.search_m:g} m search"
    elif best < cfg.min_score:
        reason = f"correlation {best:.2f} < {cfg.min_score:.2f}"
    elif ratio < cfg.min_peak_ratio:
        reason = (
            f"peak not distinctive: ratio {ratio:.2f} < {cfg.min_peak_ratio:.2f} "
            f"(a second peak {second_offset:.1f} m away)"
        )
    T = correction_matrix(dx, dy, np.radians(yaw_deg), centre)
    return CoarseResult(T, float(dx), float(dy), yaw_deg, best, ratio, not reason, reason, centre, second_offset)


def _parabola(a: float, b: float, c: float) -> float:
    """Offset in [-0.5, 0.5] of the vertex of the parabola through (-1, a), (0, b), (1, c)."""
    if not (np.isfinite(a) and np.isfinite(c)):
        return 0.0
    den = a - 2 * b + c
    if den >= 0:
        return 0.0
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
