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

Variables are Pose3 or vectors of any length (the correction field's grid nodes): the driver
keeps the poses as an (N,4,4) array and the vectors as one flat array. A factor that cannot be
pickled (a ``gtsam.CustomFactor``: a Python callback) travels as a ``Recipe``, a module-level
function and its picklable arguments, that the worker calls when it loads the partition.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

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
class Recipe:
    """How a worker makes a factor that cannot be pickled: ``make(*args)``, ``make`` a
    module-level function (pickled by reference) and ``args`` picklable."""

    make: Callable[..., gtsam.NonlinearFactor]
    args: tuple[Any, ...]

    def factor(self) -> gtsam.NonlinearFactor:
        return self.make(*self.args)


class Recipes:
    """The factors made from recipes for one graph, looked up by identity when the graph is
    split. They are kept alive here, so gtsam's ``graph.at(i)`` hands back the very Python
    object that was added (pybind11 returns a live wrapper as it is)."""

    def __init__(self) -> None:
        self._made: dict[int, tuple[gtsam.NonlinearFactor, Recipe]] = {}

    def make(self, recipe: Recipe) -> gtsam.NonlinearFactor:
        f = recipe.factor()
        self._made[id(f)] = (f, recipe)
        return f

    def __call__(self, f: gtsam.NonlinearFactor) -> Recipe | None:
        hit = self._made.get(id(f))
        return hit[1] if hit is not None and hit[0] is f else None


RecipeOf = Callable[[gtsam.NonlinearFactor], "Recipe | None"]


@dataclass(frozen=True)
class Partition:
    """One partition as a worker gets it: its factors and its nodes."""

    graph: gtsam.NonlinearFactorGraph
    keys: list[int]  # every node its factors touch, sorted (the order gtsam's Values keeps)
    interior: list[int]
    separators: list[int]  # the separators its factors touch
    vector_dims: dict[int, int] = field(default_factory=dict)  # its vector keys' lengths; the rest are Pose3
    recipes: tuple[Recipe, ...] = ()  # factors the worker makes when it loads the partition

    def vector_keys(self) -> list[int]:
        return [k for k in self.keys if k in self.vector_dims]

    def dim(self, key: int) -> int:
        return self.vector_dims.get(key, 6)

    def loaded(self) -> Partition:
        """This partition with its recipes made into factors (in the worker)."""
        if not self.recipes:
            return self
        graph = gtsam.NonlinearFactorGraph(self.graph)
        for r in self.recipes:
            graph.add(r.factor())
        return dataclasses.replace(self, graph=graph, recipes=())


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


def by_region(values: gtsam.Values, cell_m: float, places: Mapping[int, np.ndarray] | None = None) -> dict[int, int]:
    """Each key's partition: the square ``cell_m`` cell of its position (x, y); a Pose3 key's
    translation, any other key's ``places[key]`` (a field node's place on its grid)."""
    if not cell_m > 0:
        raise GeoalignError(f"cell_m must be positive, got {cell_m}")
    keys = list(values.keys())
    places = places or {}
    xy = np.array([places[k][:2] if k in places else values.atPose3(k).translation()[:2] for k in keys])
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
    graph: gtsam.NonlinearFactorGraph,
    part_of: dict[int, int],
    vector_dims: Mapping[int, int] | None = None,
    recipe_of: RecipeOf | None = None,
) -> tuple[list[Partition], gtsam.NonlinearFactorGraph, list[int]]:
    """(partitions, the coordinator's factors, every separator key) of ``graph`` under ``part_of``;
    ``vector_dims``: the lengths of the keys that are vectors, not Pose3; ``recipe_of``: a
    factor's recipe, for those that go to a partition as a recipe (None: as they are)."""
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
    recipes: dict[int, list[Recipe]] = {}
    recipe_keys: dict[int, set[int]] = {}
    coordinator = gtsam.NonlinearFactorGraph()
    for f, ks in zip(factors, keys):
        if f is None:
            continue
        inner = [k for k in ks if k not in separators]
        if not inner:
            coordinator.add(f)  # the coordinator's factors stay in the driver: no recipe needed
            continue
        p = part_of[inner[0]]
        graphs.setdefault(p, gtsam.NonlinearFactorGraph())
        recipe = recipe_of(f) if recipe_of is not None else None
        if recipe is None:
            graphs[p].add(f)
        else:
            recipes.setdefault(p, []).append(recipe)
            recipe_keys.setdefault(p, set()).update(ks)
    dims = vector_dims or {}
    partitions = []
    for p in sorted(graphs):
        touched = sorted(set(graphs[p].keyVector()) | recipe_keys.get(p, set()))
        interior = [k for k in touched if k not in separators]
        partitions.append(
            Partition(
                graphs[p],
                touched,
                interior,
                [k for k in touched if k in separators],
                {k: dims[k] for k in touched if k in dims},
                tuple(recipes.get(p, ())),
            )
        )
    return partitions, coordinator, sorted(separators)


def values_of(
    keys: Sequence[int],
    poses: np.ndarray,
    vector: np.ndarray | None = None,
    vector_dims: Mapping[int, int] | None = None,
) -> gtsam.Values:
    """``keys`` (sorted) as gtsam Values: the Pose3 keys from ``poses`` (N,4,4) in their order,
    the keys of ``vector_dims`` from the flat ``vector`` in theirs."""
    v = gtsam.Values()
    if not vector_dims:
        for k, T in zip(keys, poses):
            v.insert(k, gtsam.Pose3(T))
        return v
    assert vector is not None  # vector keys need their values
    rows, at = iter(poses), 0
    for k in keys:
        d = vector_dims.get(k)
        if d is None:
            v.insert(k, gtsam.Pose3(next(rows)))
        else:
            v.insert(k, vector[at : at + d])
            at += d
    return v


def _vector(values: gtsam.Values, keys: Sequence[int]) -> np.ndarray:
    """The flat values of the vector ``keys``."""
    return np.concatenate([values.atVector(k) for k in keys]) if keys else np.zeros(0)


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
        by_dim: dict[int, list[int]] = {}
        for k in part.interior:
            by_dim.setdefault(part.dim(k), []).append(k)
        for d, keys in by_dim.items():
            _damp(lin, keys, d, lam)
    return lin.eliminatePartialSequential(part.interior)


def _damp(lin: gtsam.GaussianFactorGraph, keys: list[int], d: int, lam: float) -> None:
    """λ·I on ``keys`` (each of dimension ``d``), added to ``lin``."""
    # three keys per damping factor: a third of the Python calls of one per key
    D = np.sqrt(lam) * np.eye(d)
    blocks = [np.vstack([D if i == j else np.zeros((d, d)) for i in range(3)]) for j in range(3)]
    unit = gtsam.noiseModel.Unit.Create(3 * d)
    full = len(keys) - len(keys) % 3
    for i in range(0, full, 3):
        lin.push_back(
            gtsam.JacobianFactor(
                keys[i], blocks[0], keys[i + 1], blocks[1], keys[i + 2], blocks[2], np.zeros(3 * d), unit
            )
        )
    for k in keys[full:]:
        lin.push_back(gtsam.JacobianFactor(k, D, np.zeros(d), gtsam.noiseModel.Unit.Create(d)))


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
        part = handle.get().loaded()
        if sum(len(p.keys) for p in _kept.values()) + len(part.keys) <= budget_nodes:
            _kept[handle.token] = part
    return part


@dataclass(frozen=True)
class StepItem:
    """One partition's task in one iteration: back-substitute ``sep_step`` (the separators' step
    of the system damped by ``lam`` at ``poses``, ``vector``; None: no step, only reduce) and
    reduce again where it lands, damped by ``lam_next``."""

    partition: Shared[Partition]
    solve: str
    budget_nodes: int
    poses: np.ndarray  # (n,4,4) its Pose3 keys, in the order of its ``keys``
    vector: np.ndarray  # flat, in the order of its ``vector_keys()`` (empty for Pose3 only)
    lam: float
    sep_step: np.ndarray | None  # flat, the partition's ``separators`` in order, each its dimension
    lam_next: float


@dataclass(frozen=True)
class StepResult:
    poses: np.ndarray | None  # where the step lands (None when there was no step)
    vector: np.ndarray | None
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


def _vector_values(keys: Sequence[int], flat: np.ndarray, dim: Callable[[int], int]) -> gtsam.VectorValues:
    """The flat ``flat`` (``keys`` stacked in order, each ``dim(key)`` long) as gtsam's VectorValues."""
    out, at = gtsam.VectorValues(), 0
    for k in keys:
        d = dim(k)
        out.insert(k, flat[at : at + d])
        at += d
    return out


def _step_task(shared: Shared[None], item: StepItem) -> StepResult:
    """Back-substitution of one step and the reduction at the new point in one task: one load of
    the partition and one ``Values`` built from Python per iteration (both cost as much as an
    elimination at 10^4 nodes)."""
    part = worker_partition(item.partition, item.solve, item.budget_nodes)
    values = values_of(part.keys, item.poses, item.vector, part.vector_dims)
    moved, largest = values, 0.0
    if item.sep_step is not None:
        bayes_net, _ = _eliminated(part, values, item.lam)
        given = _vector_values(part.separators, item.sep_step, part.dim)
        step = bayes_net.optimize(given) if part.separators else bayes_net.optimize()
        largest = float(np.abs(step.vector()).max()) if step.size() else 0.0  # with the given separators'
        for k in part.separators:
            if not step.exists(k):  # optimize(given) returns the given values too
                step.insert(k, given.at(k))
        moved = values.retract(step)
    H, g = _reduce(part, moved, item.lam_next)
    stepped = item.sep_step is not None
    poses = _poses(moved) if stepped else None
    vector = _vector(moved, part.vector_keys()) if stepped else None
    return StepResult(poses, vector, float(part.graph.error(moved)), largest, H, g)


@dataclass(frozen=True)
class Layout:
    """Where the driver keeps each key's value: a Pose3 key a row of the (N,4,4) poses, a vector
    key a run of the flat vector."""

    pose_row: dict[int, int]
    vector_at: dict[int, int]  # its first entry in the flat vector
    vector_dims: dict[int, int]

    @staticmethod
    def of(values: gtsam.Values) -> tuple[Layout, np.ndarray, np.ndarray]:
        """(layout, poses, vector) of ``values``: Pose3 and vectors only."""
        keys = list(values.keys())
        poses = _poses(values)  # every Pose3, in key order
        if len(poses) == len(keys):  # Pose3 only: the fast path of the self-consistent graph
            return Layout({k: i for i, k in enumerate(keys)}, {}, {}), poses, np.zeros(0)
        pose_keys = list(gtsam.utilities.allPose3s(values).keys())
        is_pose = set(pose_keys)
        vector_keys = [k for k in keys if k not in is_pose]
        try:
            vectors = [np.asarray(values.atVector(k), dtype=np.float64) for k in vector_keys]
        except RuntimeError as exc:
            raise GeoalignError("the partitioned solve takes Pose3 and vector variables only") from exc
        dims = [len(v) for v in vectors]
        starts = np.concatenate([[0], np.cumsum(dims)[:-1]]).astype(int).tolist()
        layout = Layout(
            {k: i for i, k in enumerate(pose_keys)}, dict(zip(vector_keys, starts)), dict(zip(vector_keys, dims))
        )
        return layout, poses, np.concatenate(vectors)

    def rows(self, keys: Sequence[int]) -> np.ndarray:
        """The rows of the Pose3 ones among ``keys``, in their order."""
        return np.array([self.pose_row[k] for k in keys if k in self.pose_row], dtype=np.int64)

    def flat(self, keys: Sequence[int]) -> np.ndarray:
        """The flat vector's entries of the vector ones among ``keys``, in their order."""
        runs = [
            np.arange(self.vector_at[k], self.vector_at[k] + self.vector_dims[k]) for k in keys if k in self.vector_at
        ]
        return np.concatenate(runs) if runs else np.zeros(0, dtype=np.int64)

    def values(self, keys: Sequence[int], poses: np.ndarray, vector: np.ndarray) -> gtsam.Values:
        """``keys`` (sorted) from the driver's ``poses`` and ``vector``."""
        return values_of(keys, poses[self.rows(keys)], vector[self.flat(keys)], self.vector_dims)


class SharedPartitions:
    """The partitions of one solve as the driver sees them: their handles, their rows in the
    poses and their entries in the vector."""

    def __init__(self, ex: Executor, partitions: list[Partition], layout: Layout, budget_nodes: int) -> None:
        self.ex, self.parts, self.budget = ex, partitions, budget_nodes
        self.solve = uuid.uuid4().hex
        self.none = ex.share(None)
        self.handles = [ex.share(p) for p in partitions]
        self.rows = [layout.rows(p.keys) for p in partitions]
        self.flats = [layout.flat(p.keys) for p in partitions]

    def step(
        self, poses: np.ndarray, vector: np.ndarray, lam: float, sep_steps: list[np.ndarray] | None, lam_next: float
    ) -> list[StepResult]:
        steps: list[np.ndarray | None] = list(sep_steps) if sep_steps else [None] * len(self.parts)
        items = [
            StepItem(h, self.solve, self.budget, poses[r], vector[f], lam, s, lam_next)
            for h, r, f, s in zip(self.handles, self.rows, self.flats, steps)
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
    recipe_of: RecipeOf | None = None,
) -> PartitionedSolve:
    """Levenberg-Marquardt on ``graph`` (Pose3 and vector variables) from ``initial``, one
    partition per value of ``part_of``; ``recipe_of`` gives the recipes of the factors that
    cannot be pickled (see the module docstring)."""
    cfg = cfg or PartitionSolveConfig()
    t0 = time.perf_counter()
    layout, poses, vector = Layout.of(initial)
    partitions, coordinator, separators = split(graph, part_of, layout.vector_dims, recipe_of)
    keys = list(initial.keys())
    sep_dims = [layout.vector_dims.get(k, 6) for k in separators]
    sep_at = np.concatenate([[0], np.cumsum(sep_dims)]).astype(np.int64)
    sep_dof = {k: np.arange(sep_at[i], sep_at[i + 1]) for i, k in enumerate(separators)}
    part_dof = [np.concatenate([sep_dof[k] for k in p.separators] or [np.zeros(0, dtype=np.int64)]) for p in partitions]
    has_coordinator = coordinator.size() > 0
    # separators that only the coordinator's factors touch: no partition moves them, the driver does
    in_parts = {k for p in partitions for k in p.separators}
    orphans = [k for k in separators if k not in in_parts]
    orphan_dof = np.concatenate([sep_dof[k] for k in orphans]) if orphans else np.zeros(0, dtype=np.int64)
    timings = {"split_s": time.perf_counter() - t0}

    def coordinator_error(P: np.ndarray, V: np.ndarray) -> float:
        return float(coordinator.error(layout.values(separators, P, V))) if has_coordinator else 0.0

    with using(executor) as ex:
        t1 = time.perf_counter()
        parts = SharedPartitions(ex, partitions, layout, cfg.worker_cache_nodes)
        timings["share_s"] = time.perf_counter() - t1
        try:
            lam, it, passes, history = cfg.lambda_initial, 0, 1, []
            t2 = time.perf_counter()
            here = parts.step(poses, vector, lam, None, lam)  # the reduced systems at the start
            error = sum(r.error for r in here) + coordinator_error(poses, vector)
            while it < cfg.max_iterations:
                sep_values = layout.values(separators, poses, vector) if has_coordinator else gtsam.Values()
                step = _separator_step(partitions, here, coordinator, sep_values, sep_dof, int(sep_at[-1]), lam)
                lam_next = max(lam / cfg.lambda_factor, 1e-12)
                there = parts.step(poses, vector, lam, [step[d] for d in part_dof], lam_next)  # betting on success
                passes += 1
                moved, moved_vector = poses.copy(), vector.copy()
                for r, rows, flat in zip(there, parts.rows, parts.flats):
                    moved[rows] = r.poses  # a separator shared by partitions moves the same in each
                    moved_vector[flat] = r.vector
                if orphans:
                    _retract(layout, orphans, step[orphan_dof], moved, moved_vector)
                new_error = sum(r.error for r in there) + coordinator_error(moved, moved_vector)
                it += 1
                largest = max([float(np.abs(step).max()) if len(step) else 0.0] + [r.largest_step for r in there])
                history.append((new_error, largest, lam))
                if new_error <= error:
                    done = error - new_error <= cfg.relative_error_tol * max(error, 1e-12) or largest < cfg.step_tol
                    poses, vector, here, error, lam = moved, moved_vector, there, new_error, lam_next
                    if done:
                        break
                else:
                    lam *= cfg.lambda_factor
                    if lam > cfg.lambda_max:
                        break
                    here = parts.step(poses, vector, lam, None, lam)  # the bet lost: reduce again, more damped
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
        layout.values(keys, poses, vector), len(partitions), len(separators), largest_part, it, error, timings, history
    )


def _retract(layout: Layout, keys: list[int], step: np.ndarray, poses: np.ndarray, vector: np.ndarray) -> None:
    """``keys`` (sorted) moved by the flat ``step`` in place, in ``poses`` and ``vector``."""
    here = layout.values(keys, poses, vector)
    there = here.retract(_vector_values(keys, step, lambda k: layout.vector_dims.get(k, 6)))
    poses[layout.rows(keys)] = _poses(there)
    vector[layout.flat(keys)] = _vector(there, [k for k in keys if k in layout.vector_dims])


def _separator_step(
    partitions: list[Partition],
    reduced: list[StepResult],
    coordinator: gtsam.NonlinearFactorGraph,
    sep_values: gtsam.Values,
    sep_dof: dict[int, np.ndarray],
    n: int,
    lam: float,
) -> np.ndarray:
    """(n,) the separators' step (each separator's entries ``sep_dof``): the partitions' reduced
    systems plus the coordinator's factors, damped by λ, solved sparse."""
    if n == 0:
        return np.zeros(0)
    rows, cols, vals = [], [], []
    g = np.zeros(n)

    def add(ks: list[int], H: np.ndarray, eta: np.ndarray) -> None:
        dof = np.concatenate([sep_dof[k] for k in ks])
        r, c = np.meshgrid(dof, dof, indexing="ij")
        rows.append(r.ravel())
        cols.append(c.ravel())
        vals.append(H.ravel())
        g[dof] += eta

    for p, r in zip(partitions, reduced):
        if p.separators:
            add(p.separators, r.H, r.g)
    if coordinator.size():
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
    return np.asarray(spsolve(A, g)).ravel()


def region_solver(
    cell_m: float, executor: Executor | ExecutorConfig | None = None, cfg: PartitionSolveConfig | None = None
) -> Callable[..., gtsam.Values]:
    """A drop-in for ``graph.solve.optimize`` (e.g. the ``solver`` of ``robust_two_stage``) that
    solves by regions of ``cell_m`` of the initial estimate; ``stack_mb`` is not needed (a
    partition is eliminated sequentially, not through a deep Bayes tree). Keywords: ``recipes``
    (``Recipes``: the graph's factors that travel as recipes) and ``places`` (where its vector
    keys lie, for ``by_region``)."""

    def solve(
        graph: gtsam.NonlinearFactorGraph,
        initial: gtsam.Values,
        max_iterations: int,
        stack_mb: int,
        recipes: RecipeOf | None = None,
        places: Mapping[int, np.ndarray] | None = None,
    ) -> gtsam.Values:
        c = dataclasses.replace(cfg or PartitionSolveConfig(), max_iterations=max_iterations)
        return solve_partitioned(graph, initial, by_region(initial, cell_m, places), executor, c, recipes).values

    return solve
