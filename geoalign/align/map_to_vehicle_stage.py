"""The map-to-vehicle stage: vehicle map -> tiles -> GICP -> tile graph -> warped aerial map, and
``aligned/map_to_vehicle/`` (dsm.tif, rgb.tif, dsm.laz, warp_field.tif, tiles.parquet,
correction_field.png, overlay.png, report.json, config.yaml, meta.json; with an orthophoto also
orthophoto_shift.tif, orthophoto_windows.parquet and orthophoto.png: its own warp).

The labels this alignment gives the localizer are the *self-consistent* poses together with the
warped rasters. The report holds what can be measured without truth; a truth ``judge``
(evaluate/truth/map_to_vehicle.py) adds the label error against the simulator's truth.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.align.coarse_start import tile_starts
from geoalign.align.map_to_vehicle import (
    MapToVehicleConfig,
    TileGrid,
    TileResult,
    border_steps,
    register_tiles,
    solve_tile_graph,
    tile_corrections,
    tile_grid_over,
    warp_field,
)
from geoalign.align.map_to_vehicle_figure import draw_map_to_vehicle
from geoalign.align.orthophoto import OrthophotoAlignment, align_orthophoto, write_orthophoto_alignment
from geoalign.align.vehicle_map import build_vehicle_map
from geoalign.align.warp import field_raster, warp_points, warp_raster
from geoalign.config import to_dict
from geoalign.displacement import DisplacementField, field_from_raster
from geoalign.graph.stage import read_trajectories
from geoalign.io.digests import digest_files
from geoalign.io.meta import AERIAL_FILES
from geoalign.io.pointcloud import read_laz, write_laz
from geoalign.io.raster import Raster, read_raster, write_raster
from geoalign.io.stage import STAGES, Judge, Stage, StageOutcome, digest_config
from geoalign.io.store import DatasetStore
from geoalign.io.tables import write_table
from geoalign.parallel import Executor, ExecutorConfig
from geoalign.progress import Progress
from geoalign.registration.dsm_target import registration_dsm
from geoalign.types import TrajectorySet

SPEC = STAGES["map-to-vehicle"]


@dataclass(frozen=True, eq=False)
class MapToVehicleResult:
    """The solved tile graph and the warp it gives, with what it was computed from."""

    poses: TrajectorySet  # the self-consistent poses: this alignment's labels
    vehicle: np.ndarray  # (N,3) the vehicle map, local frame
    dsm: Raster
    grid: TileGrid
    tiles: list[TileResult]
    K: np.ndarray  # (tiles, 4,4) solved tile corrections
    field: DisplacementField  # the per-pixel warp, aerial -> vehicle frame
    cfg: MapToVehicleConfig
    orthophoto: OrthophotoAlignment | None = None  # the orthophoto's own warp (align/orthophoto.py)


def run_map_to_vehicle_stage(
    store: DatasetStore,
    cfg: MapToVehicleConfig,
    progress: Progress,
    *,
    force: bool = False,
    judge: Judge | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> StageOutcome:
    """``executor``: where the tile registrations run (parallel/; default: in this process)."""
    read_trajectories(store)  # first: a missing graph is a clear error, not a missing file
    store.require_aerial("map-to-vehicle alignment")
    inputs = map_to_vehicle_inputs(store, cfg)
    stage = Stage(
        out=store.root / SPEC.relative,
        inputs=inputs,
        config={"map_to_vehicle": to_dict(cfg)},
        compute=lambda: align_map_to_vehicle(store, cfg, progress, executor),
        write=lambda result, tmp: write_map_to_vehicle(store, result, tmp, progress),
        store_root=store.root,
        name=SPEC.name,
    )
    return stage.run(force=force, judge=judge)


def map_to_vehicle_inputs(store: DatasetStore, cfg: MapToVehicleConfig) -> dict[str, str]:
    """The stage's freshness key: the saved graph poses, every aerial product (by content), the config."""
    aerial = [
        store.root / AERIAL_FILES[k] for k in ("dsm", "rgb", "dsm_points") if (store.root / AERIAL_FILES[k]).is_file()
    ]
    inputs = {
        "self_consistent": digest_files(
            [store.root / STAGES["graph"].relative / "poses.parquet"], store_root=store.root
        ),
        "aerial": digest_files(aerial, store_root=store.root),
        "config": digest_config(dataclasses.asdict(cfg)),
    }
    return inputs


def align_map_to_vehicle(
    store: DatasetStore,
    cfg: MapToVehicleConfig,
    progress: Progress,
    executor: Executor | ExecutorConfig | None = None,
) -> MapToVehicleResult:
    """Vehicle map -> tiles -> GICP per tile -> tile graph -> warp field."""
    sc = read_trajectories(store)
    poses = {tr.run: (tr.t, tr.T) for tr in sc}
    vehicle = build_vehicle_map(store, poses, cfg.vehicle_map, progress)
    dsm, origin = store.read_dsm(), store.origin
    grid = tile_grid_over(dsm, origin, vehicle[:, :2], cfg.tile_m)
    starts = tile_starts(dsm, origin, vehicle, grid.centers(), cfg.coarse, progress)
    # the DSM's registration form: where it is coarser than the voxel, its points gridded finer
    lo, hi = vehicle[:, :2].min(axis=0) - cfg.tile_m, vehicle[:, :2].max(axis=0) + cfg.tile_m
    airborne = store.read_dsm_points_local if store.has_dsm_points else None  # read only if needed
    source = registration_dsm(
        dsm, airborne, origin, cfg.registration.source_voxel_m, (lo[0], lo[1], hi[0], hi[1])
    ).raster
    tiles = register_tiles(source, origin, vehicle, grid, cfg, progress, executor, starts)
    K = solve_tile_graph(grid, tiles, cfg)
    field = warp_field(grid, K, dsm, origin, cfg.field_spacing_m)
    orthophoto = None
    if cfg.orthophoto.enabled and "rgb" in store.meta.aerial:
        # from the DSM's warp: the orthophoto shares much of the DSM's misregistration, and the
        # tiles follow the drives' frame closer than the orthophoto's windows can
        orthophoto = align_orthophoto(store, poses, cfg.orthophoto, progress, start=field)
    return MapToVehicleResult(sc, vehicle, dsm, grid, tiles, K, field, cfg, orthophoto)


def write_map_to_vehicle(
    store: DatasetStore, result: MapToVehicleResult, folder: Path, progress: Progress
) -> dict[str, Any]:
    _write_warped(store, result.dsm, result.field, folder, progress, result.orthophoto)
    write_raster(folder / "warp_field.tif", field_raster(result.field, store.origin, result.dsm.crs))
    write_table(folder / "tiles.parquet", tile_table(result.grid, result.tiles, result.K))
    draw_map_to_vehicle(store, result.grid, result.tiles, result.K, result.field, result.vehicle, result.dsm, folder)
    return m2v_report(result)


def _write_warped(
    store: DatasetStore,
    dsm: Raster,
    field: DisplacementField,
    out: Path,
    progress: Progress,
    orthophoto: OrthophotoAlignment | None,
) -> None:
    """The DSM and its points warped by the tile field; the orthophoto by its own warp where one
    was found (``orthophoto``), else by the DSM's."""
    origin = store.origin
    names = ["dsm"] + [k for k in ("rgb", "dsm_points") if (store.root / AERIAL_FILES[k]).is_file()]
    with progress.stage("warp aerial map", len(names)) as stage:
        write_raster(out / "dsm.tif", warp_raster(dsm, field, origin, add_dz=True))
        stage.advance()
        if "rgb" in names:
            if orthophoto is not None:
                write_orthophoto_alignment(store, orthophoto, out)
            if orthophoto is None or orthophoto.field is None:
                write_raster(out / "rgb.tif", warp_raster(store.read_rgb(), field, origin, add_dz=False))
            stage.advance()
        if "dsm_points" in names:
            xyz, crs, extra = read_laz(store.root / AERIAL_FILES["dsm_points"])
            moved = warp_points(store.to_local(xyz), field)
            write_laz(
                out / "dsm.laz", store.to_map(moved), crs or store.meta.crs, classification=extra.get("classification")
            )
            stage.advance()


def read_warp_field(store: DatasetStore) -> DisplacementField:
    """The solved warp (aerial -> vehicle frame) of a finished map-to-vehicle stage."""
    r = read_raster(store.root / SPEC.relative / "warp_field.tif")
    return field_from_raster(r.data, r.transform, (float(store.origin[0]), float(store.origin[1])))


def tile_table(grid: TileGrid, tiles: list[TileResult], K: np.ndarray) -> dict[str, np.ndarray]:
    centers = np.array([t.center for t in tiles])
    meas, solved = tile_corrections(np.array([t.K_local for t in tiles]), centers), tile_corrections(K, centers)
    cols = {
        "tile": np.arange(len(tiles)),
        "row": np.arange(len(tiles)) // grid.cols,
        "col": np.arange(len(tiles)) % grid.cols,
        "x": centers[:, 0],
        "y": centers[:, 1],
        "z": centers[:, 2],
        "status": np.array([t.status for t in tiles], dtype=object),
        "reason": np.array([t.reason for t in tiles], dtype=object),
        "degenerate": np.array([t.degenerate for t in tiles]),
        "weak_axes": np.array([t.weak_axes for t in tiles], dtype=object),
        "n_dsm_points": np.array([t.n_source for t in tiles]),
        "n_vehicle_points": np.array([t.n_target for t in tiles]),
        "inlier_ratio": np.array([t.inlier_ratio for t in tiles]),
        "plane_rmse_m": np.array([t.plane_rmse_m for t in tiles]),
        "sigma_xy_m": np.array([np.sqrt(max(np.diag(t.covariance)[3:5])) for t in tiles]),
    }
    for name, c in (("measured", meas), ("solved", solved)):
        cols.update(
            {
                f"{name}_dx_m": c[:, 0],
                f"{name}_dy_m": c[:, 1],
                f"{name}_dz_m": c[:, 2],
                f"{name}_dyaw_deg": np.rad2deg(c[:, 3]),
            }
        )
    return cols


def m2v_report(result: MapToVehicleResult) -> dict[str, Any]:
    """Tile counts and how smooth the warp is at tile borders (no truth needed)."""
    grid, tiles, K = result.grid, result.tiles, result.K
    blended, seam = border_steps(grid, K, result.field, result.dsm.resolution[0])
    status = [t.status for t in tiles]
    return {
        "tiles": len(tiles),
        "tiles_with_data": status.count("accepted"),
        "tiles_rejected": status.count("rejected"),
        "tiles_without_data": status.count("no data"),
        "tiles_degenerate": sum(1 for t in tiles if t.status == "accepted" and t.degenerate),
        "max_border_step_m": blended,
        "per_tile_warp_border_step_m": seam,
        **(result.orthophoto.report() if result.orthophoto is not None else {}),
    }
