"""How good a DSM target is, apart from the graph: every registration node of a simulated store
registered from its *true* map pose (a submap built on the true poses, the plane gate open), so
that what is left is the target's own error. Prints the median and RMS horizontal error at
non-degenerate nodes (and the median and P90 over all nodes), and the covariance scale s that
makes their mean (x, y, yaw) NEES match χ²₃ (registered with s = 1 and no floors), beside the
pipeline's s = 150.

    .venv/bin/python bench/experiments/v2m_target_truth.py STORE [--as-is | --raw-points]

The target is the one vehicle-to-map builds (``dsm_target``: the store's DSM, or where that is
coarser than the 0.5 m voxel, its airborne points gridded at 0.5 m by ``nearest_dsm``); ``--as-is``
registers against the store's DSM as it is, ``--raw-points`` against its airborne points as they
are. The calibration of ``registration/dsm_target.py``'s ``POINTS_COVARIANCE_ANCHORS`` came from
this script (docs/notes/vehicle-to-map.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import VehicleToMapConfig, dsm_target, register_all
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import load_self_consistent
from geoalign.io.store import DatasetStore
from geoalign.parallel import ExecutorConfig
from geoalign.registration import tangent_error
from geoalign.registration.dsm_target import RegistrationDsm, dsm_points_in_bounds, dsm_surface_points
from geoalign.sim.truth import SimTruth
from geoalign.types import TrajectorySet

XY_YAW = [2, 3, 4]  # rz, tx, ty in gtsam's [rx ry rz tx ty tz]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path)
    ap.add_argument("--as-is", action="store_true", help="the store's DSM as it is, never its points")
    ap.add_argument("--raw-points", action="store_true", help="the store's airborne points as they are (no DSM)")
    args = ap.parse_args()
    store = DatasetStore.open(args.store)
    base = VehicleToMapConfig()
    reg = dataclasses.replace(
        base.registration, max_plane_rmse_m=9.0, covariance_scale=1.0, sigma_floor_rot_rad=0.0, sigma_floor_trans_m=0.0
    )
    cfg = dataclasses.replace(base, registration=reg)
    sc = load_self_consistent(store, GraphConfig())
    truth = SimTruth.of(store)
    on_truth = TrajectorySet(tuple(dataclasses.replace(tr, T=truth.map_poses_at(tr.run, tr.t)) for tr in sc.poses))
    sc = dataclasses.replace(sc, poses=on_truth)
    points, dsm = dsm_target(store, sc.T, cfg)
    if args.as_is and dsm.from_points:
        raster = store.read_dsm()
        points = dsm_surface_points(raster, store.origin, (*points[:, :2].min(0), *points[:, :2].max(0)))
        dsm = RegistrationDsm(raster, False, None, 1.0)
    if args.raw_points:
        lo, hi = points[:, :2].min(0), points[:, :2].max(0)
        points = dsm_points_in_bounds(store.read_dsm_points_local(), (lo[0], lo[1], hi[0], hi[1]))
    # s = 1 here, whatever factor the target would ask for: the scale is what is being measured
    flat = (points, dataclasses.replace(dsm, covariance_factor=1.0))
    results = register_all(store, sc, cfg, executor=ExecutorConfig(), target=flat)
    err, nees, every = [], [], []
    for u in results:
        e = tangent_error(u.T_map_vehicle, sc.T[u.run][u.node])
        every.append(float(np.hypot(e[3], e[4])))
        if u.degenerate:
            continue
        P = u.covariance[np.ix_(XY_YAW, XY_YAW)]
        err.append(every[-1])
        nees.append(float(e[XY_YAW] @ np.linalg.solve(P, e[XY_YAW])))
    e, q = np.array(err), np.array(nees)
    row = {
        "store": str(args.store),
        "target": "raw points" if args.raw_points else "points" if dsm.from_points else "dsm",
        "cell_m": float(max(dsm.raster.resolution)),
        "point_spacing_m": dsm.point_spacing_m,
        "nodes": len(results),
        "well_constrained": len(e),
        "error_median_m": round(float(np.median(e)), 3),
        "error_rms_m": round(float(np.sqrt(np.mean(e**2))), 3),
        "s_for_mean_nees": round(float(q.mean() / 3.0), 1),
        "all_nodes_error_median_m": round(float(np.median(every)), 3),
        "all_nodes_error_p90_m": round(float(np.quantile(every, 0.9)), 3),
    }
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
