"""Figures of the map-to-vehicle stage (no truth needed): the solved tile correction field, and the
DSM with the vehicle map over it before and after the warp."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.align.map_to_vehicle import TileGrid, TileResult, tile_corrections
from geoalign.align.warp import warp_raster
from geoalign.displacement import DisplacementField
from geoalign.figures import correction_arrows, pyplot, save_png
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore


def draw_map_to_vehicle(
    store: DatasetStore,
    grid: TileGrid,
    tiles: list[TileResult],
    K: np.ndarray,
    field: DisplacementField,
    vehicle: np.ndarray,
    dsm: Raster,
    out: Path,
) -> None:
    plt = pyplot()
    centers = np.array([t.center for t in tiles])
    solved = tile_corrections(K, centers)
    fig, ax = plt.subplots(1, 1, figsize=(8, 7))
    status = np.array([t.status for t in tiles])
    q = correction_arrows(ax, centers[:, :2], solved[:, :2])
    fig.colorbar(q, ax=ax, label="horizontal correction (m)")
    for s, marker, colour in (("no data", "s", "0.8"), ("rejected", "x", "r")):
        m = status == s
        ax.plot(centers[m, 0], centers[m, 1], marker, color=colour, ms=4, label=f"tile: {s}", zorder=0)
    frame(ax, grid, "solved tile corrections, aerial -> vehicle frame (arrows x50)")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_png(fig, Path(out) / "correction_field.png")
    _overlay(store, grid, tiles, field, vehicle, dsm, Path(out) / "overlay.png")


def frame(ax, grid: TileGrid, title: str) -> None:
    """Axes limits of the tile grid, equal aspect, a title."""
    ax.set_xlim(grid.x0, grid.x0 + grid.cols * grid.size)
    ax.set_ylim(grid.y0, grid.y0 + grid.rows * grid.size)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)


def _overlay(
    store: DatasetStore,
    grid: TileGrid,
    tiles: list[TileResult],
    field: DisplacementField,
    vehicle: np.ndarray,
    dsm: Raster,
    path: Path,
) -> None:
    """The DSM before and after the warp, with the vehicle map's points above the ground over it."""
    plt = pyplot()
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
    for ax, raster, title in (
        (axes[0], crop, "before: the aerial DSM as delivered"),
        (axes[1], warp_raster(crop, field, o, add_dz=True), "after: the DSM warped to the vehicle map"),
    ):
        ax.imshow(raster.data[0], extent=extent, cmap="gray")
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=0.6, color="orange")
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_title(f"{title} (tile {tile.index}; orange: vehicle map > 2.5 m)", fontsize=10)
    fig.tight_layout()
    save_png(fig, path)
