"""Benchmark: self-consistent graph build and solve time against node count (not a test).

Synthetic laps around a 200 m circle at 1 m node spacing: odometry between factors, a GNSS factor
every 10 nodes, a loop closure every 20 nodes to the previous lap. Same factor code as the graph.

    .venv/bin/python bench/bench_graph.py            # 1k, 10k, 100k nodes
    .venv/bin/python bench/bench_graph.py --max 10000
"""

from __future__ import annotations

import argparse
import json
import time

import gtsam
import numpy as np

from geoalign.geometry import pose_from_xyz_rpy
from geoalign.graph.config import GnssNoise, OdometryNoise
from geoalign.graph.factors import gnss_factor, loop_factor, node_key, odometry_factor
from geoalign.graph.solve import marginal_sigmas, optimize


def synthetic_graph(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lap = 2 * np.pi * 100.0
    s = np.arange(n, dtype=float)
    ang = s / 100.0
    T = pose_from_xyz_rpy(
        np.column_stack([100 * np.cos(ang), 100 * np.sin(ang), np.zeros(n)]),
        np.column_stack([np.zeros(n), np.zeros(n), ang + np.pi / 2]),
    )
    drift = pose_from_xyz_rpy(
        np.column_stack([np.zeros(n), np.zeros(n), np.zeros(n)]),
        np.column_stack([np.zeros(n), np.zeros(n), np.cumsum(rng.normal(0, 2e-4, n))]),
    )
    T_odom = T @ drift
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in range(n):
        values.insert(node_key(0, k), gtsam.Pose3(T_odom[k]))
        if k:
            graph.add(
                odometry_factor(node_key(0, k - 1), node_key(0, k), T_odom[k - 1], T_odom[k], 0.1, OdometryNoise())
            )
        if k % 10 == 0:
            graph.add(gnss_factor(node_key(0, k), T[k, :3, 3] + rng.normal(0, 0.3, 3), np.full(3, 0.05), GnssNoise()))
        j = k - int(round(lap))
        if k % 20 == 0 and j >= 0:
            cov = np.diag([1e-4] * 3 + [0.02] * 3) ** 2
            graph.add(loop_factor(node_key(0, j), node_key(0, k), np.linalg.inv(T[j]) @ T[k], cov, "cauchy", 2.0))
    return graph, values


def bench(n: int) -> dict:
    t0 = time.perf_counter()
    graph, values = synthetic_graph(n)
    t1 = time.perf_counter()
    result = optimize(graph, values, 50, 1024)
    t2 = time.perf_counter()
    keys = [node_key(0, k) for k in range(0, n, max(1, n // 10))]
    marginal_sigmas(graph, result, keys, 1, 1024)
    t3 = time.perf_counter()
    return {
        "nodes": n,
        "factors": graph.size(),
        "build_s": t1 - t0,
        "solve_s": t2 - t1,
        "marginals_10_queries_s": t3 - t2,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--max", type=int, default=100_000)
    args = ap.parse_args()
    rows = [bench(n) for n in (1_000, 10_000, 100_000) if n <= args.max]
    from rich.console import Console
    from rich.table import Table

    table = Table(title="self-consistent graph: build and solve (gtsam LM, 2 cores)")
    for c in ("nodes", "factors", "build s", "LM solve s", "10 marginal queries s"):
        table.add_column(c, justify="right")
    for r in rows:
        table.add_row(
            f"{r['nodes']:,}",
            f"{r['factors']:,}",
            f"{r['build_s']:.2f}",
            f"{r['solve_s']:.2f}",
            f"{r['marginals_10_queries_s']:.2f}",
        )
    Console().print(table)
    print(json.dumps({"bench": "graph", "rows": rows}))


if __name__ == "__main__":
    main()
