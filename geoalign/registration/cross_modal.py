"""Cross-modal registration: a georeferenced point cloud (mobile mapping, a car's submap) against
aerial data (a DSM GeoTIFF or airborne points). The library behind ``geoalign register``.

The two views share mainly the terrain, and what one sees above it the other sees from another
side (walls against roofs), so:

1. the target form and the voxel sizes come from the data's own density (``point_spacing``):
   dense airborne points (≤ ``dense_spacing_m``) are a target as they are, sparser ones are
   gridded into a DSM (each ``sparse_cell_m`` cell the height of its nearest point) that gets
   walls (``dsm_target.py``), like a DSM GeoTIFF;
2. the vertical offset comes first, from the ground: the median height difference of the
   source's ground to the DSM under it (vertical datums and geoids differ by metres);
3. the coarse search (``coarse.py``) finds x, y, yaw within ±5 m / ±3° of the start;
4. GICP runs ground-first (terrain only: height, roll, pitch) and then on the whole cloud with
   shrinking correspondence distances, from the start and from the coarse result; a candidate
   replaces another only if it fits the whole cloud better (accept-if-better).

The covariance is GICP's Hessian scaled by ``CROSS_MODAL_COVARIANCE_SCALE``, calibrated on real
data (docs/notes/registration.md); the pipeline's ``RegistrationConfig`` defaults are untouched.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyproj
from affine import Affine
from scipy import ndimage

from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster, crs_string
from geoalign.registration.coarse import CoarseConfig, CoarseResult, coarse_search, correction_matrix
from geoalign.registration.config import RegistrationConfig
from geoalign.registration.cross_modal_io import (
    RASTER_SUFFIXES,
    cloud_in,
    lonlat_of,
    metric_horizontal,
    read_cloud,
    read_dsm,
    working_crs,
)
from geoalign.registration.dsm_target import dsm_surface_points, nearest_dsm, point_spacing
from geoalign.registration.gicp import PreparedCloud, RegistrationResult, prepare, register

# s of Σ = s·H⁻¹ for this path: the median (x, y, yaw) NEES matched to χ²₃'s over 24 known
# perturbations of real data (AHN4 tile vs its DSM and its points, the real scan pair vs points
# and vs its DSM): s = 79.6, mean NEES 3.27 against χ²₃'s 3 (with the pipeline's 150: 1.73);
# bench/experiments/cross_modal_nees.py, docs/notes/registration.md
CROSS_MODAL_COVARIANCE_SCALE = 80.0


@dataclass(frozen=True)
class CrossModalConfig:
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    covariance_scale: float = CROSS_MODAL_COVARIANCE_SCALE
    dense_spacing_m: float = 0.35  # airborne points this dense are a target as they are, even for a car
    sparse_cell_m: float = 0.5  # sparser ones are gridded at this cell (the nearest point's height)
    min_voxel_m: float = 0.2  # voxels: twice each cloud's own spacing, within these bounds
    max_voxel_m: float = 0.5
    correspondence_m: tuple[float, ...] = (2.0, 1.0, 0.5)  # GICP stages on the whole cloud
    # ground: within ground_tol_m of the lowest point within ground_window_m. Small, so hills keep
    # their ground (the 4_6_crop tile rises 19 m over 61 m: a 20 m window left 77 of 12k points);
    # flat roofs wider than it count too, which the height offset and ground-first GICP tolerate:
    # both views see them
    ground_window_m: float = 6.0
    ground_tol_m: float = 0.4
    max_plane_rmse_m: float = 0.5  # other epochs: parked cars, trees, new street furniture
    min_inlier_ratio: float = 0.3
    margin_m: float = 15.0  # target crop beyond the source's extent
    # a DSM target gets walls when this share of the source's surface is vertical (car scans
    # 0.53 on the real scan pair, the AHN4 tile 0.24 with its trees; walls biased that airborne
    # source by 0.3 m / 0.5°)
    min_vertical_share: float = 0.35


@dataclass(frozen=True)
class CrossModalResult:
    """The correction to apply to the source (map frame, rotation about its centroid)."""

    T_correction: np.ndarray  # 4x4 in the working frame, local (minus ``origin``)
    origin: np.ndarray  # (3,) the local frame's origin in the working CRS
    centre: np.ndarray  # (3,) the source centroid, local frame
    dx_m: float
    dy_m: float
    dz_m: float
    dyaw_deg: float
    sigma_x_m: float
    sigma_y_m: float
    sigma_yaw_deg: float
    covariance_xy_yaw: np.ndarray  # 3x3 (x, y, yaw rad) at the centroid
    accepted: bool
    reason: str
    work_crs: str
    target_form: str  # "dsm" | "points"
    source_spacing_m: float
    target_spacing_m: float
    voxel_m: float
    start: str  # which candidate won: "init" | "coarse"
    coarse: CoarseResult | None
    registration: RegistrationResult
    notes: tuple[str, ...] = ()

    def as_json(self) -> dict[str, float | bool | str]:
        """The command's ``--json`` object."""
        return {
            "dx_m": round(self.dx_m, 4),
            "dy_m": round(self.dy_m, 4),
            "dz_m": round(self.dz_m, 4),
            "dyaw_deg": round(self.dyaw_deg, 5),
            "sigma_x_m": round(self.sigma_x_m, 4),
            "sigma_y_m": round(self.sigma_y_m, 4),
            "sigma_yaw_deg": round(self.sigma_yaw_deg, 5),
            "accepted": self.accepted,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class Target:
    """The aerial data as a registration target, in the local frame."""

    form: str  # "dsm" (surface with walls) | "points"
    points: np.ndarray  # (N,3) local
    ground: np.ndarray  # (M,3) local, the target's terrain
    dsm: Raster  # map coordinates: the coarse search and the vertical offset read it
    spacing_m: float


def ground_mask(xyz: np.ndarray, window_m: float, tol_m: float, cell_m: float = 1.0) -> np.ndarray:
    """Points within ``tol_m`` of the lowest point within ``window_m`` (terrain, not roofs or
    canopy, where the window is wider than the buildings)."""
    ij = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / cell_m).astype(np.int64)
    shape = tuple(int(v) + 1 for v in ij.max(axis=0))
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    low = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(low, flat, xyz[:, 2])
    win = max(int(round(window_m / cell_m)), 1)
    ground = ndimage.minimum_filter(low.reshape(shape), size=win, mode="nearest").ravel()
    return xyz[:, 2] <= ground[flat] + tol_m


def vertical_share(points_local: np.ndarray, voxel_m: float = 0.5) -> float:
    """Share of the cloud's surface (voxelized) whose normal is within 15° of horizontal: walls,
    poles, car sides. A car's scan has much of it, an airborne one little."""
    cloud = prepare(points_local, RegistrationConfig(source_voxel_m=voxel_m, target_voxel_m=voxel_m))
    if not len(cloud):
        return 0.0
    return float(np.mean(np.abs(cloud.normals[:, 2]) < np.sin(np.radians(15.0))))


def rasterize_highest(points_local: np.ndarray, origin: np.ndarray, cell_m: float, crs: str) -> Raster:
    """A north-up DSM (map coordinates) of the highest point per cell; NaN where none."""
    lo = np.floor(points_local[:, :2].min(axis=0) / cell_m) * cell_m
    hi = np.ceil(points_local[:, :2].max(axis=0) / cell_m) * cell_m + cell_m
    w, h = int(round((hi[0] - lo[0]) / cell_m)), int(round((hi[1] - lo[1]) / cell_m))
    col = np.floor((points_local[:, 0] - lo[0]) / cell_m).astype(np.int64)
    row = h - 1 - np.floor((points_local[:, 1] - lo[1]) / cell_m).astype(np.int64)
    flat = np.full(h * w, -np.inf)
    np.maximum.at(flat, row * w + col, points_local[:, 2] + origin[2])
    flat[np.isneginf(flat)] = np.nan
    transform = Affine(cell_m, 0.0, lo[0] + origin[0], 0.0, -cell_m, hi[1] + origin[1])
    return Raster(flat.reshape(1, h, w).astype(np.float32), transform, crs, float("nan"), ("dsm",))


def target_from_points(
    points_local: np.ndarray,
    origin: np.ndarray,
    crs: str,
    cfg: CrossModalConfig,
    classes: np.ndarray | None = None,
    with_walls: bool = True,
) -> Target:
    """Airborne points as a target: as they are, unless they are sparse and the source sees walls
    (a car): then a DSM with walls, so that the car's walls have counterparts. (Against an
    airborne-like source the points beat a DSM of them: 0.04 m against 0.19 m on 4_6_crop.)"""
    spacing = point_spacing(points_local)
    if classes is not None and (classes == 2).sum() > 100:
        ground = points_local[classes == 2]  # ASPRS ground, where the survey classified it
    else:
        ground = points_local[ground_mask(points_local, cfg.ground_window_m, cfg.ground_tol_m)]
    dsm = rasterize_highest(points_local, origin, cfg.coarse.cell_m, crs)
    if spacing <= cfg.dense_spacing_m or not with_walls:
        return Target("points", points_local, ground, dsm, spacing)
    # each cell the height of its nearest point: the highest point per cell pushes every roof out
    # by up to a cell, and its walls with it (a car's submaps against 4 points/m²: 0.38 m median
    # error with 1 m cells of the highest point, 0.08 m like this; docs/notes/registration.md)
    gridded = nearest_dsm(points_local, origin, crs, cfg.sparse_cell_m, max_distance_m=1.5 * spacing)
    surface = dsm_surface_points(gridded, origin, with_walls=with_walls)
    return Target("dsm", surface, ground, dsm, cfg.sparse_cell_m)  # spacing: one pixel, as a DSM's


def target_from_dsm(
    raster: Raster,
    origin: np.ndarray,
    bounds_local: tuple[float, float, float, float],
    with_walls: bool = True,
    cfg: CrossModalConfig | None = None,
) -> Target:
    """A DSM as a target, cropped to ``bounds_local``: its surface, with walls at height steps for
    a source that sees walls (an airborne source's roof edges would be pulled onto them)."""
    xmin, ymin, xmax, ymax = bounds_local
    crop = raster.crop(xmin + origin[0], ymin + origin[1], xmax + origin[0], ymax + origin[1])
    if not np.isfinite(crop.data[0]).any():
        raise GeoalignError("the DSM holds no data under the source")
    points = dsm_surface_points(crop, origin, with_walls=with_walls)
    surface = dsm_surface_points(crop, origin, with_walls=False)
    cfg = cfg or CrossModalConfig()
    ground = surface[ground_mask(surface, cfg.ground_window_m, cfg.ground_tol_m)]
    return Target("dsm", points, ground, crop, float(max(crop.resolution)))


def register_points(
    source_local: np.ndarray,
    target: Target,
    origin: np.ndarray,
    T_init: np.ndarray,
    cfg: CrossModalConfig,
    source_classes: np.ndarray | None = None,
) -> tuple[np.ndarray, RegistrationResult, CoarseResult | None, str, float, list[str]]:
    """The correction (4x4, local) that aligns ``source_local`` with ``target`` from ``T_init``,
    its final registration, the coarse result, the winning start, the voxel and notes."""
    notes: list[str] = []
    voxel = _voxel(point_spacing(source_local), cfg)
    reg = RegistrationConfig(
        source_voxel_m=voxel,
        # a DSM's: one pixel (its wall points thinned to one per pixel column and 0.5 m of height);
        # half a pixel keeps every wall point: the scan pair against its DSM, 3 offsets, gave
        # 0.18-0.25 m / 0.24-0.32° yaw, against 0.20-0.22 m / 0.20-0.27° with one pixel
        target_voxel_m=_voxel(target.spacing_m, cfg) if target.form == "points" else target.spacing_m,
        covariance_scale=cfg.covariance_scale,
        max_plane_rmse_m=cfg.max_plane_rmse_m,
        min_inlier_ratio=cfg.min_inlier_ratio,
        max_jump_m=max(cfg.correspondence_m) + 0.5,
        max_jump_deg=cfg.coarse.search_yaw_deg + 2.0,
    )
    if source_classes is not None and (source_classes == 2).sum() > 100:
        src_ground = source_local[source_classes == 2]
    else:
        src_ground = source_local[ground_mask(source_local, cfg.ground_window_m, cfg.ground_tol_m)]
    T0 = np.asarray(T_init, dtype=np.float64).copy()
    dz = _vertical_offset(src_ground, target.dsm, origin, T0)
    if dz is None:
        notes.append("no DSM height under the source's ground: no vertical offset taken")
    else:
        T0[2, 3] += dz
    source = prepare(source_local, reg)
    target_cloud = prepare(target.points, reg, role="target")
    ground_pair = (prepare(src_ground, reg), prepare(target.ground, reg, role="target"))
    starts = {"init": T0}
    coarse = coarse_search(_moved(source_local, T0), target.dsm, origin, cfg.coarse)
    if coarse.accepted:
        starts["coarse"] = coarse.T_correction @ T0
    else:
        notes.append(f"coarse search declined: {coarse.reason}")
    best: tuple[str, RegistrationResult] | None = None
    for name, T_start in starts.items():
        res = _refine(source, target_cloud, ground_pair, T_start, reg, cfg)
        if best is None or _better(res, best[1]):
            best = (name, res)
    assert best is not None
    name, res = best
    return res.T_target_source, res, coarse, name, voxel, notes


def _voxel(spacing_m: float, cfg: CrossModalConfig) -> float:
    """Twice a cloud's point spacing, within the config's bounds: each voxel then averages a few
    points, and no finer than the data."""
    return float(np.clip(2 * spacing_m, cfg.min_voxel_m, cfg.max_voxel_m))


def _refine(
    source: PreparedCloud,
    target: PreparedCloud,
    ground_pair: tuple[PreparedCloud, PreparedCloud],
    T_start: np.ndarray,
    reg: RegistrationConfig,
    cfg: CrossModalConfig,
) -> RegistrationResult:
    """Ground first (kept only if the whole cloud then fits better), then the whole cloud with
    shrinking correspondence distances."""
    first = replace(reg, max_correspondence_distance_m=cfg.correspondence_m[0])
    plain = register(source, target, T_start, first)
    g = register(ground_pair[0], ground_pair[1], T_start, first)
    if g.accepted:
        via_ground = register(source, target, g.T_target_source, first)
        if _better(via_ground, plain):
            plain = via_ground
    res = plain
    for d in cfg.correspondence_m[1:]:
        nxt = register(source, target, res.T_target_source, replace(reg, max_correspondence_distance_m=d))
        # a finer stage that oscillates ("not converged") does not undo an accepted coarser one
        if nxt.accepted or not res.accepted:
            res = nxt
    return res


def _better(a: RegistrationResult, b: RegistrationResult) -> bool:
    """Accept-if-better: accepted beats rejected, then the larger share of inliers, then the
    smaller plane RMS."""
    if a.accepted != b.accepted:
        return a.accepted
    if abs(a.inlier_ratio - b.inlier_ratio) > 0.01:
        return a.inlier_ratio > b.inlier_ratio
    return bool(np.nan_to_num(a.plane_rmse_m, nan=9.0) < np.nan_to_num(b.plane_rmse_m, nan=9.0))


def _moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _vertical_offset(ground_local: np.ndarray, dsm: Raster, origin: np.ndarray, T: np.ndarray) -> float | None:
    """The vertical offset: the median of the lower half of (DSM height − source ground height) at
    the source's ground points placed at ``T``; None with fewer than 50 of them on DSM data."""
    if not len(ground_local):
        return None
    g = _moved(ground_local, T)
    z = dsm.sample(g[:, 0] + origin[0], g[:, 1] + origin[1], order=0) - origin[2]
    ok = np.isfinite(z)
    if ok.sum() < 50:
        return None
    # the DSM is the highest return per cell: over ground the source sees under trees and cars
    # it is too high, never too low, so the lower half of the differences holds the terrain
    d = np.sort(z[ok] - g[ok, 2])
    return float(np.median(d[: max(len(d) // 2, 1)]))


def register_cloud(
    source_path: Path,
    target_path: Path,
    *,
    source_crs: str | None = None,
    init: tuple[float, float, float] = (0.0, 0.0, 0.0),
    cfg: CrossModalConfig | None = None,
) -> CrossModalResult:
    """Register the point cloud at ``source_path`` to the DSM GeoTIFF or airborne points at
    ``target_path``. ``init`` is the starting guess (dx, dy m, dyaw deg) of the correction, about
    the source's centroid; ``source_crs`` names the CRS of every input without a CRS record."""
    cfg = cfg or CrossModalConfig()
    notes: list[str] = []
    cloud = read_cloud(Path(source_path), source_crs)
    is_raster = Path(target_path).suffix.lower() in RASTER_SUFFIXES
    if is_raster:
        raster = read_dsm(Path(target_path), source_crs)
        target_crs = pyproj.CRS.from_user_input(raster.crs)
        if not metric_horizontal(target_crs):
            raise GeoalignError(
                f"{target_path}: DSM in {target_crs.name}: a DSM target must be in a projected CRS in metres "
                "(reproject it, e.g. gdalwarp -t_srs EPSG:<UTM zone>)"
            )
        work = working_crs(target_crs, (0.0, 0.0))
        tgt_xyz = None
    else:
        tcloud = read_cloud(Path(target_path), source_crs)
        work = working_crs(tcloud.crs, lonlat_of(tcloud.xyz, tcloud.crs))
        tgt_xyz, note = cloud_in(tcloud, work)
        if note:
            notes.append(note)
    src_xyz, note = cloud_in(cloud, work)
    if note:
        notes.append(note)
    if not pyproj.CRS.from_user_input(cloud.crs).equals(work, ignore_axis_order=True):
        notes.append(f"source reprojected from {cloud.crs.name} to {work.name}")
    origin = np.floor(np.r_[src_xyz[:, :2].mean(axis=0), np.median(src_xyz[:, 2])])
    src = src_xyz - origin
    lo, hi = src[:, :2].min(axis=0) - cfg.margin_m, src[:, :2].max(axis=0) + cfg.margin_m
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    share = vertical_share(src)
    walls = share >= cfg.min_vertical_share
    notes.append(f"source vertical share {share:.2f}: DSM target {'with' if walls else 'without'} walls")
    if is_raster:
        try:
            target = target_from_dsm(raster, origin, bounds, with_walls=walls, cfg=cfg)
        except GeoalignError as exc:
            raise GeoalignError(f"{target_path}: does not cover the source ({exc})") from exc
    else:
        assert tgt_xyz is not None
        t = tgt_xyz - origin
        inside = (t[:, 0] >= lo[0]) & (t[:, 0] <= hi[0]) & (t[:, 1] >= lo[1]) & (t[:, 1] <= hi[1])
        if inside.sum() < 100:
            raise GeoalignError(f"{target_path}: fewer than 100 points within {cfg.margin_m:g} m of the source")
        classes = tcloud.classification[inside] if tcloud.classification is not None else None
        target = target_from_points(t[inside], origin, crs_string(work), cfg, classes, with_walls=walls)
    return solve(src, target, origin, init, cfg, crs_string(work), cloud.classification, notes)


def solve(
    source_local: np.ndarray,
    target: Target,
    origin: np.ndarray,
    init: tuple[float, float, float],
    cfg: CrossModalConfig,
    work_crs: str,
    source_classes: np.ndarray | None = None,
    notes: list[str] | None = None,
) -> CrossModalResult:
    """``register_points`` from the ``init`` guess (dx, dy, dyaw deg about the centroid), as a result."""
    notes = list(notes or [])
    centre = np.r_[source_local[:, :2].mean(axis=0), source_local[:, 2].mean()]
    T_init = correction_matrix(init[0], init[1], np.radians(init[2]), centre)
    T, res, coarse, start, voxel, more = register_points(source_local, target, origin, T_init, cfg, source_classes)
    notes += more
    moved = T[:3, :3] @ centre + T[:3, 3] - centre
    yaw = float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
    cov = res.covariance_at_center[np.ix_([3, 4, 2], [3, 4, 2])]
    sig = np.sqrt(np.diag(cov))
    return CrossModalResult(
        T_correction=T,
        origin=origin,
        centre=centre,
        dx_m=float(moved[0]),
        dy_m=float(moved[1]),
        dz_m=float(moved[2]),
        dyaw_deg=yaw,
        sigma_x_m=float(sig[0]),
        sigma_y_m=float(sig[1]),
        sigma_yaw_deg=float(np.degrees(sig[2])),
        covariance_xy_yaw=cov,
        accepted=res.accepted,
        reason=res.reason,
        work_crs=work_crs,
        target_form=target.form,
        source_spacing_m=point_spacing(source_local),
        target_spacing_m=target.spacing_m,
        voxel_m=voxel,
        start=start,
        coarse=coarse,
        registration=res,
        notes=tuple(notes),
    )
