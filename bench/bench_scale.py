"""Benchmark: how the stages scale (not a test); docs/scale.md and docs/notes/scale.md quote it.

    # throughput per stage against worker count, local pool against Ray, on a store with a graph
    .venv/bin/python bench/bench_scale.py throughput STORE [--workers 1,2] [--loops 40] [--every 40] [--rounds 1] \
        [--rasters 300] [--stages loops,nodes,tiles,rasters]
    # graph solve time and peak memory, monolithic against partitioned, on synthetic laps
    .venv/bin/python bench/bench_scale.py solve --nodes 10000 [--mono] [--partitioned] [--part-size 10000] \
        [--solve-workers 2] [--cache-nodes 250000] [--marginal-every 0]
    # the partitioned solve against the monolithic one on a simulated store (truth loops, no GICP)
    .venv/bin/python bench/bench_scale.py partition-check STORE [--cell 100]

``throughput`` times the stages' own loops (``_verify_loops``, ``register_all``,
``register_tiles``, ``build_sample_set``) on the first ``--loops`` loop candidates, every
``--every``-th node, every tile and the localizer's online rasters of the first ``--rasters``
training samples (demo preset, truth labels), with single-threaded registrations; a local Ray is started with as many CPUs as workers
(its start is not timed, the workers' first imports are). ``--rounds R`` runs each executor R
times per worker count, alternating which goes first, and prints Ray's rate over local's per
round and its median. ``solve`` runs one solve per process so
that the peak RSS it prints is that solve's (driver and largest worker).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _one_thread(reg):
    return dataclasses.replace(reg, num_threads=1)


def throughput(args: argparse.Namespace) -> None:
    import ray

    import geoalign.graph.build as build
    from geoalign.align.map_to_vehicle import MapToVehicleConfig, register_tiles, tile_grid_over
    from geoalign.align.vehicle_map import build_vehicle_map
    from geoalign.align.vehicle_to_map import VehicleToMapConfig, register_all
    from geoalign.evaluate.truth.labels import truth_labels
    from geoalign.graph.config import GraphConfig
    from geoalign.graph.loops import find_candidates
    from geoalign.graph.nodes import run_nodes
    from geoalign.graph.stage import load_self_consistent, read_trajectories
    from geoalign.io.store import DatasetStore
    from geoalign.localize.config import localizer_preset
    from geoalign.localize.samples import build_sample_set, select_samples
    from geoalign.parallel import ExecutorConfig, open_executor
    from geoalign.parallel.ray_executor import RayExecutor
    from geoalign.progress import NullProgress

    store = DatasetStore.open(args.store)
    gcfg = GraphConfig()
    gcfg = dataclasses.replace(
        gcfg, loops=dataclasses.replace(gcfg.loops, registration=_one_thread(gcfg.loops.registration))
    )
    v2m = VehicleToMapConfig(every=args.every, registration=_one_thread(VehicleToMapConfig().registration))
    m2v = MapToVehicleConfig(registration=_one_thread(MapToVehicleConfig().registration))
    sc = load_self_consistent(store, gcfg)
    runs = [run_nodes(store, r, gcfg) for r in store.run_names]
    T_est = sc.T
    candidates = find_candidates(runs, T_est, gcfg.loops)[: args.loops]
    traj = read_trajectories(store)
    vehicle = build_vehicle_map(store, {tr.run: (tr.t, tr.T) for tr in traj}, m2v.vehicle_map, NullProgress())
    dsm, origin = store.read_dsm(), store.origin
    grid = tile_grid_over(dsm, origin, vehicle[:, :2], m2v.tile_m)
    build.find_candidates = lambda *a, **k: candidates  # the first --loops candidates only
    labels, lcfg = truth_labels(store, "dsm"), localizer_preset("demo")
    samples = select_samples(store, labels, lcfg, "train")
    samples = samples.subset(np.arange(len(samples)) < args.rasters)
    wanted = args.stages.split(",")

    def stages(ex):
        out, T = {}, None
        if "loops" in wanted:
            t0 = time.perf_counter()
            loops = build._verify_loops(store, runs, T_est, gcfg, NullProgress(), None, ex)
            out.update(loops=len(loops), loops_per_s=len(loops) / (time.perf_counter() - t0))
            out["loops_accepted"] = sum(lc.accepted for lc in loops)
        if "nodes" in wanted:
            t0 = time.perf_counter()
            nodes = register_all(store, sc, v2m, executor=ex)
            out.update(nodes=len(nodes), nodes_per_s=len(nodes) / (time.perf_counter() - t0))
            out["nodes_accepted"] = sum(u.accepted for u in nodes)
            T = np.array([u.T_map_vehicle for u in nodes])
        if "tiles" in wanted:
            t0 = time.perf_counter()
            tiles = register_tiles(dsm, origin, vehicle, grid, m2v, executor=ex)
            out.update(tiles=len(tiles), tiles_per_s=len(tiles) / (time.perf_counter() - t0))
            out["tiles_registered"] = sum(t.status != "no data" for t in tiles)
        if "rasters" in wanted:
            t0 = time.perf_counter()
            built = build_sample_set(store, labels, "dsm", lcfg, "train", index=samples, executor=ex)
            out.update(rasters=len(built.index), rasters_per_s=len(built.index) / (time.perf_counter() - t0))
            T = np.asarray(built.online) if T is None else T
        return {**out, "T": T}

    rows, reference = [], None
    for w in [int(x) for x in args.workers.split(",")]:
        for rnd in range(args.rounds):
            # ABBA order over rounds: a drift in the machine's load falls on both executors alike
            for kind in ("local", "ray") if rnd % 2 == 0 else ("ray", "local"):
                if kind == "ray":
                    ray.init(num_cpus=w, include_dashboard=False, configure_logging=False, log_to_driver=False)
                    ex = RayExecutor(workers=w)
                    ex.share(None)  # Ray is up before the clock starts
                else:
                    ex = open_executor(ExecutorConfig(workers=w))
                try:
                    r = stages(ex)
                finally:
                    ex.close()
                    if kind == "ray":
                        ray.shutdown()
                T = r.pop("T")
                same = reference is None or np.array_equal(T, reference)
                reference = T if reference is None else reference
                rows.append({"workers": w, "round": rnd, "executor": kind, **r, "poses_equal_first_row": same})
                print(json.dumps(rows[-1]), flush=True)
        for stage in wanted:
            rate = {
                k: [r[f"{stage}_per_s"] for r in rows if r["workers"] == w and r["executor"] == k]
                for k in ("local", "ray")
            }
            ratios = [b / a for a, b in zip(rate["local"], rate["ray"])]  # round by round
            print(
                f"workers {w} {stage}: ray / local per round {', '.join(f'{x:.3f}' for x in ratios)}; "
                f"median {np.median(ratios):.3f}; of the medians {np.median(rate['ray']) / np.median(rate['local']):.3f}",
                flush=True,
            )
    print(json.dumps({"bench": "scale-throughput", "store": str(args.store), "rows": rows}))


def laps(n: int, seed: int = 0):
    from geoalign.graph.synthetic import circle_laps

    graph, values, _ = circle_laps(n, seed)
    return graph, values


def solve_case(args: argparse.Namespace) -> dict:
    from geoalign.graph.factors import node_key
    from geoalign.graph.partition import PartitionSolveConfig, by_sequence, solve_partitioned
    from geoalign.graph.partition_marginals import partitioned_marginals
    from geoalign.graph.solve import marginal_sigmas, optimize, pose_matrices
    from geoalign.parallel import ExecutorConfig

    t0 = time.perf_counter()
    graph, values = laps(args.nodes)
    keys = [node_key(0, k) for k in range(args.nodes)]
    out = {"nodes": args.nodes, "factors": graph.size(), "build_s": time.perf_counter() - t0}
    t1 = time.perf_counter()
    if args.case == "mono":
        result = optimize(graph, values, 100, 4096)
        out.update(solve_s=time.perf_counter() - t1, error=graph.error(result))
        if args.marginal_every:
            t2 = time.perf_counter()
            sigmas = marginal_sigmas(graph, result, keys, args.marginal_every, 4096)
            out.update(marginals_s=time.perf_counter() - t2, marginals=len(sigmas))
    else:
        where = ExecutorConfig(kind=args.executor, workers=args.solve_workers)
        cfg = PartitionSolveConfig(worker_cache_nodes=args.cache_nodes)
        part_of = by_sequence([keys], args.part_size)
        res = solve_partitioned(graph, values, part_of, where, cfg)
        result = res.values
        out.update(
            solve_s=time.perf_counter() - t1,
            error=res.error,
            partitions=res.partitions,
            separators=res.separators,
            iterations=res.iterations,
            largest_partition=res.largest_partition,
            timings=res.timings,
            history=res.history,
        )
        if args.marginal_every:
            t2 = time.perf_counter()
            cov = partitioned_marginals(graph, result, part_of, keys[:: args.marginal_every], where, cfg)
            out.update(marginals_s=time.perf_counter() - t2, marginals=len(cov))
    T = pose_matrices(result, keys)
    np.save(args.save, T[:, :3, 3]) if args.save else None
    me, workers = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    out["peak_rss_mb_driver"] = me.ru_maxrss / 1024
    out["peak_rss_mb_largest_worker"] = workers.ru_maxrss / 1024
    # CPU time beside wall time: on a shared machine the wall time says as much about the others' load
    out["cpu_s_driver"] = me.ru_utime + me.ru_stime
    out["cpu_s_workers"] = workers.ru_utime + workers.ru_stime
    out["load_average_1min_at_end"] = os.getloadavg()[0]
    return out


def solve(args: argparse.Namespace) -> None:
    cases = [c for c, on in (("mono", args.mono), ("partitioned", args.partitioned)) if on] or ["mono", "partitioned"]
    rows = []
    for case in cases:
        save = f"/tmp/bench_scale_{case}_{args.nodes}.npy"
        cmd = [sys.executable, __file__, "solve-one", "--nodes", str(args.nodes), "--case", case, "--save", save]
        cmd += ["--part-size", str(args.part_size), "--executor", args.executor]
        cmd += ["--solve-workers", str(args.solve_workers), "--cache-nodes", str(args.cache_nodes)]
        cmd += ["--marginal-every", str(args.marginal_every)]
        line = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        rows.append({"case": case, **json.loads(line)})
        print(json.dumps(rows[-1]), flush=True)
    if len(rows) == 2:
        a, b = (np.load(f"/tmp/bench_scale_{c}_{args.nodes}.npy") for c in ("mono", "partitioned"))
        print(json.dumps({"nodes": args.nodes, "max_position_difference_m": float(np.abs(a - b).max())}))


def partition_check(args: argparse.Namespace) -> None:
    """Both solvers through the graph's two-stage robust solve, on the store's base graph plus
    loop closures from the truth (2 cm / 0.05 deg), judged against the truth."""
    from geoalign.evaluate.truth.graph import graph_truth_report
    from geoalign.graph.build import base_graph
    from geoalign.graph.config import GraphConfig
    from geoalign.graph.factors import loop_factor, node_key
    from geoalign.graph.nodes import run_nodes
    from geoalign.graph.partition import by_region, region_solver
    from geoalign.graph.solve import optimize, pose_matrices, robust_two_stage
    from geoalign.io.store import DatasetStore
    from geoalign.parallel import ExecutorConfig
    from geoalign.sim.truth import SimTruth

    store = DatasetStore.open(args.store)
    cfg = GraphConfig()
    runs = [run_nodes(store, r, cfg) for r in store.run_names]
    base, initial = base_graph(runs, cfg)
    truth = SimTruth.of(store)
    T_true = [truth.world_poses_at(r.run, r.t) for r in runs]
    loops = []  # every 20th node of each run against the nearest node of every other run within 5 m
    for ra in range(len(runs)):
        for a in range(0, len(runs[ra]), 20):
            for rb in range(ra + 1, len(runs)):
                d = np.linalg.norm(T_true[rb][:, :2, 3] - T_true[ra][a, :2, 3], axis=1)
                b = int(np.argmin(d))
                if d[b] < 5.0:
                    loops.append((ra, a, rb, b, np.linalg.inv(T_true[ra][a]) @ T_true[rb][b]))
    cov = np.diag([np.deg2rad(0.05)] * 3 + [0.02] * 3) ** 2

    def factor(i: int, kernel: str):
        ra, a, rb, b, T_ab = loops[i]
        return loop_factor(node_key(ra, a), node_key(rb, b), T_ab, cov, kernel, 1.5 if kernel == "huber" else 2.0)

    keys = [[node_key(r, k) for k in range(len(run))] for r, run in enumerate(runs)]
    out = {"store": str(args.store), "nodes": sum(len(r) for r in runs), "loops": len(loops), "cell_m": args.cell}
    out["regions"] = len(set(by_region(initial, args.cell).values()))
    poses = {}
    for name, solver in (("mono", optimize), ("partitioned", region_solver(args.cell, ExecutorConfig(workers=2)))):
        t0 = time.perf_counter()
        values, _, _ = robust_two_stage(
            base, initial, len(loops), factor, lambda i, v: 0.0, 30.0, 100, 1024, solver=solver
        )
        out[f"{name}_s"] = time.perf_counter() - t0
        poses[name] = [pose_matrices(values, k) for k in keys]
        rep = graph_truth_report(store, [r.t for r in runs], poses[name])
        out[name] = {
            k: rep[k] for k in ("consistency_rms_m", "consistency_rms_deg", "abs_error_rms_m", "abs_error_map_rms_m")
        }
    out["max_position_difference_m"] = float(
        max(np.abs(a[:, :3, 3] - b[:, :3, 3]).max() for a, b in zip(poses["mono"], poses["partitioned"]))
    )
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="what", required=True)
    t = sub.add_parser("throughput")
    t.add_argument("store")
    t.add_argument("--workers", default="1,2")
    t.add_argument("--loops", type=int, default=40)
    t.add_argument("--every", type=int, default=40)
    t.add_argument("--rounds", type=int, default=1)  # local and Ray each this often, in ABBA order
    t.add_argument("--rasters", type=int, default=300)  # online rasters: the first this many samples
    t.add_argument("--stages", default="loops,nodes,tiles,rasters")
    for name in ("solve", "solve-one"):
        s = sub.add_parser(name)
        s.add_argument("--nodes", type=int, default=10_000)
        s.add_argument("--part-size", type=int, default=10_000)
        s.add_argument("--executor", default="local")
        s.add_argument("--solve-workers", type=int, default=2)
        s.add_argument("--mono", action="store_true")
        s.add_argument("--partitioned", action="store_true")
        s.add_argument("--case", default="mono")
        s.add_argument("--cache-nodes", type=int, default=250_000)  # PartitionSolveConfig.worker_cache_nodes
        s.add_argument("--marginal-every", type=int, default=0)  # also time the marginals at every n-th node
        s.add_argument("--save", default="")
    p = sub.add_parser("partition-check")
    p.add_argument("store")
    p.add_argument("--cell", type=float, default=100.0)
    args = ap.parse_args()
    if args.what == "throughput":
        throughput(args)
    elif args.what == "solve":
        solve(args)
    elif args.what == "solve-one":
        print(json.dumps(solve_case(args)))
    else:
        partition_check(args)


if __name__ == "__main__":
    main()
