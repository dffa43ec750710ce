"""The map-to-vehicle stage: vehicle map -> tiles -> GICP -> tile graph -> warped aerial map, and
``aligned/map_to_vehicle/`` (dsm.tif, rgb.tif, dsm.laz, warp_field.tif, tiles.parquet, report.json,
meta.json, figures).

The labels this alignment gives the localizer are the *self-consistent* poses together with the
warped rasters. So its error against truth is measured where the vehicle drove: at each graph
node, the true pose as the warped DSM shows it, W∘E(T_world), against the self-consistent pose
(E the simulator's misregistration, W the solved warp). The same with W = identity is the error
of "no alignment"; vehicle-to-map's map-consistent poses are judged on the same nodes.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from rasterio.transform import Affine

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
from geoalign.align.vehicle_map import build_vehicle_map
from geoalign.align.warp import warp_points, warp_raster
from geoalign.displacement import DisplacementField
from geoalign.evaluate.trajectory_metrics import absolute_errors, rms
from geoalign.graph.stage import STAGE as GRAPH_STAGE
from geoalign.graph.stage import read_graph_poses
from geoalign.io.pointcloud import read_laz, write_laz
from geoalign.io.raster import Raster, write_raster
from geoalign.io.meta import AERIAL_FILES
from geoalign.io.stage import digest_config, digest_files, is_current, read_stage_meta, stage_meta, stage_output, write_json
from geoalign.io.store import DatasetStore
from geoalign.io.tables import write_table
from geoalign.progress import Progress

STAGE = ("aligned", "map_to_vehicle")
SWEEP_SIGMAS_M = (0.05, 0.1, 0.15, 0.25, 0.5, 1.0, 2.0)  # the smoothness trade-off in the report


def run_map_to_vehicle_stage(store: DatasetStore, cfg: MapToVehicleConfig, progress: Progress,
                             force: bool = False) -> dict[str, Any]:
    out = store.stage_dir(*STAGE)
    sc = read_graph_poses(store)  # first: a missing graph is a clear error, not a missing file
    aerial = [store.root / AERIAL_FILES[k] for k in ("dsm", "rgb", "dsm_points") if (store.root / AERIAL_FILES[k]).is_file()]
    inputs = {"self_consistent": digest_files([store.stage_dir(*GRAPH_STAGE) / "poses.parquet"]),
              "aerial": digest_files(aerial), "config": digest_config(dataclasses.asdict(cfg))}
    if not force and is_current(out, inputs):
        return read_stage_meta(out)["report"]
    poses = {run: (v["t"], v["T"]) for run, v in sc.items()}
    vehicle = build_vehicle_map(store, poses, cfg.vehicle_map, progress)
    dsm, origin = store.read_dsm(), store.origin
    grid = tile_grid_over(dsm, origin, vehicle[:, :2], cfg.tile_m)
    tiles = register_tiles(dsm, origin, vehicle, grid, cfg, progress)
    K = solve_tile_graph(grid, tiles, cfg)
    field = warp_field(grid, K, dsm, origin, cfg.field_spacing_m)
    truth = truth_pose_pairs(store, poses) if store.has_truth else None
    report = m2v_report(store, grid, tiles, K, field, dsm, truth, cfg)
    with stage_output(out) as tmp:
        _write_warped(store, dsm, field, tmp, progress)
        write_raster(tmp / "warp_field.tif", _field_raster(field, origin, dsm.crs))
        write_table(tmp / "tiles.parquet", tile_table(grid, tiles, K, truth))
        write_json(tmp / "report.json", report)
        write_json(tmp / "meta.json", {**stage_meta(dataclasses.asdict(cfg), inputs, {}), "report": report})
        from geoalign.align.map_to_vehicle_figure import draw_map_to_vehicle

        draw_map_to_vehicle(store, grid, tiles, K, field, vehicle, dsm, truth, tmp)
    return report


def _write_warped(store: DatasetStore, dsm: Raster, field: DisplacementField, out: Path, progress: Progress) -> None:
    origin = store.origin
    names = ["dsm"] + [k for k in ("rgb", "dsm_points") if (store.root / AERIAL_FILES[k]).is_file()]
    with progress.stage("warp aerial map", len(names)) as stage:
        write_raster(out / "dsm.tif", warp_raster(dsm, field, origin, add_dz=True))
        stage.advance()
        if "rgb" in names:
            write_raster(out / "rgb.tif", warp_raster(store.read_rgb(), field, origin, add_dz=False))
            stage.advance()
        if "dsm_points" in names:
            xyz, crs, extra = read_laz(store.root / AERIAL_FILES["dsm_points"])
            moved = warp_points(store.to_local(xyz), field)
            write_laz(out / "dsm.laz", store.to_map(moved), crs or store.meta.crs, classification=extra.get("classification"))
            stage.advance()


def _field_raster(field: DisplacementField, origin: np.ndarray, crs: str) -> Raster:
    bands, (west, north, size) = field.north_up()
    transform = Affine(size, 0.0, west + origin[0], 0.0, -size, north + origin[1])
    return Raster(bands.astype(np.float32), transform, crs, None, ("dx", "dy", "dz"))


def read_warp_field(store: DatasetStore) -> DisplacementField:
    """The solved warp (aerial -> vehicle frame) of a finished map-to-vehicle stage."""
    from geoalign.displacement import field_from_raster
    from geoalign.io.raster import read_raster

    r = read_raster(store.stage_dir(*STAGE) / "warp_field.tif")
    return field_from_raster(r.data, r.transform, (float(store.origin[0]), float(store.origin[1])))


# per modality, per run: (self-consistent poses, the true poses as the *unwarped* aerial map shows them)
TruthPairs = dict[str, list[tuple[np.ndarray, np.ndarray]]]


def truth_pose_pairs(store: DatasetStore, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> TruthPairs:
    """What every truth figure of this stage compares, computed once (simulated worlds only)."""
    from geoalign.sim.truth import SimTruth

    truth = SimTruth.of(store)
    world = {run: truth.world_poses_at(run, t) for run, (t, _) in poses.items()}
    return {modality: [(T, E.transform_poses(world[run])) for run, (_, T) in poses.items()]
            for modality, E in (("dsm", truth.field_dsm), ("rgb", truth.field_rgb))}


def tile_table(grid: TileGrid, tiles: list[TileResult], K: np.ndarray, truth: TruthPairs | None) -> dict[str, np.ndarray]:
    centers = np.array([t.center for t in tiles])
    meas, solved = tile_corrections(np.array([t.K_local for t in tiles]), centers), tile_corrections(K, centers)
    cols = {"tile": np.arange(len(tiles)), "row": np.arange(len(tiles)) // grid.cols,
            "col": np.arange(len(tiles)) % grid.cols, "x": centers[:, 0], "y": centers[:, 1], "z": centers[:, 2],
            "status": np.array([t.status for t in tiles], dtype=object),
            "reason": np.array([t.reason for t in tiles], dtype=object),
            "degenerate": np.array([t.degenerate for t in tiles]),
            "weak_axes": np.array([t.weak_axes for t in tiles], dtype=object),
            "n_dsm_points": np.array([t.n_source for t in tiles]), "n_vehicle_points": np.array([t.n_target for t in tiles]),
            "inlier_ratio": np.array([t.inlier_ratio for t in tiles]),
            "plane_rmse_m": np.array([t.plane_rmse_m for t in tiles]),
            "sigma_xy_m": np.array([np.sqrt(max(np.diag(t.covariance)[3:5])) for t in tiles])}
    for name, c in (("measured", meas), ("solved", solved)):
        cols.update({f"{name}_dx_m": c[:, 0], f"{name}_dy_m": c[:, 1], f"{name}_dz_m": c[:, 2],
                     f"{name}_dyaw_deg": np.rad2deg(c[:, 3])})
    if truth is not None:
        cols["residual_rms_m"] = per_tile_residual(grid, K, truth["dsm"])
    return cols


def m2v_report(store: DatasetStore, grid: TileGrid, tiles: list[TileResult], K: np.ndarray, field: DisplacementField,
               dsm: Raster, truth: TruthPairs | None, cfg: MapToVehicleConfig) -> dict[str, Any]:
    pixel_m = dsm.resolution[0]
    blended, seam = border_steps(grid, K, field, pixel_m)
    status = [t.status for t in tiles]
    report: dict[str, Any] = {
        "tiles": len(tiles), "tiles_with_data": status.count("accepted"), "tiles_rejected": status.count("rejected"),
        "tiles_without_data": status.count("no data"),
        "tiles_degenerate": sum(1 for t in tiles if t.status == "accepted" and t.degenerate),
        "max_border_step_m": blended, "per_tile_warp_border_step_m": seam}
    if truth is not None:
        report.update(truth_errors(field, truth))
        report["smoothness_sweep"] = smoothness_sweep(grid, tiles, dsm, store.origin, truth, cfg)
        v2m = store.stage_dir("aligned", "vehicle_to_map") / "report.json"
        if v2m.is_file():  # the other alignment on the same nodes, for the side-by-side
            report["vehicle_to_map_rms_m"] = json.loads(v2m.read_text()).get("map_consistent_rms_m")
    return report


def truth_errors(field: DisplacementField, truth: TruthPairs) -> dict[str, float]:
    out = {}
    for modality, suffix in (("dsm", ""), ("rgb", "_rgb")):
        pairs = truth[modality]
        aligned = [absolute_errors(T_sc, field.transform_poses(T_map)) for T_sc, T_map in pairs]
        unaligned = [absolute_errors(T_sc, T_map) for T_sc, T_map in pairs]
        out[f"residual{suffix}_rms_m"] = rms(np.concatenate([e for e, _ in aligned]))
        out[f"residual{suffix}_rms_deg"] = rms(np.concatenate([y for _, y in aligned]))
        out[f"unaligned{suffix}_rms_m"] = rms(np.concatenate([e for e, _ in unaligned]))
        out[f"unaligned{suffix}_rms_deg"] = rms(np.concatenate([y for _, y in unaligned]))
    return out


def per_tile_residual(grid: TileGrid, K: np.ndarray, pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """RMS label error of the nodes in each tile (NaN where no node lies), with the blended warp."""
    from geoalign.align.map_to_vehicle import blended_displacement

    err, idx = [], []
    for T_sc, T_map in pairs:
        moved = T_map[:, :3, 3] + blended_displacement(grid, K, T_map[:, :3, 3])
        err.append(np.linalg.norm(moved[:, :2] - T_sc[:, :2, 3], axis=1))
        idx.append(grid.index_of(T_sc[:, :2, 3]))
    e, i = np.concatenate(err), np.concatenate(idx)
    keep = i >= 0
    sums = np.bincount(i[keep], weights=e[keep] ** 2, minlength=len(grid))
    n = np.bincount(i[keep], minlength=len(grid))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(sums / np.maximum(n, 1)), np.nan)


def smoothness_sweep(grid: TileGrid, tiles: list[TileResult], dsm: Raster, origin: np.ndarray, truth: TruthPairs,
                     cfg: MapToVehicleConfig) -> list[dict[str, float]]:
    """Residual and border steps against the smoothness sigma (the tile registrations reused)."""
    rows = []
    for s in SWEEP_SIGMAS_M:
        c = dataclasses.replace(cfg, smoothness_sigma_m=s, smoothness_sigma_deg=s)
        K = solve_tile_graph(grid, tiles, c)
        field = warp_field(grid, K, dsm, origin, c.field_spacing_m)
        blended, seam = border_steps(grid, K, field, dsm.resolution[0])
        err = truth_errors(field, truth)
        rows.append({"smoothness_sigma_m": s, "smoothness_sigma_deg": s, "residual_rms_m": err["residual_rms_m"],
                     "residual_rms_deg": err["residual_rms_deg"], "max_border_step_m": blended,
                     "per_tile_warp_border_step_m": seam})
    return rows
