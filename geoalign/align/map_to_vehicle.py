"""Map-to-vehicle alignment: warp the aerial map into the frame of the vehicle map.

The DSM and the vehicle LiDAR map are cut into ``tile_m`` tiles. Per tile, GICP registers the
DSM's points (with walls, and only where the vehicle saw anything) to the vehicle points over a
window ``window_tiles`` tiles wide centred on the tile: a rigid K̂ that carries the aerial map
onto the vehicle map there (neighbouring windows overlap: a tile alone is too often one wall or
bare road). A gtsam graph with one Pose3 per
tile fuses them: the unary factor K̂ (robust), an identity-deformation BetweenFactorPose3 to each
4-neighbour, and a weak identity prior so tiles without data are held by their neighbours.

Tile i's variable is the pose ``Y_i = K_i · C_i`` of its centre frame ``C_i`` after the warp
(``K_i`` the tile's transform in the local frame). If two tiles move rigidly together,
``Y_i⁻¹ Y_j = C_i⁻¹ C_j``: that is the between factor's measurement, and its error is the
difference of the two transforms seen at tile j's centre (translation in m, rotation in rad).
The solved transforms are blended bilinearly between tile centres into one smooth displacement
field (``DisplacementField``): continuous everywhere, so the warped rasters have no seams.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from geoalign.align.coarse_start import CoarseStartConfig
from geoalign.align.orthophoto import OrthophotoConfig
from geoalign.align.vehicle_map import VehicleMapConfig
from geoalign.displacement import DisplacementField
from geoalign.errors import GeoalignError
from geoalign.geometry import invert, yaw_of
from geoalign.graph.solve import optimize
from geoalign.io.raster import Raster
from geoalign.parallel import Executor, ExecutorConfig, Shared, run_ordered, using
from geoalign.parallel.executor import chunks
from geoalign.progress import NullProgress, Progress
from geoalign.registration import RegistrationConfig, RegistrationResult, prepare, register
from geoalign.registration.dsm_target import dsm_surface_points


@dataclass(frozen=True)
class MapToVehicleConfig:
    tile_m: float = 32.0
    vehicle_map: VehicleMapConfig = field(default_factory=VehicleMapConfig)
    # The jump gate of vehicle-to-map (misregistration <= ~1.5 m plus the GNSS bias left in the
    # self-consistent frame). A 32 m tile holds canopy and clutter a 1 s submap does not: its
    # point-to-plane RMS is 0.3-0.5 m when aligned (tiny: 0.3 rejected half the good tiles). A flat
    # tile's weak directions say "did not move", not "is right": inflated 100x (sigma x10) so
    # neighbours fill them (tiny: residual 0.160 -> 0.089 m).
    registration: RegistrationConfig = field(
        default_factory=lambda: RegistrationConfig(max_jump_m=3.0, max_plane_rmse_m=0.6, weak_inflation=100.0)
    )
    # a wide coarse search first (align/coarse_start.py): tiles start from the voted offset, so
    # a vehicle map 2-5 m off the DSM is still inside GICP's basin
    coarse: CoarseStartConfig = field(default_factory=lambda: CoarseStartConfig(every=1))
    # the orthophoto's own misregistration is not the DSM's: it is aligned to the drives' frame by
    # the road markings the LiDAR sees (align/orthophoto.py), not warped by the DSM's field
    orthophoto: OrthophotoConfig = field(default_factory=OrthophotoConfig)
    # each tile is registered over a window this many tiles wide around its centre (DSM and vehicle
    # points), not over the tile alone: a 32 m tile is often bare road or one wall, its yaw poorly
    # held (0.2-0.5 deg against a truth-placed vehicle map) and its xy errors 0.1-0.2 m; a 64 m
    # window holds crossings and buildings on both sides. tiny seeds 0-10 (docs/notes/
    # map-to-vehicle-seeds.md): worst 0.217 -> 0.178 m, median 0.096 -> 0.088 m; 1.5 and 3 did worse;
    # hard seeds 0, 4, 7: 0.239 / 0.289 / 0.160 -> 0.205 / 0.209 / 0.214 m (7 loses: clutter in windows)
    window_tiles: float = 2.0
    target_margin_m: float = 4.0  # vehicle points this far beyond the window: room to slide
    mask_voxel_m: float = 2.0  # DSM points only in (dilated) voxels the vehicle map occupies
    min_source_points: int = 300  # fewer DSM points under the vehicle's view: "too little data"
    # between 4-neighbours, at the neighbour's centre. The self-consistent frame bends with the
    # GNSS bias of the runs that drove each street, so the field to recover varies faster than the
    # aerial misregistration alone. Residual (m) for sigma 0.05 / 0.1 / 0.25 / 1.0: tiny 0.22 / 0.12 /
    # 0.09 / 0.17, demo 0.11 / 0.07 / 0.08 / 0.17 (the stage report holds the sweep)
    smoothness_sigma_m: float = 0.15
    smoothness_sigma_deg: float = 0.15
    prior_sigma_m: float = 5.0  # weak identity prior: only fixes tiles nothing else reaches
    prior_sigma_deg: float = 5.0
    huber_k: float = 3.0
    field_spacing_m: float = 4.0  # grid of the blended displacement field (tile / 8)
    max_iterations: int = 100
    stack_mb: int = 256

    def __post_init__(self) -> None:
        if not (
            self.tile_m > 0
            and self.field_spacing_m > 0
            and self.mask_voxel_m > 0
            and self.window_tiles >= 1
            and 0 <= self.target_margin_m <= self.tile_m
        ):
            raise GeoalignError(f"invalid MapToVehicleConfig: sizes must be positive ({self})")
        if not (self.smoothness_sigma_m > 0 and self.smoothness_sigma_deg > 0 and self.prior_sigma_m > 0):
            raise GeoalignError("map-to-vehicle sigmas must be positive")


@dataclass(frozen=True)
class TileGrid:
    """``rows`` x ``cols`` tiles of ``size`` m; tile (i, j) spans x0 + j·size, y0 + i·size."""

    x0: float
    y0: float
    size: float
    rows: int
    cols: int

    def __len__(self) -> int:
        return self.rows * self.cols

    def centers(self) -> np.ndarray:
        """(rows·cols, 2) tile centres, row-major (index = i·cols + j)."""
        jj, ii = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.column_stack([self.x0 + (jj.ravel() + 0.5) * self.size, self.y0 + (ii.ravel() + 0.5) * self.size])

    def index_of(self, xy: np.ndarray) -> np.ndarray:
        """Tile index of each point (N,), -1 outside the grid."""
        j = np.floor((xy[:, 0] - self.x0) / self.size).astype(np.int64)
        i = np.floor((xy[:, 1] - self.y0) / self.size).astype(np.int64)
        inside = (i >= 0) & (i < self.rows) & (j >= 0) & (j < self.cols)
        return np.where(inside, i * self.cols + j, -1)

    def neighbour_pairs(self) -> list[tuple[int, int]]:
        pairs = []
        for i in range(self.rows):
            for j in range(self.cols):
                k = i * self.cols + j
                if j + 1 < self.cols:
                    pairs.append((k, k + 1))
                if i + 1 < self.rows:
                    pairs.append((k, k + self.cols))
        return pairs


def tile_grid_over(dsm: Raster, origin: np.ndarray, vehicle_xy: np.ndarray, tile_m: float) -> TileGrid:
    """Tiles covering the DSM (local frame), anchored at its lower-left corner; the vehicle map
    must lie on it, or there is nothing to align."""
    xmin, ymin, xmax, ymax = dsm.bounds()
    x0, y0 = xmin - origin[0], ymin - origin[1]
    grid = TileGrid(x0, y0, tile_m, int(np.ceil((ymax - ymin) / tile_m)), int(np.ceil((xmax - xmin) / tile_m)))
    inside = grid.index_of(vehicle_xy) >= 0
    if not inside.any():
        lo, hi = vehicle_xy.min(0), vehicle_xy.max(0)
        raise GeoalignError(
            f"the tile grid over the DSM (local x {x0:.0f}..{x0 + grid.cols * tile_m:.0f}, "
            f"y {y0:.0f}..{y0 + grid.rows * tile_m:.0f}) does not overlap the vehicle map "
            f"(x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f}): wrong DSM or CRS?"
        )
    return grid


@dataclass(frozen=True)
class TileResult:
    index: int
    center: np.ndarray  # (3,) local frame; z = median DSM height of the tile
    n_source: int
    n_target: int
    status: str  # "accepted", "rejected", "no data"
    reason: str
    degenerate: bool
    weak_axes: str
    inlier_ratio: float
    plane_rmse_m: float
    K_center: np.ndarray  # (4,4) measured transform in the tile-centred frame (identity if none)
    covariance: np.ndarray  # (6,6) body frame of K_center, [rx ry rz tx ty tz]

    @property
    def K_local(self) -> np.ndarray:
        """The measured transform in the local frame: C·K_center·C⁻¹, C the tile centre."""
        C = _translation(self.center)
        return C @ self.K_center @ invert(C)


def register_tiles(
    dsm: Raster,
    origin: np.ndarray,
    vehicle_points: np.ndarray,
    grid: TileGrid,
    cfg: MapToVehicleConfig,
    progress: Progress | None = None,
    executor: Executor | ExecutorConfig | None = None,
    starts: np.ndarray | None = None,
) -> list[TileResult]:
    """GICP (DSM -> vehicle points, over each tile's window) for every tile of ``grid``, from
    ``starts`` (n,4,4, tile-centred; default identity); never raises on a bad tile.
    The tiles are tasks of ``executor`` (parallel/; default: in this process); the list is in
    tile order."""
    progress = progress or NullProgress()
    dsm_points = dsm_surface_points(dsm, origin, with_walls=True)
    dsm_points = dsm_points[_occupied(dsm_points, vehicle_points, cfg.mask_voxel_m)]
    src_tile = grid.index_of(dsm_points[:, :2])
    tasks = TileTasks(
        grid,
        cfg,
        dsm_points,
        vehicle_points,
        _median_heights(dsm_points[:, 2], src_tile, len(grid)),
        _group(src_tile, len(grid)),
        _group(grid.index_of(vehicle_points[:, :2]), len(grid)),
        np.tile(np.eye(4), (len(grid), 1, 1)) if starts is None else starts,
    )
    with progress.stage("map-to-vehicle GICP", len(grid)) as stage, using(executor) as ex:
        # contiguous: a chunk of empty tiles costs one task; 4 at the fewest, so that one Ray worker
        # is not paid a round trip per empty tile
        work = chunks(range(len(grid)), ex.workers, least=4)
        done = run_ordered(ex, _tiles_task, ex.share(tasks), work, lambda i, part: stage.advance(len(part)))
    return [t for part in done for t in part]


@dataclass(frozen=True)
class TileTasks:
    """What every tile registration shares, sent once per worker: both point sets and which
    points fall in which tile."""

    grid: TileGrid
    cfg: MapToVehicleConfig
    dsm_points: np.ndarray
    vehicle_points: np.ndarray
    heights: np.ndarray  # median DSM height per tile
    dsm_by_tile: list[np.ndarray]
    vehicle_by_tile: list[np.ndarray]
    starts: np.ndarray  # (n,4,4) each tile's GICP start, tile-centred frame (align/coarse_start.py)


def _tiles_task(shared: Shared[TileTasks], tiles: list[int]) -> list[TileResult]:
    t = shared.get()
    centers = t.grid.centers()
    out = []
    half = window_half_m(t.cfg)
    reach = int(np.ceil((half + t.cfg.target_margin_m) / t.grid.size - 0.5))  # in tiles, beyond tile k
    for k in tiles:
        c = np.array([centers[k, 0], centers[k, 1], t.heights[k]])
        near = _neighbourhood(t.grid, k, reach)
        source = t.dsm_points[np.concatenate([t.dsm_by_tile[n] for n in near])]
        source = source[np.all(np.abs(source[:, :2] - c[:2]) <= half, axis=1)]
        nearby = t.vehicle_points[np.concatenate([t.vehicle_by_tile[n] for n in near])]
        out.append(_register_tile(k, c, source, nearby, t.starts[k], t.cfg))
    return out


def window_half_m(cfg: MapToVehicleConfig) -> float:
    """Half the width of the square a tile is registered over (DSM points), centred on the tile."""
    return cfg.window_tiles * cfg.tile_m / 2


def _neighbourhood(grid: TileGrid, k: int, reach: int = 1) -> list[int]:
    """Tile k and the tiles up to ``reach`` rows and columns away: where its window can reach."""
    i, j = divmod(k, grid.cols)
    return [
        a * grid.cols + b
        for a in range(max(i - reach, 0), min(i + reach + 1, grid.rows))
        for b in range(max(j - reach, 0), min(j + reach + 1, grid.cols))
    ]


def _register_tile(
    k: int, c: np.ndarray, source: np.ndarray, vehicle: np.ndarray, start: np.ndarray, cfg: MapToVehicleConfig
) -> TileResult:
    half = window_half_m(cfg) + cfg.target_margin_m
    near = np.all(np.abs(vehicle[:, :2] - c[:2]) <= half, axis=1)
    target = vehicle[near]
    if len(source) < cfg.min_source_points or len(target) < cfg.min_source_points:
        return TileResult(
            k,
            c,
            len(source),
            len(target),
            "no data",
            "too little data",
            False,
            "",
            0.0,
            float("nan"),
            np.eye(4),
            np.eye(6),
        )
    r = register(
        prepare(source - c, cfg.registration),
        prepare(target - c, cfg.registration, "target"),
        start,
        cfg.registration,
    )
    return _tile_result(k, c, len(source), len(target), r)


def _tile_result(k: int, c: np.ndarray, n_src: int, n_tgt: int, r: RegistrationResult) -> TileResult:
    return TileResult(
        k,
        c,
        n_src,
        n_tgt,
        "accepted" if r.accepted else "rejected",
        r.reason,
        r.degenerate,
        ",".join(r.weak_axes),
        float(r.inlier_ratio),
        float(r.plane_rmse_m),
        r.T_target_source,
        r.covariance,
    )


def _occupied(points: np.ndarray, reference: np.ndarray, voxel: float) -> np.ndarray:
    """Mask of ``points`` in voxels of size ``voxel`` that hold a ``reference`` point or touch one."""
    ref = np.unique(np.floor(reference / voxel).astype(np.int64), axis=0)
    shifts = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T
    dilated = np.unique((ref[:, None, :] + shifts[None]).reshape(-1, 3), axis=0)
    keys = np.floor(points / voxel).astype(np.int64)
    return _rows_in(keys, dilated)


def _rows_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mask of the rows of integer array ``a`` (N,3) that occur in ``b`` (M,3)."""
    lo = np.minimum(a.min(0), b.min(0))
    span = np.maximum(a.max(0), b.max(0)) - lo + 1
    if float(np.prod(span.astype(np.float64))) >= 2.0**62:
        raise GeoalignError("point coordinates span too far for voxel keys")

    def key(v: np.ndarray) -> np.ndarray:
        v = v - lo
        return (v[:, 0] * span[1] + v[:, 1]) * span[2] + v[:, 2]

    return np.isin(key(a), key(b))


def _group(index: np.ndarray, n: int) -> list[np.ndarray]:
    order = np.argsort(index, kind="stable")
    bounds = np.searchsorted(index[order], np.arange(n + 1))
    return [order[bounds[k] : bounds[k + 1]] for k in range(n)]


def _median_heights(z: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    fallback = float(np.median(z)) if len(z) else 0.0
    out = np.full(n, fallback)
    for k, rows in enumerate(_group(index, n)):
        if len(rows):
            out[k] = float(np.median(z[rows]))
    return out


def _translation(c: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = c
    return T


def tile_key(k: int) -> int:
    """The gtsam key of tile k's variable ``Y_k``."""
    return gtsam.symbol("t", k)


def solve_tile_graph(
    grid: TileGrid,
    tiles: list[TileResult],
    cfg: MapToVehicleConfig,
    extra: gtsam.NonlinearFactorGraph | None = None,
) -> np.ndarray:
    """Solved transforms K_i (N,4,4) in the local frame (aerial point -> vehicle-map point);
    ``extra``: more factors on the tiles' variables (``tile_key``), for experiments."""
    C = np.array([_translation(t.center) for t in tiles])
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    weak = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[np.deg2rad(cfg.prior_sigma_deg)] * 3, [cfg.prior_sigma_m] * 3])
    smooth = gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[[np.deg2rad(cfg.smoothness_sigma_deg)] * 3, [cfg.smoothness_sigma_m] * 3]
    )
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k)
    for t in tiles:
        Ck = gtsam.Pose3(C[t.index])
        initial.insert(tile_key(t.index), Ck)
        graph.add(gtsam.PriorFactorPose3(tile_key(t.index), Ck, weak))
        if t.status == "accepted":
            model = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Covariance(t.covariance))
            graph.add(gtsam.PriorFactorPose3(tile_key(t.index), gtsam.Pose3(C[t.index] @ t.K_center), model))
    for a, b in grid.neighbour_pairs():
        graph.add(gtsam.BetweenFactorPose3(tile_key(a), tile_key(b), gtsam.Pose3(invert(C[a]) @ C[b]), smooth))
    if extra is not None:
        graph.push_back(extra)
    values = optimize(graph, initial, cfg.max_iterations, cfg.stack_mb)
    return np.array([values.atPose3(tile_key(t.index)).matrix() @ invert(C[t.index]) for t in tiles])


def blended_displacement(grid: TileGrid, K: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """d(p) = Σ w_k (K_k p − p) (N,3): bilinear weights over the four nearest tile centres."""
    u = np.clip((xyz[:, 0] - grid.x0) / grid.size - 0.5, 0.0, grid.cols - 1.0)
    v = np.clip((xyz[:, 1] - grid.y0) / grid.size - 0.5, 0.0, grid.rows - 1.0)
    j0 = np.minimum(np.floor(u).astype(np.int64), max(grid.cols - 2, 0))
    i0 = np.minimum(np.floor(v).astype(np.int64), max(grid.rows - 2, 0))
    fu, fv = u - j0, v - i0
    d = np.zeros_like(xyz, dtype=np.float64)
    for di, dj, w in ((0, 0, (1 - fv) * (1 - fu)), (0, 1, (1 - fv) * fu), (1, 0, fv * (1 - fu)), (1, 1, fv * fu)):
        i, j = np.minimum(i0 + di, grid.rows - 1), np.minimum(j0 + dj, grid.cols - 1)
        Kk = K[i * grid.cols + j]
        moved = np.einsum("nij,nj->ni", Kk[:, :3, :3], xyz) + Kk[:, :3, 3]
        d += w[:, None] * (moved - xyz)
    return d


def warp_field(grid: TileGrid, K: np.ndarray, dsm: Raster, origin: np.ndarray, spacing: float) -> DisplacementField:
    """The blended tile transforms sampled every ``spacing`` m over the grid, evaluated at the
    DSM's height (a transform's tilt moves a roof and the ground below it differently)."""
    nx = int(np.ceil(grid.cols * grid.size / spacing)) + 1
    ny = int(np.ceil(grid.rows * grid.size / spacing)) + 1
    gx, gy = np.meshgrid(grid.x0 + spacing * np.arange(nx), grid.y0 + spacing * np.arange(ny))
    z = dsm.sample(gx.ravel() + origin[0], gy.ravel() + origin[1]) - origin[2]
    z = np.where(np.isfinite(z), z, np.nanmedian(z) if np.isfinite(z).any() else 0.0)
    d = blended_displacement(grid, K, np.column_stack([gx.ravel(), gy.ravel(), z]))
    return DisplacementField(grid.x0, grid.y0, spacing, d.T.reshape(3, ny, nx))


def tile_corrections(K: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(N,4): dx, dy, dz (m) at each tile centre and dyaw (rad) of the transforms ``K``."""
    moved = np.einsum("nij,nj->ni", K[:, :3, :3], centers) + K[:, :3, 3]
    return np.column_stack([moved - centers, yaw_of(K)])


def border_steps(
    grid: TileGrid, K: np.ndarray, field: DisplacementField, pixel_m: float, every_m: float = 1.0
) -> tuple[float, float]:
    """Steps at the interior tile borders: (max |d(b+) - d(b-)| of the warp field one DSM pixel
    apart, max |K_a b - K_b b| of a per-tile warp without blending — the seam blending removes)."""
    xy, a, b = [], [], []
    s = np.arange(every_m / 2, grid.size, every_m)
    for ka, kb in grid.neighbour_pairs():
        ia, ja = divmod(ka, grid.cols)
        horizontal = kb == ka + 1  # the border between them is vertical (constant x)
        if horizontal:
            pts = np.column_stack([np.full(len(s), grid.x0 + (ja + 1) * grid.size), grid.y0 + ia * grid.size + s])
        else:
            pts = np.column_stack([grid.x0 + ja * grid.size + s, np.full(len(s), grid.y0 + (ia + 1) * grid.size)])
        xy.append(pts)
        a += [ka] * len(s)
        b += [kb] * len(s)
    if not xy:
        return 0.0, 0.0
    p = np.vstack(xy)
    normal = np.where((np.array(b) == np.array(a) + 1)[:, None], [[1.0, 0.0]], [[0.0, 1.0]])
    half = normal * pixel_m / 2
    blended = np.linalg.norm(field.displacement(p + half) - field.displacement(p - half), axis=1)
    p3 = np.column_stack([p, np.zeros(len(p))])
    Ka, Kb = K[np.array(a)], K[np.array(b)]
    seam = np.linalg.norm(
        np.einsum("nij,nj->ni", Ka[:, :3, :3] - Kb[:, :3, :3], p3) + Ka[:, :3, 3] - Kb[:, :3, 3], axis=1
    )
    return float(blended.max()), float(seam.max())
