"""Benchmark: self-consistent graph build and solve time against node count (not a test).

Synthetic laps around a 200 m circle at 1 m node spacing: odometry between factors, a GNSS factor
every 10 nodes, a loop closure every 20 nodes to the previous lap. Same factor code as the graph.
Beside the LM solve it times one step of the odometry scale solved with the poses
(graph/scale_fit.py) on the same graph, and prints its cost as a share of the solve's.

    .venv/bin/python bench/bench_graph.py            # 1k, 10k, 100k nodes
    .venv/bin/python bench/bench_graph.py --max 10000
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from geoalign.graph.config import GraphConfig
from geoalign.graph.factors import node_key
from geoalign.graph.nodes import RunNodes
from geoalign.graph.scale_fit import joint_scale_step, without_odometry
from geoalign.graph.solve import marginal_sigmas, optimize, pose_matrices
from geoalign.graph.synthetic import circle_laps


def synthetic_graph(n: int, seed: int = 0):
    """Laps of a 100 m circle (graph/synthetic.py: odometry, GNSS, loops to the previous lap)."""
    graph, values, _ = circle_laps(n, seed)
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
    # the laps as one run whose odometry is the initial values (circle_laps starts from it)
    T_odom = pose_matrices(values, [node_key(0, k) for k in range(n)])
    nan = np.full((n, 3), np.nan)
    runs = [RunNodes("laps", np.arange(n), 0.1 * np.arange(n), T_odom, nan, nan, T_odom)]
    others = without_odometry(graph, runs)
    t4 = time.perf_counter()
    joint_scale_step(runs, result, others, GraphConfig())
    t5 = time.perf_counter()
    return {
        "nodes": n,
        "factors": graph.size(),
        "build_s": t1 - t0,
        "solve_s": t2 - t1,
        "marginals_10_queries_s": t3 - t2,
        "joint_scale_step_s": t5 - t4,
        "joint_step_over_solve": (t5 - t4) / (t2 - t1),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--max", type=int, default=100_000)
    args = ap.parse_args()
    rows = [bench(n) for n in (1_000, 10_000, 100_000) if n <= args.max]
    from rich.console import Console
    from rich.table import Table

    table = Table(title="self-consistent graph: build and solve (gtsam LM, 2 cores)")
    for c in (
        "nodes",
        "factors",
        "build s",
        "LM solve s",
        "10 marginal queries s",
        "joint scale step s",
        "step / solve",
    ):
        table.add_column(c, justify="right")
    for r in rows:
        table.add_row(
            f"{r['nodes']:,}",
            f"{r['factors']:,}",
            f"{r['build_s']:.2f}",
            f"{r['solve_s']:.2f}",
            f"{r['marginals_10_queries_s']:.2f}",
            f"{r['joint_scale_step_s']:.2f}",
            f"{r['joint_step_over_solve']:.2f}",
        )
    Console().print(table)
    print(json.dumps({"bench": "graph", "rows": rows}))


if __name__ == "__main__":
    main()
