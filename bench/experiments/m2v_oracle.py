"""How far is map-to-vehicle's residual from what its tile graph could reach with exact tile
measurements (docs/notes/map-to-vehicle-seeds.md, *9. The tile graph fed the truth, with the
window*)?

    .venv/bin/python bench/experiments/m2v_oracle.py STORE [STORE ...]

STORE must hold `graphs/self_consistent/` and simulator truth. The stage's computation runs once
per store (default config: vehicle map, coarse start, tile registrations over the 64 m window).
Then the same tile graph and warp are solved three ways and each warp's label residual is printed
(`residual_rms_m`, the stage judge's key):

1. ``measured``: the tile registrations as the stage has them (the stage's own residual);
2. ``oracle at accepted``: each accepted tile with graph nodes inside it measures its oracle,
   the rigid (x, y, yaw) least-squares fit of the true corrections at those nodes, with the
   registration's own covariance (degenerate tiles keep their weak directions);
3. ``oracle everywhere``: every tile with nodes measures its oracle with a tight covariance
   (0.02 m, 0.05 deg), accepted or not: what the 32 m rigid tiles, the blending and the
   smoothness factors leave when nothing is unknown.

Row 1 against row 2 is the tile registrations' own error; row 2 against row 3 is what the
graph loses where tiles are degenerate, rejected or without data.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.map_to_vehicle import (  # noqa: E402
    MapToVehicleConfig,
    TileGrid,
    TileResult,
    solve_tile_graph,
    warp_field,
)
from geoalign.align.map_to_vehicle_stage import MapToVehicleResult, align_map_to_vehicle  # noqa: E402
from geoalign.evaluate.truth.map_to_vehicle import TruthPairs, truth_errors, truth_pose_pairs  # noqa: E402
from geoalign.graph.nodes import rigid_2d_fit  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.progress import RichProgress  # noqa: E402

TIGHT_SIGMA_M, TIGHT_SIGMA_DEG = 0.02, 0.05


def oracle_tiles(grid: TileGrid, tiles: list[TileResult], truth: TruthPairs, everywhere: bool) -> list[TileResult]:
    """``tiles`` with each tile holding >= 3 graph nodes measuring its oracle (tile-centred):
    accepted tiles only, with their own covariance; or, ``everywhere``, every such tile with a
    tight one."""
    sc = np.concatenate([T_sc[:, :3, 3] for T_sc, _ in truth["dsm"]])
    shown = np.concatenate([T_map[:, :3, 3] for _, T_map in truth["dsm"]])  # true poses as the DSM shows them
    tile_of = grid.index_of(sc[:, :2])
    tight = np.diag([np.deg2rad(TIGHT_SIGMA_DEG) ** 2] * 3 + [TIGHT_SIGMA_M**2] * 3)
    out = []
    for t in tiles:
        inside = tile_of == t.index
        if inside.sum() < 3 or not (everywhere or t.status == "accepted"):
            out.append(t)
            continue
        K = rigid_2d_fit(shown[inside] - t.center, sc[inside] - t.center)
        K[2, 3] = 0.0  # yaw, x and y only: the residual is horizontal
        if everywhere:
            out.append(dataclasses.replace(t, K_center=K, covariance=tight, status="accepted", degenerate=False))
        else:
            out.append(dataclasses.replace(t, K_center=K))
    return out


def residual(result: MapToVehicleResult, tiles: list[TileResult], origin: np.ndarray, truth: TruthPairs) -> float:
    K = solve_tile_graph(result.grid, tiles, result.cfg)
    field = warp_field(result.grid, K, result.dsm, origin, result.cfg.field_spacing_m)
    return truth_errors(field, truth)["residual_rms_m"]


def main(roots: list[Path]) -> None:
    cfg = MapToVehicleConfig()
    rows = []
    for root in roots:
        store = DatasetStore.open(root)
        with RichProgress().running() as progress:
            result = align_map_to_vehicle(store, cfg, progress)
        truth = truth_pose_pairs(store, result.poses)
        row = [
            residual(result, result.tiles, store.origin, truth),
            residual(result, oracle_tiles(result.grid, result.tiles, truth, everywhere=False), store.origin, truth),
            residual(result, oracle_tiles(result.grid, result.tiles, truth, everywhere=True), store.origin, truth),
        ]
        rows.append(row)
        print(
            f"{root.name}: measured {row[0]:.3f} m, oracle at accepted {row[1]:.3f} m, "
            f"oracle everywhere {row[2]:.3f} m",
            flush=True,
        )
    if len(rows) > 1:
        a = np.array(rows)
        print(
            "median / worst: "
            + ", ".join(
                f"{name} {np.median(c):.3f} / {c.max():.3f}"
                for name, c in zip(("measured", "oracle at accepted", "oracle everywhere"), a.T)
            )
        )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(p) for p in sys.argv[1:]])
