"""A pose graph solved in partitions, for fleets: the same solution as one Levenberg-Marquardt
solve, with memory bounded by the largest partition.

The nodes are cut into partitions (by region, ``by_region``, or along each run, ``by_sequence``).
A factor that joins two partitions makes its nodes outside the lowest-numbered partition
*separators*; every other node is *interior* to exactly one partition, and every factor then
belongs to one partition (it touches that partition's interior) or, touching only separators, to
the coordinator. Each Levenberg-Marquardt step is then exact Gauss-Newton algebra in three moves:

1. every partition (a task of an executor: parallel/, so a Ray task on a cluster) linearises its
   factors, eliminates its interior nodes (gtsam, COLAMD order) and returns the dense reduced
   system on its separators (the Schur complement) and its error;
2. the driver adds them up with the coordinator's factors and solves for the separators' step;
3. every partition back-substitutes its interior step given the separators' and returns its new
   poses and error, and in the same task reduces again where the step lands (betting that the
   step is kept, as it nearly always is). The step is kept if the total error fell (λ falls),
   else λ rises and the partitions reduce again at the old poses.

So an iteration is one task per partition (one load of the partition, two eliminations). Only the
separators' system (a few nodes per boundary crossing) and the poses live in the driver; a
partition's factors are sent to the workers once (``Executor.share``) and kept by each worker up
to ``worker_cache_nodes``. The result equals gtsam's monolithic solve to the convergence
tolerance (tests/test_partition.py; docs/scale.md). Marginal sigmas: partition_marginals.py.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from geoalign.errors import GeoalignError
from geoalign.parallel import Executor, ExecutorConfig, Shared, run_ordered, using


@dataclass(frozen=True)
class PartitionSolveConfig:
    max_iterations: int = 100
    # stop when a step lowers the error by less than this fraction: gtsam's LM rule (1e-7), so
    # both stop at the same iterate (10^6 laps at 1e-8: one iteration more, 0.04 mm further)
    relative_error_tol: float = 1e-7
    step_tol: float = 1e-5  # ... or moves no pose by more than this (m, rad)
    lambda_initial: float = 1e-5  # LM damping λ·I, as gtsam's default
    lambda_factor: float = 10.0
    lambda_max: float = 1e10
    worker_cache_nodes: int = 250_000  # partitions a worker keeps between iterations (memory bound)


@dataclass(frozen=True)
class Partition:
    """One partition as a worker gets it: its factors and its nodes."""

    graph: gtsam.NonlinearFactorGraph
    keys: list[int]  # every node its factors touch, sorted (the order gtsam's Values keeps)
    interior: list[int]
    separators: list[int]  # the separators its factors touch


@dataclass
class PartitionedSolve:
    values: gtsam.Values
    partitions: int
    separators: int
    largest_partition: int  # nodes (interior + its separators)
    iterations: int
    error: float
    timings: dict[str, float] = field(default_factory=dict)
    history: list[tuple[float, float, float]] = field(default_factory=list)  # per iteration: error, largest step, λ


def by_region(values: gtsam.Values, cell_m: float) -> dict[int, int]:
    """Each Pose3 key's partition: the square ``cell_m`` cell of its position (x, y)."""
    if not cell_m > 0:
        raise GeoalignError(f"cell_m must be positive, got {cell_m}")
    keys = list(values.keys())
    xy = np.array([values.atPose3(k).translation()[:2] for k in keys])
    cells = np.floor(xy / cell_m).astype(np.int64)
    _, part = np.unique(cells, axis=0, return_inverse=True)
    return dict(zip(keys, part.ravel().tolist()))


def by_sequence(runs: Iterable[Sequence[int]], size: int) -> dict[int, int]:
    """Each key's partition: consecutive blocks of ``size`` nodes along each run's key list."""
    if size < 1:
        raise GeoalignError(f"partition size must be >= 1, got {size}")
    out: dict[int, int] = {}
    n = 0
    for keys in runs:
        for start in range(0, len(keys), size):
            out.update((k, n) for k in keys[start : start + size])
            n += 1
    return out


def split(
    graph: gtsam.NonlinearFactorGraph, part_of: dict[int, int]
) -> tuple[list[Partition], gtsam.NonlinearFactorGraph, list[int]]:
    """(partitions, the coordinator's factors, every separator key) of ``graph`` under ``part_of``."""
    factors = [graph.at(i) for i in range(graph.size())]
    keys = [list(f.keys()) if f is not None else [] for f in factors]
    missing = {k for ks in keys for k in ks if k not in part_of}
    if missing:
        raise GeoalignError(f"{len(missing)} keys of the graph have no partition")
    separators: set[int] = set()
    for ks in keys:
        parts = {part_of[k] for k in ks}
        if len(parts) > 1:
            lowest = min(parts)
            separators.update(k for k in ks if part_of[k] != lowest)
    graphs: dict[int, gtsam.NonlinearFactorGraph] = {}
    coordinator = gtsam.NonlinearFactorGraph()
    for f, ks in zip(factors, keys):
        if f is None:
            continue
        inner = [k for k in ks if k not in separators]
        if not inner:
            coordinator.add(f)
            continue
        p = part_of[inner[0]]
        graphs.setdefault(p, gtsam.NonlinearFactorGraph()).add(f)
    partitions = []
    for p in sorted(graphs):
        touched = sorted(set(graphs[p].keyVector()))
        interior = [k for k in touched if k not in separators]
        partitions.append(Partition(graphs[p], touched, interior, [k for k in touched if k in separators]))
    return partitions, coordinator, sorted(separators)


def values_of(keys: Sequence[int], poses: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    for k, T in zip(keys, poses):
        v.insert(k, gtsam.Pose3(T))
    return v


def _poses(values: gtsam.Values) -> np.ndarray:
    """(N,4,4) the Pose3 values in key order."""
    a = gtsam.utilities.extractPose3(values)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = a[:, :9].reshape(-1, 3, 3)
    T[:, :3, 3] = a[:, 9:]
    return T


def _eliminated(part: Partition, values: gtsam.Values, lam: float):
    """The partition's linearisation, damped by λ on its interior, with the interior eliminated:
    (Bayes net of the interior given the separators, the remaining factors on the separators)."""
    lin = part.graph.linearize(values)
    if lam > 0:
        # three interior keys per damping factor: a third of the Python calls of one per key
        d = np.sqrt(lam) * np.eye(6)
        blocks = [np.vstack([d if i == j else np.zeros((6, 6)) for i in range(3)]) for j in range(3)]
        unit = gtsam.noiseModel.Unit.Create(18)
        keys = part.interior
        full = len(keys) - len(keys) % 3
        for i in range(0, full, 3):
            lin.push_back(
                gtsam.JacobianFactor(
                    keys[i], blocks[0], keys[i + 1], blocks[1], keys[i + 2], blocks[2], np.zeros(18), unit
                )
            )
        for k in keys[full:]:
            lin.push_back(gtsam.JacobianFactor(k, d, np.zeros(6), gtsam.noiseModel.Unit.Create(6)))
    return lin.eliminatePartialSequential(part.interior)


# A worker keeps the partitions of the solve it works on, up to a budget of nodes, so that a
# partition is unpickled once per worker rather than once per iteration (the process pool and Ray
# send a task to whichever worker is free). A new solve clears it.
_kept: dict[str, Partition] = {}
_kept_solve = [""]


def worker_partition(handle: Shared[Partition], solve: str, budget_nodes: int) -> Partition:
    if _kept_solve[0] != solve:
        _kept.clear()
        _kept_solve[0] = solve
    part = _kept.get(handle.token)
    if part is None:
        part = handle.get()
        if sum(len(p.keys) for p in _kept.values()) + len(part.keys) <= budget_nodes:
            _kept[handle.token] = part
    return part


@dataclass(frozen=True)
class StepItem:
    """One partition's task in one iteration: back-substitute ``sep_step`` (the separators' step
    of the system damped by ``lam`` at ``poses``; None: no step, only reduce) and reduce again
    where it lands, damped by ``lam_next``."""

    partition: Shared[Partition]
    solve: str
    budget_nodes: int
    poses: np.ndarray  # (n,4,4) in the partition's ``keys`` order
    lam: float
    sep_step: np.ndarray | None  # (S_p,6) in the partition's ``separators`` order
    lam_next: float


@dataclass(frozen=True)
class StepResult:
    poses: np.ndarray | None  # where the step lands (None when there was no step)
    error: float  # the partition's error there
    largest_step: float
    H: np.ndarray  # the reduced system on the separators there, damped by lam_next
    g: np.ndarray


def _reduce(part: Partition, values: gtsam.Values, lam: float) -> tuple[np.ndarray, np.ndarray]:
    if not part.separators:
        return np.zeros((0, 0)), np.zeros(0)
    _, remaining = _eliminated(part, values, lam)
    H, g = remaining.hessian(gtsam.Ordering(part.separators))
    return H, np.asarray(g).ravel()


def _step_task(shared: Shared[None], item: StepItem) -> StepResult:
    """Back-substitution of one step and the reduction at the new point in one task: one load of
    the partition and one ``Values`` built from Python per iteration (both cost as much as an
    elimination at 10^4 nodes)."""
    part = worker_partition(item.partition, item.solve, item.budget_nodes)
    values = values_of(part.keys, item.poses)
    moved, largest = values, 0.0
    if item.sep_step is not None:
        bayes_net, _ = _eliminated(part, values, item.lam)
        given = gtsam.VectorValues()
        for k, d in zip(part.separators, item.sep_step):
            given.insert(k, d)
        step = bayes_net.optimize(given) if part.separators else bayes_net.optimize()
        largest = float(np.abs(step.vector()).max()) if step.size() else 0.0  # with the given separators'
        for k, d in zip(part.separators, item.sep_step):
            if not step.exists(k):  # optimize(given) returns the given values too
                step.insert(k, d)
        moved = values.retract(step)
    H, g = _reduce(part, moved, item.lam_next)
    poses = _poses(moved) if item.sep_step is not None else None
    return StepResult(poses, float(part.graph.error(moved)), largest, H, g)


class SharedPartitions:
    """The partitions of one solve as the driver sees them: their handles and rows in the poses."""

    def __init__(self, ex: Executor, partitions: list[Partition], index: dict[int, int], budget_nodes: int) -> None:
        self.ex, self.parts, self.budget = ex, partitions, budget_nodes
        self.solve = uuid.uuid4().hex
        self.none = ex.share(None)
        self.handles = [ex.share(p) for p in partitions]
        self.rows = [np.array([index[k] for k in p.keys], dtype=np.int64) for p in partitions]

    def step(self, poses: np.ndarray, lam: float, sep_steps: list[np.ndarray] | None, lam_next: float):
        steps: list[np.ndarray | None] = list(sep_steps) if sep_steps else [None] * len(self.parts)
        items = [
            StepItem(h, self.solve, self.budget, poses[r], lam, s, lam_next)
            for h, r, s in zip(self.handles, self.rows, steps)
        ]
        return run_ordered(self.ex, _step_task, self.none, items)

    def release(self) -> None:
        self.ex.release(self.none)
        for h in self.handles:
            self.ex.release(h)


def solve_partitioned(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    part_of: dict[int, int],
    executor: Executor | ExecutorConfig | None = None,
    cfg: PartitionSolveConfig | None = None,
) -> PartitionedSolve:
    """Levenberg-Marquardt on ``graph`` (Pose3 variables only) from ``initial``, one partition per
    value of ``part_of`` (see the module docstring)."""
    cfg = cfg or PartitionSolveConfig()
    t0 = time.perf_counter()
    partitions, coordinator, separators = split(graph, part_of)
    keys = list(initial.keys())
    index = {k: i for i, k in enumerate(keys)}
    poses = _poses(initial) if keys == sorted(keys) else np.array([initial.atPose3(k).matrix() for k in keys])
    sep_index = {k: i for i, k in enumerate(separators)}
    coord_keys = sorted(set(coordinator.keyVector())) if coordinator.size() else []
    sep_rows = np.array([index[k] for k in separators], dtype=np.int64)
    timings = {"split_s": time.perf_counter() - t0}

    def coordinator_error(P: np.ndarray) -> float:
        return float(coordinator.error(values_of(separators, P[sep_rows]))) if coord_keys else 0.0

    with using(executor) as ex:
        t1 = time.perf_counter()
        parts = SharedPartitions(ex, partitions, index, cfg.worker_cache_nodes)
        timings["share_s"] = time.perf_counter() - t1
        try:
            lam, it, passes, history = cfg.lambda_initial, 0, 1, []
            t2 = time.perf_counter()
            here = parts.step(poses, lam, None, lam)  # the reduced systems at the start
            error = sum(r.error for r in here) + coordinator_error(poses)
            while it < cfg.max_iterations:
                sep_values = values_of(separators, poses[sep_rows]) if separators else gtsam.Values()
                step = _separator_step(partitions, here, coordinator, sep_values, coord_keys, sep_index, lam)
                lam_next = max(lam / cfg.lambda_factor, 1e-12)
                sep_steps = [step[[sep_index[k] for k in p.separators]] for p in partitions]
                there = parts.step(poses, lam, sep_steps, lam_next)  # reduced again, betting on success
                passes += 1
                moved = poses.copy()
                for r, rows in zip(there, parts.rows):
                    moved[rows] = r.poses  # a separator shared by partitions moves the same in each
                new_error = sum(r.error for r in there) + coordinator_error(moved)
                it += 1
                largest = max([float(np.abs(step).max()) if len(step) else 0.0] + [r.largest_step for r in there])
                history.append((new_error, largest, lam))
                if new_error <= error:
                    done = error - new_error <= cfg.relative_error_tol * max(error, 1e-12) or largest < cfg.step_tol
                    poses, here, error, lam = moved, there, new_error, lam_next
                    if done:
                        break
                else:
                    lam *= cfg.lambda_factor
                    if lam > cfg.lambda_max:
                        break
                    here = parts.step(poses, lam, None, lam)  # the bet lost: reduce again, more damped
                    passes += 1
            timings["iterations_s"] = time.perf_counter() - t2
            timings["passes"] = passes
        finally:
            parts.release()
    if not np.isfinite(error):
        raise GeoalignError("the partitioned graph optimisation diverged (non-finite error)")
    largest_part = max((len(p.interior) + len(p.separators) for p in partitions), default=0)
    timings["total_s"] = time.perf_counter() - t0
    return PartitionedSolve(
        values_of(keys, poses), len(partitions), len(separators), largest_part, it, error, timings, history
    )


def _separator_step(
    partitions: list[Partition],
    reduced: list[StepResult],
    coordinator: gtsam.NonlinearFactorGraph,
    sep_values: gtsam.Values,
    coord_keys: list[int],
    sep_index: dict[int, int],
    lam: float,
) -> np.ndarray:
    """(S,6) the separators' step: the partitions' reduced systems plus the coordinator's factors,
    damped by λ, solved sparse."""
    n = 6 * len(sep_index)
    if n == 0:
        return np.zeros((0, 6))
    rows, cols, vals = [], [], []
    g = np.zeros(n)

    def add(ks: list[int], H: np.ndarray, eta: np.ndarray) -> None:
        dof = np.concatenate([6 * sep_index[k] + np.arange(6) for k in ks])
        r, c = np.meshgrid(dof, dof, indexing="ij")
        rows.append(r.ravel())
        cols.append(c.ravel())
        vals.append(H.ravel())
        g[dof] += eta

    for p, r in zip(partitions, reduced):
        if p.separators:
            add(p.separators, r.H, r.g)
    if coord_keys:
        # factor by factor: the graph's hessian() is dense over every key it touches (at 10^6 laps
        # the GNSS factors on 3000 separators made the whole separator system dense: 20 GB)
        lin = coordinator.linearize(sep_values)
        for i in range(lin.size()):
            f = lin.at(i)
            A, b = f.jacobian()  # whitened, robust weights applied
            add(list(f.keys()), A.T @ A, A.T @ b)
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(np.full(n, lam))
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return np.asarray(spsolve(A, g)).reshape(-1, 6)


def region_solver(
    cell_m: float, executor: Executor | ExecutorConfig | None = None, cfg: PartitionSolveConfig | None = None
) -> Callable[[gtsam.NonlinearFactorGraph, gtsam.Values, int, int], gtsam.Values]:
    """A drop-in for ``graph.solve.optimize`` (e.g. the ``solver`` of ``robust_two_stage``) that
    solves by regions of ``cell_m`` of the initial estimate; ``stack_mb`` is not needed (a
    partition is eliminated sequentially, not through a deep Bayes tree)."""

    def solve(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int, stack_mb: int):
        c = dataclasses.replace(cfg or PartitionSolveConfig(), max_iterations=max_iterations)
        return solve_partitioned(graph, initial, by_region(initial, cell_m), executor, c).values

    return solve
