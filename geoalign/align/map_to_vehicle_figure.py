"""Figures of the map-to-vehicle stage: the solved tile correction field beside the true one (and
the per-tile residual), and the DSM with the vehicle map over it before and after the warp."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.align.map_to_vehicle import TileGrid, TileResult, tile_corrections
from geoalign.align.map_to_vehicle_stage import TruthPairs, per_tile_residual
from geoalign.align.warp import warp_raster
from geoalign.displacement import DisplacementField
from geoalign.figures import save_png
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore

_ARROW_SCALE = 0.02  # arrows x50


def draw_map_to_vehicle(store: DatasetStore, grid: TileGrid, tiles: list[TileResult], K: np.ndarray,
                        field: DisplacementField, vehicle: np.ndarray, dsm: Raster, truth: TruthPairs | None,
                        out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centers = np.array([t.center for t in tiles])
    solved = tile_corrections(K, centers)
    with_truth = truth is not None
    fig, axes = plt.subplots(1, 3 if with_truth else 1, figsize=(21 if with_truth else 8, 7), squeeze=False)
    ax = axes[0, 0]
    status = np.array([t.status for t in tiles])
    q = ax.quiver(centers[:, 0], centers[:, 1], solved[:, 0], solved[:, 1], np.linalg.norm(solved[:, :2], axis=1),
                  angles="xy", scale_units="xy", scale=_ARROW_SCALE, cmap="viridis", width=0.003)
    fig.colorbar(q, ax=ax, label="horizontal correction (m)")
    for s, marker, colour in (("no data", "s", "0.8"), ("rejected", "x", "r")):
        m = status == s
        ax.plot(centers[m, 0], centers[m, 1], marker, color=colour, ms=4, label=f"tile: {s}", zorder=0)
    _frame(ax, grid, "solved tile corrections, aerial -> vehicle frame (arrows x50)")
    ax.legend(fontsize=8, loc="lower right")
    if with_truth:
        _truth_panels(grid, K, centers, truth["dsm"], axes[0, 1], axes[0, 2], fig)
    fig.tight_layout()
    save_png(fig, Path(out) / "correction_field.png")
    _overlay(store, grid, tiles, field, vehicle, dsm, Path(out) / "overlay.png")


def _frame(ax, grid: TileGrid, title: str) -> None:
    ax.set_xlim(grid.x0, grid.x0 + grid.cols * grid.size)
    ax.set_ylim(grid.y0, grid.y0 + grid.rows * grid.size)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)


def _truth_panels(grid: TileGrid, K: np.ndarray, centers: np.ndarray, pairs, ax_true, ax_res, fig) -> None:
    """Mean true correction of the nodes in each tile (self-consistent pose minus the true pose as
    the aerial map shows it), and the per-tile RMS residual after the warp."""
    need = np.vstack([T_sc[:, :2, 3] - T_map[:, :2, 3] for T_sc, T_map in pairs])
    i = np.concatenate([grid.index_of(T_sc[:, :2, 3]) for T_sc, _ in pairs])
    keep = i >= 0
    n = np.bincount(i[keep], minlength=len(grid))
    mean = np.column_stack([np.bincount(i[keep], weights=need[keep, a], minlength=len(grid)) for a in (0, 1)])
    has = n > 0
    mean[has] /= n[has, None]
    q = ax_true.quiver(centers[has, 0], centers[has, 1], mean[has, 0], mean[has, 1], np.linalg.norm(mean[has], axis=1),
                       angles="xy", scale_units="xy", scale=_ARROW_SCALE, cmap="viridis", width=0.003)
    fig.colorbar(q, ax=ax_true, label="m")
    _frame(ax_true, grid, "true correction where the vehicle drove (tile mean over graph nodes)")
    rms = per_tile_residual(grid, K, pairs)
    extent = [grid.x0, grid.x0 + grid.cols * grid.size, grid.y0, grid.y0 + grid.rows * grid.size]
    im = ax_res.imshow(rms.reshape(grid.rows, grid.cols), origin="lower", extent=extent, cmap="magma_r", vmin=0,
                       vmax=max(0.3, float(np.nanpercentile(rms, 95)) if has.any() else 0.3))
    fig.colorbar(im, ax=ax_res, label="RMS residual of the nodes in the tile (m)")
    _frame(ax_res, grid, "residual after the warp, per tile")


def _overlay(store: DatasetStore, grid: TileGrid, tiles: list[TileResult], field: DisplacementField,
             vehicle: np.ndarray, dsm: Raster, path: Path) -> None:
    """The DSM before and after the warp, with the vehicle map's points above the ground over it."""
    import matplotlib.pyplot as plt

    good = [t for t in tiles if t.status == "accepted" and not t.degenerate] or tiles
    tile = max(good, key=lambda t: min(t.n_source, t.n_target))
    c, o = tile.center, store.origin
    half = 35.0
    crop = dsm.crop(o[0] + c[0] - half - 4, o[1] + c[1] - half - 4, o[0] + c[0] + half + 4, o[1] + c[1] + half + 4)
    near = np.all(np.abs(vehicle[:, :2] - c[:2]) <= half, axis=1)
    pts = vehicle[near]
    if len(pts):
        pts = pts[pts[:, 2] > np.percentile(pts[:, 2], 5) + 2.5]  # walls and roofs: what DSM edges show
    b = crop.bounds()
    extent = [b[0] - o[0], b[2] - o[0], b[1] - o[1], b[3] - o[1]]
    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    for ax, raster, title in ((axes[0], crop, "before: the aerial DSM as delivered"),
                              (axes[1], warp_raster(crop, field, o, add_dz=True), "after: the DSM warped to the vehicle map")):
        ax.imshow(raster.data[0], extent=extent, cmap="gray")
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=0.6, color="orange")
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_title(f"{title} (tile {tile.index}; orange: vehicle map > 2.5 m)", fontsize=10)
    fig.tight_layout()
    save_png(fig, path)
