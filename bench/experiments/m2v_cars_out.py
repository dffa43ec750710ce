"""Map-to-vehicle with what stands 0.5-2.5 m above the local ground (parked cars, and the low
parts of everything else) left out of the vehicle map and of the DSM alike: do the parked cars
that changed between the epochs pull the tile registrations (docs/notes/map-to-vehicle-seeds.md,
*12. Parked cars out of the tiles*)?

    .venv/bin/python bench/experiments/m2v_cars_out.py STORE [STORE ...] [--band 0.5 2.5]

STORE must hold `graphs/self_consistent/` and simulator truth; nothing is written to it. Per store
the stage's computation runs once as it is (vehicle map, coarse start, tile registrations over the
64 m window, tile graph, warp) and once more from the same vehicle map and starts with the band
taken out of both sides before the tile registrations. The band filters are those of
``v2m_cars_out.py`` (the vehicle points' ground: their lowest within 6 m; the DSM's: its lowest
pixel within 7 m). Prints each store's residual (the stage judge's ``residual_rms_m``) both ways
and the accepted tiles, then the median and worst.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import minimum_filter

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.coarse_start import tile_starts  # noqa: E402
from geoalign.align.map_to_vehicle import (  # noqa: E402
    MapToVehicleConfig,
    register_tiles,
    solve_tile_graph,
    tile_grid_over,
    warp_field,
)
from geoalign.align.vehicle_map import build_vehicle_map  # noqa: E402
from geoalign.evaluate.truth.map_to_vehicle import truth_errors, truth_pose_pairs  # noqa: E402
from geoalign.graph.stage import read_trajectories  # noqa: E402
from geoalign.io.raster import Raster  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.registration.dsm_target import registration_dsm  # noqa: E402

# the band filters of the vehicle-to-map experiment (importing it patches vehicle-to-map only,
# which this script never runs)
_spec = importlib.util.spec_from_file_location("v2m_cars_out", Path(__file__).with_name("v2m_cars_out.py"))
_cars = importlib.util.module_from_spec(_spec)  # type: ignore[arg-type]
_spec.loader.exec_module(_cars)  # type: ignore[union-attr]


def raster_without_band(raster: Raster, band: tuple[float, float]) -> Raster:
    """``raster`` with the pixels ``band`` m above the lowest within 7 m set to no data."""
    h = raster.data[0].astype(np.float64)
    window = int(round(_cars.TARGET_WINDOW_M / max(raster.resolution))) | 1
    above = h - minimum_filter(np.where(np.isfinite(h), h, np.inf), size=window, mode="nearest")
    data = raster.data.copy()
    data[0][np.isfinite(h) & (above > band[0]) & (above < band[1])] = np.nan
    return dataclasses.replace(raster, data=data)


def points_without_band(points: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    above = _cars.height_above_ground(points)
    return points[~((above > band[0]) & (above < band[1]))]


def residuals(root: Path, band: tuple[float, float]) -> dict[str, float]:
    store, cfg = DatasetStore.open(root), MapToVehicleConfig()
    sc = read_trajectories(store)
    poses = {tr.run: (tr.t, tr.T) for tr in sc}
    vehicle = build_vehicle_map(store, poses, cfg.vehicle_map)
    dsm, origin = store.read_dsm(), store.origin
    grid = tile_grid_over(dsm, origin, vehicle[:, :2], cfg.tile_m)
    starts = tile_starts(dsm, origin, vehicle, grid.centers(), cfg.coarse)
    lo, hi = vehicle[:, :2].min(axis=0) - cfg.tile_m, vehicle[:, :2].max(axis=0) + cfg.tile_m
    airborne = store.read_dsm_points_local if store.has_dsm_points else None
    source = registration_dsm(
        dsm, airborne, origin, cfg.registration.source_voxel_m, (lo[0], lo[1], hi[0], hi[1])
    ).raster
    truth = truth_pose_pairs(store, sc)
    out: dict[str, float] = {}
    for name, src, veh in (
        ("as is", source, vehicle),
        ("cars out", raster_without_band(source, band), points_without_band(vehicle, band)),
    ):
        tiles = register_tiles(src, origin, veh, grid, cfg, starts=starts)
        field = warp_field(grid, solve_tile_graph(grid, tiles, cfg), dsm, origin, cfg.field_spacing_m)
        out[name] = truth_errors(field, truth)["residual_rms_m"]
        out[f"{name} accepted"] = sum(t.status == "accepted" for t in tiles)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--band", type=float, nargs=2, default=(0.5, 2.5), metavar=("LO", "HI"), help="m above the ground")
    args = ap.parse_args()
    os.environ[_cars.BAND_ENV] = f"{args.band[0]},{args.band[1]}"
    rows = []
    for root in args.stores:
        r = residuals(root, tuple(args.band))
        rows.append((r["as is"], r["cars out"]))
        print(
            f"{root.name}: as is {r['as is']:.3f} m ({r['as is accepted']} tiles accepted), "
            f"cars out {r['cars out']:.3f} m ({r['cars out accepted']})",
            flush=True,
        )
    if len(rows) > 1:
        a = np.array(rows)
        print(
            f"median / worst: as is {np.median(a[:, 0]):.3f} / {a[:, 0].max():.3f} m, "
            f"cars out {np.median(a[:, 1]):.3f} / {a[:, 1].max():.3f} m; "
            f"better on {(a[:, 1] < a[:, 0]).sum()} of {len(a)}"
        )


if __name__ == "__main__":
    main()
