"""The warped aerial map against the simulator's truth, measured where the vehicle drove.

The labels map-to-vehicle gives the localizer are the *self-consistent* poses together with the
warped rasters. So its error is measured at each graph node: the true pose as the warped DSM shows
it, W∘E(T_world), against the self-consistent pose (E the simulator's misregistration, W the
solved warp). The same with W = identity is the error of "no alignment"; vehicle-to-map's
map-consistent poses are judged on the same nodes (``vehicle_to_map_rms_m`` beside them).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.align.map_to_vehicle import (
    MapToVehicleConfig,
    TileGrid,
    TileResult,
    blended_displacement,
    border_steps,
    solve_tile_graph,
    warp_field,
)
from geoalign.align.map_to_vehicle_figure import frame
from geoalign.align.map_to_vehicle_stage import MapToVehicleResult
from geoalign.displacement import DisplacementField
from geoalign.evaluate.trajectory_metrics import absolute_errors, rms
from geoalign.figures import correction_arrows, pyplot, save_png
from geoalign.io.raster import Raster
from geoalign.io.stage import STAGES, Judge
from geoalign.io.store import DatasetStore
from geoalign.io.tables import write_table
from geoalign.sim.truth import SimTruth
from geoalign.types import TrajectorySet

SWEEP_SIGMAS_M = (0.05, 0.1, 0.15, 0.25, 0.5, 1.0, 2.0)  # the smoothness trade-off in the report

# per modality, per run: (self-consistent poses, the true poses as the *unwarped* aerial map shows them)
TruthPairs = dict[str, list[tuple[np.ndarray, np.ndarray]]]


def truth_pose_pairs(store: DatasetStore, poses: TrajectorySet) -> TruthPairs:
    """What every truth figure of this stage compares, computed once."""
    truth = SimTruth.of(store)
    world = {tr.run: truth.world_poses_at(tr.run, tr.t) for tr in poses}
    return {
        modality: [(tr.T, E.transform_poses(world[tr.run])) for tr in poses]
        for modality, E in (("dsm", truth.field_dsm), ("rgb", truth.field_rgb))
    }


def judge_map_to_vehicle(store: DatasetStore) -> Judge:
    def judge(result: MapToVehicleResult, folder: Path) -> dict[str, Any]:
        truth = truth_pose_pairs(store, result.poses)
        residual = per_tile_residual(result.grid, result.K, truth["dsm"])
        write_table(folder / "tile_residuals.parquet", {"tile": np.arange(len(residual)), "residual_rms_m": residual})
        draw_truth_field(result, truth, folder / "truth_field.png")
        rgb_field = result.orthophoto.field if result.orthophoto is not None else None
        report: dict[str, Any] = truth_errors(result.field, truth, rgb_field)
        report["smoothness_sweep"] = smoothness_sweep(
            result.grid, result.tiles, result.dsm, store.origin, truth, result.cfg
        )
        v2m = store.root / STAGES["vehicle-to-map"].relative / "report.json"
        if v2m.is_file():  # the other alignment on the same nodes, for the side-by-side
            report["vehicle_to_map_rms_m"] = json.loads(v2m.read_text()).get("map_consistent_rms_m")
        return report

    return judge


def draw_truth_field(result: MapToVehicleResult, truth: TruthPairs, out: Path) -> None:
    plt = pyplot()
    fig, (ax_true, ax_res) = plt.subplots(1, 2, figsize=(15, 7))
    centers = np.array([t.center for t in result.tiles])
    truth_panels(result.grid, result.K, centers, truth["dsm"], ax_true, ax_res, fig)
    fig.tight_layout()
    save_png(fig, out)


def truth_panels(grid: TileGrid, K: np.ndarray, centers: np.ndarray, pairs, ax_true, ax_res, fig) -> None:
    """Mean true correction of the nodes in each tile (self-consistent pose minus the true pose as
    the aerial map shows it), and the per-tile RMS residual after the warp."""
    need = np.vstack([T_sc[:, :2, 3] - T_map[:, :2, 3] for T_sc, T_map in pairs])
    i = np.concatenate([grid.index_of(T_sc[:, :2, 3]) for T_sc, _ in pairs])
    keep = i >= 0
    n = np.bincount(i[keep], minlength=len(grid))
    # float64 (weighted bincount), though numpy's stubs type bincount as integer
    mean: np.ndarray = np.column_stack(
        [np.bincount(i[keep], weights=need[keep, a], minlength=len(grid)) for a in (0, 1)]
    )
    has = n > 0
    mean[has] /= n[has, None]
    q = correction_arrows(ax_true, centers[has, :2], mean[has])
    fig.colorbar(q, ax=ax_true, label="m")
    frame(ax_true, grid, "true correction where the vehicle drove (tile mean over graph nodes)")
    rms = per_tile_residual(grid, K, pairs)
    extent = [grid.x0, grid.x0 + grid.cols * grid.size, grid.y0, grid.y0 + grid.rows * grid.size]
    im = ax_res.imshow(
        rms.reshape(grid.rows, grid.cols),
        origin="lower",
        extent=extent,
        cmap="magma_r",
        vmin=0,
        vmax=max(0.3, float(np.nanpercentile(rms, 95)) if has.any() else 0.3),
    )
    fig.colorbar(im, ax=ax_res, label="RMS residual of the nodes in the tile (m)")
    frame(ax_res, grid, "residual after the warp, per tile")


def truth_errors(
    field: DisplacementField, truth: TruthPairs, rgb_field: DisplacementField | None = None
) -> dict[str, float]:
    """Label errors with the DSM's warp ``field``; the orthophoto's with ``rgb_field`` where it has
    its own (align/orthophoto.py), else with the DSM's."""
    out = {}
    for modality, suffix in (("dsm", ""), ("rgb", "_rgb")):
        pairs, warp = truth[modality], (rgb_field or field) if modality == "rgb" else field
        aligned = [absolute_errors(T_sc, warp.transform_poses(T_map)) for T_sc, T_map in pairs]
        unaligned = [absolute_errors(T_sc, T_map) for T_sc, T_map in pairs]
        out[f"residual{suffix}_rms_m"] = rms(np.concatenate([e for e, _ in aligned]))
        out[f"residual{suffix}_rms_deg"] = rms(np.concatenate([y for _, y in aligned]))
        out[f"unaligned{suffix}_rms_m"] = rms(np.concatenate([e for e, _ in unaligned]))
        out[f"unaligned{suffix}_rms_deg"] = rms(np.concatenate([y for _, y in unaligned]))
    return out


def per_tile_residual(grid: TileGrid, K: np.ndarray, pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """RMS label error of the nodes in each tile (NaN where no node lies), with the blended warp."""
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


def smoothness_sweep(
    grid: TileGrid, tiles: list[TileResult], dsm: Raster, origin: np.ndarray, truth: TruthPairs, cfg: MapToVehicleConfig
) -> list[dict[str, float]]:
    """Residual and border steps against the smoothness sigma (the tile registrations reused)."""
    rows = []
    for s in SWEEP_SIGMAS_M:
        c = dataclasses.replace(cfg, smoothness_sigma_m=s, smoothness_sigma_deg=s)
        K = solve_tile_graph(grid, tiles, c)
        field = warp_field(grid, K, dsm, origin, c.field_spacing_m)
        blended, seam = border_steps(grid, K, field, dsm.resolution[0])
        err = truth_errors(field, truth)
        rows.append(
            {
                "smoothness_sigma_m": s,
                "smoothness_sigma_deg": s,
                "residual_rms_m": err["residual_rms_m"],
                "residual_rms_deg": err["residual_rms_deg"],
                "max_border_step_m": blended,
                "per_tile_warp_border_step_m": seam,
            }
        )
    return rows
