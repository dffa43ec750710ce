"""The basin of the coarse search: success rate against the initial offset (0-5 m, ±3° yaw), for
the coarse search alone and for coarse + GICP (``register``, vehicle-to-map's registration
config), against GICP alone from the offset start.

Submaps: 60 m node submaps of the tiny world at the true poses, moved onto the (misregistered)
DSM by GICP from the truth (the reference; only accepted, well-constrained ones). Each gets known
offsets of 0, 1, 2, 3, 4, 5 m in random directions with a random yaw in ±3°. Success: within
0.5 m and 0.5° of the reference, accepted (and, for GICP alone, also whatever its verdict: the
jump gate of vehicle-to-map's config rejects moves over 3 m); coarse alone: accepted and within
0.75 m / 0.75°, the GICP basin being far wider than that.

    .venv/bin/python bench/experiments/coarse_basin.py [STORE]   # simulates tiny when no STORE
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from geoalign.align.vehicle_to_map import VehicleToMapConfig, node_submap
from geoalign.config import load_sim_preset
from geoalign.io.store import DatasetStore
from geoalign.registration import prepare, register
from geoalign.registration.coarse import CoarseConfig, coarse_search, correction_matrix
from geoalign.registration.dsm_target import build_dsm_target

OFFSETS_M = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
NODES_PER_RUN = 10
TRIALS = 2  # per node and offset


def residual(T: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    moved = T[:2, :2] @ centre[:2] + T[:2, 3] - centre[:2]
    return float(np.hypot(*moved)), float(abs(np.degrees(np.arctan2(T[1, 0], T[0, 0]))))


def main() -> None:
    if len(sys.argv) > 1:
        store = DatasetStore.open(sys.argv[1])
    else:
        from geoalign.sim.world import simulate

        path = Path(tempfile.mkdtemp()) / "tiny"
        simulate(load_sim_preset("tiny"), path)
        store = DatasetStore.open(path)
    v2m = VehicleToMapConfig()
    reg = v2m.registration
    cc = CoarseConfig()
    dsm, origin = store.read_dsm(), store.origin
    rng = np.random.default_rng(5)
    rows: dict[float, list[tuple[bool, ...]]] = {o: [] for o in OFFSETS_M}
    times = []
    for run in store.run_names:
        t, T = store.read_truth_poses(run)
        lo, hi = T[:, :2, 3].min(0) - 80, T[:, :2, 3].max(0) + 80
        target = build_dsm_target(dsm, origin, (lo[0], lo[1], hi[0], hi[1]), reg)
        for k in np.linspace(0, len(t) - 20, NODES_PER_RUN).astype(int):
            pts = node_submap(store, run, t, T, int(k), v2m, 60.0)
            pts = pts @ T[k][:3, :3].T + T[k][:3, 3]
            ref = register(prepare(pts, reg), target, np.eye(4), reg)
            if not (ref.accepted and not ref.degenerate):
                continue
            src = pts @ ref.T_target_source[:3, :3].T + ref.T_target_source[:3, 3]
            centre = np.r_[src[:, :2].mean(0), 0.0]
            prepared = prepare(src, reg)
            for off in OFFSETS_M:
                for _ in range(TRIALS):
                    a, yaw = rng.uniform(0, 2 * np.pi), rng.uniform(-3, 3)
                    P = correction_matrix(off * np.cos(a), off * np.sin(a), np.radians(yaw), centre)
                    moved = src @ P[:3, :3].T + P[:3, 3]
                    t0 = time.perf_counter()
                    cr = coarse_search(moved, dsm, origin, cc)
                    times.append(time.perf_counter() - t0)
                    c_m, c_deg = residual(cr.T_correction @ P, centre)
                    coarse_ok = cr.accepted and c_m < 0.75 and c_deg < 0.75
                    # GICP alone from the offset start (the source prepared once, moved by P)
                    g = register(prepared, target, P, reg)
                    g_m, g_deg = residual(g.T_target_source, centre)
                    gicp_right = g_m < 0.5 and g_deg < 0.5  # whatever the verdict (the jump gate is 3 m)
                    gicp_ok = g.accepted and gicp_right
                    start = cr.T_correction @ P if cr.accepted else P
                    b = register(prepared, target, start, reg)
                    b_m, b_deg = residual(b.T_target_source, centre)
                    both_ok = b.accepted and b_m < 0.5 and b_deg < 0.5
                    rows[off].append((cr.accepted, coarse_ok, gicp_ok, gicp_right, both_ok))
    print(
        "| initial offset | trials | coarse accepted | coarse within 0.75 m / 0.75° | GICP alone, accepted | "
        "GICP alone, any verdict | coarse + GICP, accepted |"
    )
    print("|---|---|---|---|---|---|---|")
    for off, r in rows.items():
        a = np.array(r, dtype=float)
        print(
            f"| {off:.0f} m | {len(a)} | {a[:, 0].mean():.0%} | {a[:, 1].mean():.0%} | {a[:, 2].mean():.0%} | "
            f"{a[:, 3].mean():.0%} | {a[:, 4].mean():.0%} |"
        )
    print(f"coarse_search time: median {np.median(times) * 1000:.0f} ms, p90 {np.percentile(times, 90) * 1000:.0f} ms")


if __name__ == "__main__":
    main()
