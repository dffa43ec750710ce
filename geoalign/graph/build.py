"""``build_self_consistent_graph``: GNSS + odometry + LiDAR loop closures -> consistent poses.

1. nodes per run (every n-th spin), initial estimate = odometry fitted onto the GNSS track;
2. odometry between factors and decimated robust GNSS factors; first solve;
3. loop-closure candidates by proximity of that estimate, verified by submap GICP;
4. robust loop factors; solve; prune loops that disagree with the rest; solve again;
5. fit each run's odometry scale to that solution, rescale, solve again with tighter odometry;
6. marginal sigmas per node.

A graph of more than ``cfg.partition_above_nodes`` nodes is solved by partitions (solver.py).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from geoalign.graph.config import GraphConfig, LoopConfig
from geoalign.graph.factors import (
    between_mahalanobis2,
    gnss_factor,
    loop_factor,
    node_key,
    odometry_chain,
    odometry_increments,
)
from geoalign.graph.loops import LoopClosure, SubmapCache, find_candidates, inject_false_loops, verify_candidate
from geoalign.graph.nodes import RunNodes, refined_odometry, rescaled, run_nodes
from geoalign.graph.scale_fit import joint_scale_step, without_odometry
from geoalign.graph.solve import pose_matrices, robust_two_stage
from geoalign.graph.solver import GraphSolver, graph_solver
from geoalign.io.checkpoint import Checkpoint
from geoalign.io.store import DatasetStore
from geoalign.parallel import Executor, ExecutorConfig, Shared, run_ordered, using
from geoalign.parallel.executor import chunks
from geoalign.progress import NullProgress, Progress
from geoalign.registration import RegistrationConfig
from geoalign.types import TrajectorySet


@dataclass
class GraphResult:
    runs: list[RunNodes]
    T: list[np.ndarray]  # per run (K,4,4) optimised T_local_vehicle
    sigma: list[np.ndarray]  # per run (K,6) marginal 1-sigma [rx, ry, rz, tx, ty, tz]
    loops: list[LoopClosure]
    pruned: list[int]  # indices into loops dropped after the first loop solve
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def nodes(self) -> int:
        return sum(len(r) for r in self.runs)

    def trajectories(self) -> TrajectorySet:
        return TrajectorySet.of(
            [r.run for r in self.runs], [r.t for r in self.runs], self.T, self.sigma, [r.spin for r in self.runs]
        )


def base_graph(runs: list[RunNodes], cfg: GraphConfig) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Odometry chains and GNSS factors of every run, with the initial estimate."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for r, run in enumerate(runs):
        last_gnss = -np.inf
        keys = [node_key(r, k) for k in range(len(run))]
        odometry = odometry_chain(keys, *odometry_increments(run.T_odom, run.t, cfg.odometry))
        for k, key in enumerate(keys):
            values.insert(key, gtsam.Pose3(run.T_init[k]))
            if k > 0:
                graph.add(odometry[k - 1])
            if np.isfinite(run.gnss_xyz[k, 0]) and run.t[k] - last_gnss >= cfg.gnss.every_s - 1e-6:
                graph.add(gnss_factor(key, run.gnss_xyz[k], run.gnss_sigma[k], cfg.gnss))
                last_gnss = run.t[k]
        graph.add(tilt_prior(node_key(r, 0), run.T_init[0], cfg.tilt_prior_deg))
    return graph, values


def tilt_prior(key: int, T: np.ndarray, sigma_deg: float) -> gtsam.PriorFactorPose3:
    """A weak prior on the first node's roll and pitch (gravity, as the IMU sees it), and on
    nothing else: GNSS positions alone leave the roll about a straight stretch of road free, and a
    short drive (a few fixes in a line) would give gtsam an indeterminate system."""
    free_rad, free_m = 1e3, 1e6  # yaw and position: no information
    sigmas = np.array([np.radians(sigma_deg), np.radians(sigma_deg), free_rad, free_m, free_m, free_m])
    return gtsam.PriorFactorPose3(key, gtsam.Pose3(T), gtsam.noiseModel.Diagonal.Sigmas(sigmas))


def _split(values: gtsam.Values, runs: list[RunNodes]) -> list[np.ndarray]:
    return [pose_matrices(values, [node_key(r, k) for k in range(len(run))]) for r, run in enumerate(runs)]


def build_self_consistent_graph(
    store: DatasetStore,
    cfg: GraphConfig,
    progress: Progress | None = None,
    *,
    checkpoint: Checkpoint | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> GraphResult:
    """The self-consistent graph of every run (module docstring); ``checkpoint`` keeps the loop
    closures' registrations for a resumed run; ``executor`` runs them (parallel/; default: in this
    process)."""
    with using(executor) as ex:  # one executor (a pool, a Ray) for the registrations and the solves
        return _build(store, cfg, progress or NullProgress(), checkpoint, ex)


def _build(store: DatasetStore, cfg: GraphConfig, progress: Progress, checkpoint, ex: Executor) -> GraphResult:
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    runs = [run_nodes(store, run, cfg) for run in store.run_names]
    solver = graph_solver(cfg, sum(len(r) for r in runs), ex)
    graph, values = base_graph(runs, cfg)
    estimate = solver.solve(graph, values, cfg.max_iterations, cfg.stack_mb)
    T_est = _split(estimate, runs)
    timings["gnss_odometry_solve_s"] = time.perf_counter() - t0
    loops: list[LoopClosure] = []
    if cfg.loops.enabled:
        t1 = time.perf_counter()
        loops = _verify_loops(store, runs, T_est, cfg, progress, checkpoint, ex)
        timings["loop_closures_s"] = time.perf_counter() - t1
    accepted = [i for i, lc in enumerate(loops) if lc.accepted]
    if cfg.loops.inject_false_fraction > 0:
        rng = np.random.default_rng(cfg.seed)
        fake = inject_false_loops(runs, T_est, max(1, int(round(cfg.loops.inject_false_fraction * len(accepted)))), rng)
        loops += fake
        accepted += list(range(len(loops) - len(fake), len(loops)))
    t2 = time.perf_counter()
    pruned: list[int] = []
    full = graph
    if accepted:  # without loops the graph is the one just solved
        estimate, pruned, full = _solve_with_loops(graph, estimate, runs, loops, accepted, cfg, solver)
    joint = cfg.scale_joint and not solver.partitioned  # a partitioned graph is never linearised whole
    for _ in range(cfg.scale_refinements):
        # the odometry's scale error is one constant per run, which a chain of independent
        # increments cannot represent: solve it with the poses (graph/scale_fit.py), or fit it to
        # the last solve, then trust the odometry along-track as much as its random walk deserves
        if joint:
            scales = np.exp(joint_scale_step(runs, estimate, without_odometry(full, runs), cfg))
            runs = [rescaled(run, float(s) / run.scale) for run, s in zip(runs, scales)]
        if cfg.fit_yaw_rate_bias or not joint:
            T_now = _split(estimate, runs)
            runs = [
                refined_odometry(run, T, yaw_rate=cfg.fit_yaw_rate_bias, scale=not joint) for run, T in zip(runs, T_now)
            ]
        graph, _ = base_graph(runs, dataclasses.replace(cfg, odometry=cfg.odometry_scaled))
        estimate, pruned, full = _solve_with_loops(graph, estimate, runs, loops, accepted, cfg, solver)
    timings["final_solve_s"] = time.perf_counter() - t2
    keys = [[node_key(r, k) for k in range(len(run))] for r, run in enumerate(runs)]
    t3 = time.perf_counter()
    sigma = solver.sigmas(full, estimate, keys, cfg.marginal_every, cfg.stack_mb)
    timings["marginals_s"] = time.perf_counter() - t3
    timings["total_s"] = time.perf_counter() - t0
    return GraphResult(runs, _split(estimate, runs), sigma, loops, pruned, timings)


def _verify_loops(store, runs, T_est, cfg: GraphConfig, progress, checkpoint=None, executor=None) -> list[LoopClosure]:
    """GICP of every loop candidate, as tasks of ``executor`` in contiguous chunks (neighbouring
    candidates share submaps: each worker keeps its own submap cache); with a ``checkpoint``
    (io/checkpoint.py), candidates an interrupted run verified are reused and new ones recorded as
    they finish. The list is in candidate order whatever order the tasks finish in."""
    candidates = find_candidates(runs, T_est, cfg.loops)
    done = checkpoint.load() if checkpoint is not None else {}
    new = [c for c in candidates if c not in done]
    with progress.stage("loop closures (GICP)", len(candidates)) as stage:
        stage.advance(len(candidates) - len(new))

        def finished(i: int, verified: list[LoopClosure]) -> None:
            for lc in verified:
                done[lc.key] = lc
                if checkpoint is not None:
                    checkpoint.record(lc)
            stage.advance(len(verified))

        if new:
            with using(executor) as ex:
                shared = ex.share(LoopTasks(store, runs, T_est, cfg.loops, cfg.loops.registration))
                run_ordered(ex, _verify_chunk, shared, chunks(new, ex.workers), finished)
    return [done[c] for c in candidates]


@dataclass(frozen=True)
class LoopTasks:
    """What every loop verification shares, sent once per worker."""

    store: DatasetStore
    runs: list[RunNodes]
    T_est: list[np.ndarray]
    loops: LoopConfig
    reg: RegistrationConfig


def _verify_chunk(shared: Shared[LoopTasks], candidates: list[tuple[int, int, int, int]]) -> list[LoopClosure]:
    tasks = shared.get()
    cache = shared.derived("submaps", lambda: SubmapCache(tasks.store, tasks.runs, tasks.loops, tasks.reg))
    return [verify_candidate(cache, c, tasks.T_est, tasks.loops, tasks.reg) for c in candidates]


def _loop_factor(lc: LoopClosure, kernel: str, cfg: GraphConfig):
    k = cfg.loops.cauchy_k if kernel == "cauchy" else cfg.loops.huber_k
    return loop_factor(node_key(lc.run_a, lc.node_a), node_key(lc.run_b, lc.node_b), lc.T_a_b, lc.covariance, kernel, k)


def _solve_with_loops(
    base, estimate, runs, loops, accepted, cfg: GraphConfig, solver: GraphSolver
) -> tuple[gtsam.Values, list[int], gtsam.NonlinearFactorGraph]:
    def residual2(i: int, values: gtsam.Values) -> float:
        lc = loops[accepted[i]]
        T_a = values.atPose3(node_key(lc.run_a, lc.node_a)).matrix()
        T_b = values.atPose3(node_key(lc.run_b, lc.node_b)).matrix()
        return between_mahalanobis2(T_a, T_b, lc.T_a_b, lc.covariance)

    values, pruned, final = robust_two_stage(
        base,
        estimate,
        len(accepted),
        lambda i, kern: _loop_factor(loops[accepted[i]], kern, cfg),
        residual2,
        cfg.loops.prune_chi2,
        cfg.max_iterations,
        cfg.stack_mb,
        solver=solver.solve,
    )
    return values, [accepted[i] for i in pruned], final
