"""Vehicle-to-map with what stands 0.5-2.5 m above the local ground (parked and moving cars, and
the low parts of everything else) left out of the car's submaps and of the DSM target alike
(docs/notes/vehicle-to-map.md, *What sets the hard worlds' floor*).

    .venv/bin/python bench/experiments/v2m_cars_out.py STORE [STORE ...] [--band 0.5 2.5]
    .venv/bin/python bench/experiments/v2m_cars_out.py STORE --truth   # every node from its true pose

STORE must hold `graphs/self_consistent/` and simulator truth. The stage runs in memory with
defaults but for the two filters and prints one JSON line per store (map-consistent RMS, at
degenerate nodes, error / sigma, accepted registrations); `--truth` runs
`v2m_target_truth.py` with the same filters instead. The filters replace
`vehicle_to_map.node_submap` and `dsm_target` at import, so the stage's worker processes (which
import this file again as their main module) use them too.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import minimum_filter

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
import geoalign.align.vehicle_to_map_stage as v2m_stage  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.registration.dsm_target import RegistrationDsm, dsm_surface_points  # noqa: E402

BAND_ENV = "GEOALIGN_CARS_OUT_BAND"  # "lo,hi": the workers read the band from here
SOURCE_CELL_M, SOURCE_WINDOW_CELLS = 2.0, 3  # the submap's ground: its lowest point within 6 m
TARGET_WINDOW_M = 7.0  # the DSM's ground: its lowest pixel within 7 m (a car is 2 x 4.5 m)
_real_submap, _real_target = v2m.node_submap, v2m.dsm_target


def band() -> tuple[float, float]:
    lo, hi = os.environ.get(BAND_ENV, "0.5,2.5").split(",")
    return float(lo), float(hi)


def height_above_ground(points: np.ndarray) -> np.ndarray:
    """Each point's height above the lowest point of the cells around its own (vehicle frame)."""
    ij = np.floor(points[:, :2] / SOURCE_CELL_M).astype(np.int64)
    ij -= ij.min(axis=0)
    lowest = np.full(ij.max(axis=0) + 1, np.inf)
    np.minimum.at(lowest, (ij[:, 0], ij[:, 1]), points[:, 2])
    ground = minimum_filter(lowest, size=SOURCE_WINDOW_CELLS, mode="nearest")
    return points[:, 2] - ground[ij[:, 0], ij[:, 1]]


def submap_without_band(*args, **kwargs) -> np.ndarray:
    points = _real_submap(*args, **kwargs)
    if len(points) == 0:
        return points
    lo, hi = band()
    above = height_above_ground(points)
    return points[~((above > lo) & (above < hi))]


def target_without_band(
    store: DatasetStore, poses: list[np.ndarray], cfg: v2m.VehicleToMapConfig
) -> tuple[np.ndarray, RegistrationDsm]:
    """``dsm_target`` with the pixels in the band set to no data (their walls go with them)."""
    _, dsm = _real_target(store, poses, cfg)
    lo, hi = band()
    raster = dsm.raster
    h = raster.data[0].astype(np.float64)
    window = int(round(TARGET_WINDOW_M / max(raster.resolution))) | 1
    above = h - minimum_filter(np.where(np.isfinite(h), h, np.inf), size=window, mode="nearest")
    data = raster.data.copy()
    data[0][np.isfinite(h) & (above > lo) & (above < hi)] = np.nan
    raster = dataclasses.replace(raster, data=data)
    xy = np.vstack([T[:, :2, 3] for T in poses])
    low, high = xy.min(0) - cfg.target_margin_m, xy.max(0) + cfg.target_margin_m
    bounds = (low[0], low[1], high[0], high[1])
    points = dsm_surface_points(raster, store.origin, bounds, with_walls=cfg.with_walls)
    return points, dataclasses.replace(dsm, raster=raster)


v2m.node_submap = submap_without_band
v2m.dsm_target = v2m_stage.dsm_target = target_without_band


def stage_row(root: Path) -> dict:
    from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report
    from geoalign.graph.config import GraphConfig
    from geoalign.parallel import ExecutorConfig
    from geoalign.progress import NullProgress

    store, cfg = DatasetStore.open(root), v2m.VehicleToMapConfig()
    r = v2m_stage.align_vehicle_to_map(store, GraphConfig(), cfg, NullProgress(), executor=ExecutorConfig())
    rep = v2m_truth_report(store, r.sc.runs, r.sc.T, r.poses, r.results, cfg.tau_s, r.sigmas)
    return {
        "store": root.name,
        "band_m": band(),
        "accepted": sum(u.accepted for u in r.first_pass),
        "registrations": len(r.first_pass),
        "rms_m": round(rep["map_consistent_rms_m"], 4),
        "rms_at_degenerate_m": round(rep["map_consistent_rms_m_at_degenerate"], 4),
        "error_over_sigma": round(rep["map_consistent_error_over_sigma"], 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--band", type=float, nargs=2, default=band(), metavar=("LO", "HI"), help="m above the ground")
    ap.add_argument("--truth", action="store_true", help="register every node from its true pose instead")
    args = ap.parse_args()
    os.environ[BAND_ENV] = f"{args.band[0]},{args.band[1]}"  # inherited by the workers
    if args.truth:
        spec = importlib.util.spec_from_file_location("vtt", Path(__file__).with_name("v2m_target_truth.py"))
        vtt = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        spec.loader.exec_module(vtt)  # type: ignore[union-attr]
        vtt.dsm_target = target_without_band
        for root in args.stores:
            sys.argv = [sys.argv[0], str(root)]
            vtt.main()
        return
    for root in args.stores:
        print(json.dumps(stage_row(root)), flush=True)


if __name__ == "__main__":
    main()
