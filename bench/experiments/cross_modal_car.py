"""A car's submaps against sparse airborne points through ``geoalign register``'s library path,
with known offsets: which form of the points target places a car's walls best.

Every ``--every``-th graph node of a simulated store gets a submap (its spins placed on the
simulator's *true* map poses, out to ``--range`` m), moved by a random known correction (up to
``--offset`` m and ``--yaw`` degrees about its centre); ``cross_modal.solve`` must undo it against
the store's airborne points (``aerial/dsm.laz``, cropped around the submap). Printed per target
form: the median and P90 horizontal error of the undone correction, the share within 0.25 m and
accepted, and the mean (x, y, yaw) NEES against χ²₃'s 3.

    .venv/bin/python bench/experiments/cross_modal_car.py STORE [--every 40] [--range 40]

Forms: ``highest`` (the highest point per cell at twice the point spacing, with walls; what
``target_from_points`` built for sparse points until 2026-12-24), ``nearest`` (its sparse branch
now: the point nearest each 0.5 m cell centre, ``dsm_target.nearest_dsm``, with walls) and
``points`` (the airborne points as they are).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import VehicleToMapConfig, node_submap
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import load_self_consistent
from geoalign.io.store import DatasetStore
from geoalign.registration.coarse import correction_matrix
from geoalign.registration.cross_modal import (
    CrossModalConfig,
    Target,
    ground_mask,
    rasterize_highest,
    solve,
    target_from_points,
    vertical_share,
)
from geoalign.registration.dsm_target import dsm_surface_points, point_spacing
from geoalign.sim.truth import SimTruth


def target_of(form: str, pts: np.ndarray, origin: np.ndarray, crs: str, cfg: CrossModalConfig) -> Target:
    spacing = point_spacing(pts)
    if form == "points":
        return target_from_points(pts, origin, crs, replace(cfg, dense_spacing_m=99.0))
    if form == "nearest":  # the library's own sparse branch (walls wanted, points sparser than dense)
        return target_from_points(pts, origin, crs, replace(cfg, dense_spacing_m=0.0), with_walls=True)
    ground = pts[ground_mask(pts, cfg.ground_window_m, cfg.ground_tol_m)]
    coarse = rasterize_highest(pts, origin, cfg.coarse.cell_m, crs)
    raster = rasterize_highest(pts, origin, max(0.5, 2 * spacing), crs)  # the sparse branch before
    return Target("dsm", dsm_surface_points(raster, origin, with_walls=True), ground, coarse, spacing)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path)
    ap.add_argument("--every", type=int, default=40, help="one node in this many")
    ap.add_argument("--range", type=float, default=40.0, help="submap range (m)")
    ap.add_argument("--offset", type=float, default=1.0, help="largest applied offset per axis (m)")
    ap.add_argument("--yaw", type=float, default=2.0, help="largest applied yaw offset (deg)")
    ap.add_argument("--forms", default="highest,nearest,points")
    args = ap.parse_args()
    store = DatasetStore.open(args.store)
    airborne = store.read_dsm_points_local()
    sc = load_self_consistent(store, GraphConfig())
    truth = SimTruth.of(store)
    vcfg, cfg = VehicleToMapConfig(), CrossModalConfig()
    rng = np.random.default_rng(0)
    forms = args.forms.split(",")
    rows: dict[str, list[tuple[float, bool, float]]] = {f: [] for f in forms}
    shares: list[float] = []
    for tr in sc.poses:
        T_true = truth.map_poses_at(tr.run, tr.t)
        for k in range(0, len(tr.t), args.every):
            sub = node_submap(store, tr.run, tr.t, T_true, k, vcfg, args.range)
            src = sub @ T_true[k][:3, :3].T + T_true[k][:3, 3]  # store-local map frame, true place
            lo, hi = src[:, :2].min(0) - cfg.margin_m, src[:, :2].max(0) + cfg.margin_m
            pts = airborne[np.all((airborne[:, :2] >= lo) & (airborne[:, :2] <= hi), axis=1)]
            if len(pts) < 500:
                continue
            shares.append(vertical_share(src))
            centre = np.r_[src[:, :2].mean(0), src[:, 2].mean()]
            dx, dy = rng.uniform(-args.offset, args.offset, 2)
            dyaw = np.radians(rng.uniform(-args.yaw, args.yaw))
            C = correction_matrix(dx, dy, dyaw, centre)
            moved = src @ C[:3, :3].T + C[:3, 3]
            for form in forms:
                target = target_of(form, pts, np.zeros(3), store.meta.crs, cfg)
                res = solve(moved, target, np.zeros(3), (0.0, 0.0, 0.0), cfg, store.meta.crs)
                E = res.T_correction @ C  # identity when the offset is undone
                c2 = centre  # error measured at the submap's centre
                e_xy = (E[:3, :3] @ c2 + E[:3, 3] - c2)[:2]
                e_yaw = float(np.arctan2(E[1, 0], E[0, 0]))
                e = np.r_[e_xy, e_yaw]
                nees = float(e @ np.linalg.solve(res.covariance_xy_yaw, e))
                rows[form].append((float(np.hypot(*e_xy)), res.accepted, nees))
    for form in forms:
        a = np.array(rows[form])
        if not len(a):
            continue
        err, acc, nees = a[:, 0], a[:, 1].astype(bool), a[:, 2]
        print(
            json.dumps(
                {
                    "store": str(args.store),
                    "form": form,
                    "source_vertical_share_median": round(float(np.median(shares)), 2),
                    "cases": len(a),
                    "error_median_m": round(float(np.median(err)), 3),
                    "error_p90_m": round(float(np.quantile(err, 0.9)), 3),
                    "within_0.25m_and_accepted": round(float(np.mean((err <= 0.25) & acc)), 2),
                    "accepted": round(float(acc.mean()), 2),
                    "nees_mean": round(float(nees.mean()), 2),
                    "nees_median": round(float(np.median(nees)), 2),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
