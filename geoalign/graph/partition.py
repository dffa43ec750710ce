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
   poses and error. The step is kept if the total error fell (λ falls), else λ rises and the
   partitions reduce again.

Only the separators' system (a few nodes per boundary crossing) and the poses live in the driver;
a partition's factors are sent to the workers once (``Executor.share``). The result equals
gtsam's monolithic solve to the convergence tolerance (tests/test_partition.py; docs/scale.md).
Marginal sigmas are not computed here.
"""

from __future__ import annotations

import dataclasses
import time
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
    relative_error_tol: float = 1e-10  # stop when a step lowers the error by less than this fraction
    step_tol: float = 1e-9  # ... or moves no pose by more than this (m, rad)
    lambda_initial: float = 1e-5  # LM damping λ·I, as gtsam's default
    lambda_factor: float = 10.0
    lambda_max: float = 1e10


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


def _values(keys: Sequence[int], poses: np.ndarray) -> gtsam.Values:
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
    damping = np.sqrt(lam) * np.eye(6)
    unit = gtsam.noiseModel.Unit.Create(6)
    for k in part.interior:
        lin.push_back(gtsam.JacobianFactor(k, damping, np.zeros(6), unit))
    return lin.eliminatePartialSequential(part.interior)


def _reduce_task(shared: Shared[None], item: tuple[Shared[Partition], np.ndarray, float]):
    """(the separators' reduced Hessian and information vector, the partition's error)."""
    handle, poses, lam = item
    part = handle.get()
    values = _values(part.keys, poses)
    error = float(part.graph.error(values))
    if not part.separators:
        return np.zeros((0, 0)), np.zeros(0), error
    _, remaining = _eliminated(part, values, lam)
    H, g = remaining.hessian(gtsam.Ordering(part.separators))
    return H, np.asarray(g).ravel(), error


def _back_substitute_task(shared: Shared[None], item: tuple[Shared[Partition], np.ndarray, float, np.ndarray]):
    """(the partition's new poses (``keys`` order), its error there, the largest interior step)."""
    handle, poses, lam, sep_step = item
    part = handle.get()
    values = _values(part.keys, poses)
    bayes_net, _ = _eliminated(part, values, lam)
    given = gtsam.VectorValues()
    for k, d in zip(part.separators, sep_step):
        given.insert(k, d)
    step = bayes_net.optimize(given) if part.separators else bayes_net.optimize()
    largest = max((float(np.abs(step.at(k)).max()) for k in part.interior), default=0.0)
    for k, d in zip(part.separators, sep_step):
        if not step.exists(k):  # optimize(given) returns the given values too
            step.insert(k, d)
    moved = values.retract(step)
    return _poses(moved), float(part.graph.error(moved)), largest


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
    poses = np.array([initial.atPose3(k).matrix() for k in keys])
    sep_index = {k: i for i, k in enumerate(separators)}
    coord_keys = sorted(set(coordinator.keyVector())) if coordinator.size() else []
    timings = {"split_s": time.perf_counter() - t0}
    with using(executor) as ex:
        t1 = time.perf_counter()
        none = ex.share(None)
        handles = [ex.share(p) for p in partitions]
        rows = [np.array([index[k] for k in p.keys], dtype=np.int64) for p in partitions]
        sep_rows = np.array([index[k] for k in separators], dtype=np.int64)
        timings["share_s"] = time.perf_counter() - t1
        lam, error, it = cfg.lambda_initial, float("inf"), 0
        t2 = time.perf_counter()
        while it < cfg.max_iterations:
            reduced = run_ordered(ex, _reduce_task, none, [(h, poses[r], lam) for h, r in zip(handles, rows)])
            sep_values = _values(separators, poses[sep_rows]) if separators else gtsam.Values()
            error = sum(e for _, _, e in reduced) + (float(coordinator.error(sep_values)) if coord_keys else 0.0)
            step = _separator_step(partitions, reduced, coordinator, sep_values, coord_keys, sep_index, lam)
            items = [
                (h, poses[r], lam, step[[sep_index[k] for k in p.separators]])
                for h, r, p in zip(handles, rows, partitions)
            ]
            back = run_ordered(ex, _back_substitute_task, none, items)
            new_error = sum(e for _, e, _ in back)
            if coord_keys:
                sep_step = gtsam.VectorValues()
                for k in coord_keys:
                    sep_step.insert(k, step[sep_index[k]])
                new_error += float(coordinator.error(sep_values.retract(sep_step)))
            it += 1
            if new_error <= error:
                for (moved, _, _), r in zip(back, rows):
                    poses[r] = moved  # a separator shared by partitions moves the same in each
                largest = max([float(np.abs(step).max()) if len(step) else 0.0] + [m for _, _, m in back])
                done = error - new_error <= cfg.relative_error_tol * max(error, 1e-12) or largest < cfg.step_tol
                error, lam = new_error, max(lam / cfg.lambda_factor, 1e-12)
                if done:
                    break
            else:
                lam *= cfg.lambda_factor
                if lam > cfg.lambda_max:
                    break
        timings["iterations_s"] = time.perf_counter() - t2
    if not np.isfinite(error):
        raise GeoalignError("the partitioned graph optimisation diverged (non-finite error)")
    largest_part = max((len(p.interior) + len(p.separators) for p in partitions), default=0)
    timings["total_s"] = time.perf_counter() - t0
    return PartitionedSolve(_values(keys, poses), len(partitions), len(separators), largest_part, it, error, timings)


def _separator_step(
    partitions: list[Partition],
    reduced: list[tuple[np.ndarray, np.ndarray, float]],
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

    for p, (H, eta, _) in zip(partitions, reduced):
        if p.separators:
            add(p.separators, H, eta)
    if coord_keys:
        H, eta = coordinator.linearize(sep_values).hessian(gtsam.Ordering(coord_keys))
        add(coord_keys, H, np.asarray(eta).ravel())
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
