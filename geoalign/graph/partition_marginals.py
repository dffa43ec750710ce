"""Marginal covariances of a partitioned graph's nodes, exact, without the monolithic elimination.

For a partition with interior nodes I and separators S_p (graph/partition.py), the rest of the
graph reaches I only through S_p, so the joint marginal of (I, S_p) is p(I | S_p) · p(S_p):

- p(I | S_p) is the partition's own elimination of its interior (gtsam's Bayes net, in a task);
- p(S_p) is the separators' marginal, from the reduced system every partition contributes to
  (their remaining factors on the separators plus the coordinator's), solved in the driver by
  ``gtsam.Marginals`` and sent to the partition as the dense block Σ_{S_p}.

A partition's task puts its Bayes net and a Gaussian on S_p with covariance Σ_{S_p} into one
linear graph and asks ``gtsam.Marginals`` for the queried nodes: in closed form
Σ_oo = H_oo⁻¹ + H_oo⁻¹ H_os Σ_ss H_so H_oo⁻¹, computed by gtsam. Two passes of tasks (the
separators' factors, then the interior marginals) at the solution, undamped. Variables are Pose3
or vectors, as in the solve; factors that cannot be pickled travel as recipes (``recipe_of``).

``partitioned_joint_marginals`` gives the *joint* covariance of small key sets whose keys may lie
in different partitions or be separators. A partition's task keeps its queried interior keys o
to the end of its elimination and returns their conditional on its separators s,
o = A s + noise of covariance C (from the dense system left on o and s: C = H_oo⁻¹,
A = -H_oo⁻¹ H_os; o in batches of ``max_query_dim``, each one more elimination, as that system
grows with o cubed). Interiors of different partitions are independent given the separators, so
any joint is J Σ J^T + blockdiag(C), J stacking the A rows (and identities for separator keys)
over the separators' marginal Σ. The driver never forms Σ densely: a set inside one partition
(its interior and its separators) takes the block of Σ over that partition's separators from
gtsam's Bayes tree of the reduced system, one block per partition; a set that crosses
partitions, or holds only separators, takes Σ J^T from a sparse LU of the same system, as many
columns as the set has rows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
from scipy.sparse.linalg import SuperLU, splu

from geoalign.errors import GeoalignError
from geoalign.graph.partition import (
    Layout,
    Partition,
    PartitionSolveConfig,
    RecipeOf,
    SharedPartitions,
    split,
    values_of,
    worker_partition,
)
from geoalign.parallel import Executor, ExecutorConfig, Shared, run_ordered, using


@dataclass(frozen=True)
class MarginalItem:
    partition: Shared[Partition]
    solve: str
    budget_nodes: int
    poses: np.ndarray  # (n,4,4) its Pose3 keys, in the order of its ``keys``
    vector: np.ndarray  # flat, in the order of its ``vector_keys()``
    separator_cov: np.ndarray | None  # Σ_{S_p}, separators in the partition's order; None: first pass
    query: list[int]  # interior keys whose marginal is wanted


def _linearised(item: MarginalItem | JointItem) -> tuple[Partition, gtsam.GaussianFactorGraph]:
    """The item's partition (as the worker keeps it) and its factors linearised at the item's values."""
    part = worker_partition(item.partition, item.solve, item.budget_nodes)
    return part, part.graph.linearize(values_of(part.keys, item.poses, item.vector, part.vector_dims))


def _remaining_task(shared: Shared[None], item: MarginalItem | JointItem) -> gtsam.GaussianFactorGraph:
    """The partition's factors on its separators once its interior is eliminated (undamped)."""
    part, lin = _linearised(item)
    if not part.separators:
        return gtsam.GaussianFactorGraph()
    return lin.eliminatePartialSequential(part.interior)[1]


def _interior_task(shared: Shared[None], item: MarginalItem) -> list[np.ndarray]:
    """The marginal covariances of ``item.query``: the Bayes net of the interior given the
    separators, times the separators' Gaussian, through ``gtsam.Marginals``."""
    if not item.query:
        return []
    part, lin = _linearised(item)
    joint = gtsam.GaussianFactorGraph()
    if part.separators:
        bayes_net, _ = lin.eliminatePartialSequential(part.interior)
        for i in range(bayes_net.size()):
            joint.push_back(bayes_net.at(i))
        # the separators' Gaussian as one square-root factor: R^T R = Σ^-1
        assert item.separator_cov is not None  # a partition with separators always gets theirs
        R = np.linalg.cholesky(np.linalg.inv(np.asarray(item.separator_cov, dtype=np.float64))).T
        at = np.cumsum([0] + [part.dim(k) for k in part.separators])
        terms = [(k, R[:, at[j] : at[j + 1]]) for j, k in enumerate(part.separators)]
        n = R.shape[0]
        joint.push_back(gtsam.GaussianConditional(terms, len(terms), np.zeros(n), gtsam.noiseModel.Unit.Create(n)))
    else:
        joint = lin
    zeros = gtsam.VectorValues()
    for k in part.keys:
        zeros.insert(k, np.zeros(part.dim(k)))
    marginals = gtsam.Marginals(joint, zeros)
    return [marginals.marginalCovariance(k) for k in item.query]


def partitioned_marginals(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    part_of: dict[int, int],
    query: Sequence[int],
    executor: Executor | ExecutorConfig | None = None,
    cfg: PartitionSolveConfig | None = None,
    recipe_of: RecipeOf | None = None,
) -> dict[int, np.ndarray]:
    """Each key of ``query``: its marginal covariance in ``graph`` linearised at ``values`` (a
    Pose3's (6,6) in gtsam's tangent order: rotation, translation), computed by partitions
    (module docstring); ``recipe_of`` as in partition.split."""
    cfg = cfg or PartitionSolveConfig()
    layout, poses, vector = Layout.of(values)
    partitions, coordinator, separators = split(graph, part_of, layout.vector_dims, recipe_of)
    wanted = set(query)
    out: dict[int, np.ndarray] = {}
    with using(executor) as ex:
        parts = SharedPartitions(ex, partitions, layout, cfg.worker_cache_nodes)
        try:

            def items(covs: list[np.ndarray | None]) -> list[MarginalItem]:
                return [
                    MarginalItem(
                        h, parts.solve, parts.budget, poses[r], vector[f], c, [k for k in p.interior if k in wanted]
                    )
                    for h, r, f, p, c in zip(parts.handles, parts.rows, parts.flats, partitions, covs)
                ]

            covs: list[np.ndarray | None] = [None] * len(partitions)
            if separators:
                remaining = run_ordered(ex, _remaining_task, parts.none, items(covs))
                marginals = _separator_marginals(remaining, coordinator, separators, values, layout.vector_dims)
                covs = [joint_block(marginals, p.separators) if p.separators else None for p in partitions]
                out.update((k, marginals.marginalCovariance(k)) for k in separators if k in wanted)
            for p, cov in zip(partitions, run_ordered(ex, _interior_task, parts.none, items(covs))):
                out.update(zip([k for k in p.interior if k in wanted], cov))
        finally:
            parts.release()
    return out


def _separator_marginals(
    remaining: list[gtsam.GaussianFactorGraph],
    coordinator: gtsam.NonlinearFactorGraph,
    separators: list[int],
    values: gtsam.Values,
    vector_dims: dict[int, int],
) -> gtsam.Marginals:
    """``gtsam.Marginals`` of the separators' reduced system (``_separator_system``)."""
    return _zero_marginals(_separator_system(remaining, coordinator, values), separators, vector_dims)


def _separator_system(
    remaining: list[gtsam.GaussianFactorGraph], coordinator: gtsam.NonlinearFactorGraph, values: gtsam.Values
) -> gtsam.GaussianFactorGraph:
    """The separators' reduced system: every partition's remaining factors and the coordinator's
    factors linearised at ``values``."""
    system = gtsam.GaussianFactorGraph()
    for g in remaining:
        system.push_back(g)
    if coordinator.size():
        system.push_back(coordinator.linearize(values))  # it reads only its own keys
    return system


def _zero_marginals(system: gtsam.GaussianFactorGraph, keys: list[int], vector_dims: dict[int, int]) -> gtsam.Marginals:
    zeros = gtsam.VectorValues()
    for k in keys:
        zeros.insert(k, np.zeros(vector_dims.get(k, 6)))
    return gtsam.Marginals(system, zeros)


def joint_block(marginals: gtsam.Marginals, keys: Sequence[int]) -> np.ndarray:
    """The joint marginal covariance of ``keys``, blocks in the order of ``keys``."""
    joint = marginals.jointMarginalCovariance(gtsam.KeyVector(list(keys)))
    return np.block([[joint.at(a, b) for b in keys] for a in keys])


# ---- joint marginals of key sets -------------------------------------------------------------


@dataclass(frozen=True)
class JointItem:
    partition: Shared[Partition]
    solve: str
    budget_nodes: int
    poses: np.ndarray  # (n,4,4) its Pose3 keys, in the order of its ``keys``
    vector: np.ndarray  # flat, in the order of its ``vector_keys()``
    key_sets: list[list[int]]  # per key set that reaches its interior: those interior keys, in the set's order
    max_query_dim: int  # the most interior dimensions kept to the end of one elimination


@dataclass(frozen=True)
class Conditional:
    """Interior keys of one partition given its separators: o = A s + noise of covariance C."""

    A: np.ndarray  # (d_o, d_s), the partition's ``separators`` in order
    C: np.ndarray  # (d_o, d_o)


def _conditional_task(shared: Shared[None], item: JointItem) -> list[Conditional]:
    """Each of ``item.key_sets``: its keys' conditional on the partition's separators."""
    part, lin = _linearised(item)
    out: list[Conditional] = []
    for batch in _batches(item.key_sets, part.dim, item.max_query_dim):
        query = sorted({k for ks in batch for k in ks})
        A, C = _conditional(lin, part, query)
        at = _offsets(query, part.dim)
        for ks in batch:
            rows = np.concatenate([at[k] for k in ks])
            out.append(Conditional(A[rows], C[np.ix_(rows, rows)]))
    return out


def _batches(key_sets: list[list[int]], dim: Callable[[int], int], limit: int) -> Iterable[list[list[int]]]:
    """``key_sets`` in consecutive groups whose distinct keys stay within ``limit`` dimensions
    (the dense system a group leaves grows with them); a larger set goes alone."""
    batch: list[list[int]] = []
    keys: set[int] = set()
    for ks in key_sets:
        more = keys | set(ks)
        if batch and sum(dim(k) for k in more) > limit:
            yield batch
            batch, more = [], set(ks)
        batch.append(ks)
        keys = more
    if batch:
        yield batch


def _offsets(keys: Sequence[int], dim: Callable[[int], int]) -> dict[int, np.ndarray]:
    """Each key's entries when ``keys`` are stacked in order, each its dimension."""
    out: dict[int, np.ndarray] = {}
    at = 0
    for k in keys:
        out[k] = np.arange(at, at + dim(k))
        at += dim(k)
    return out


def _conditional(lin: gtsam.GaussianFactorGraph, part: Partition, query: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(A, C) of the interior keys ``query`` given the separators: the rest of the interior
    eliminated, then the dense system left on (query, separators), C = H_oo⁻¹ and
    A = -H_oo⁻¹ H_os from one Cholesky factor."""
    wanted = set(query)
    rest = [k for k in part.interior if k not in wanted]
    left = lin.eliminatePartialSequential(rest)[1] if rest else lin
    H = np.asarray(left.hessian(gtsam.Ordering(query + part.separators))[0])
    d = sum(part.dim(k) for k in query)
    X = la.cho_solve(la.cho_factor(H[:d, :d]), np.hstack([np.eye(d), H[:d, d:]]))
    return -X[:, d:], _symmetric(X[:, :d])


def _spd_lu(H: sp.csc_matrix) -> SuperLU:
    """A sparse factor of the symmetric positive definite ``H``: symmetric fill-reducing order,
    no pivoting (as a Cholesky)."""
    return splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


class _Blocks:
    """A sparse matrix summed from dense blocks on index sets."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def add(self, dof: np.ndarray, H: np.ndarray) -> None:
        r, c = np.meshgrid(dof, dof, indexing="ij")
        self.rows.append(r.ravel())
        self.cols.append(c.ravel())
        self.vals.append(np.asarray(H).ravel())

    def add_factors(self, graph: gtsam.GaussianFactorGraph, at: dict[int, np.ndarray]) -> None:
        """Each linear factor's information, one at a time (the graph's ``hessian()`` is dense
        over every key it touches)."""
        for i in range(graph.size()):
            f = graph.at(i)
            if f is not None:
                self.add(np.concatenate([at[k] for k in f.keys()]), f.information())

    def matrix(self, n: int) -> sp.csc_matrix:
        if not self.vals:
            return sp.csc_matrix((n, n))
        rows, cols, vals = (np.concatenate(x) for x in (self.rows, self.cols, self.vals))
        return sp.csc_matrix((vals, (rows, cols)), shape=(n, n))


class SeparatorMarginal:
    """The separators' marginal Σ from their reduced system, never formed densely: the block over
    one partition's separators from gtsam's Bayes tree of the system (``gtsam.Marginals``), and
    Σ B, for a set that crosses partitions, from a sparse LU of the same system (factored when
    first needed)."""

    def __init__(self, system: gtsam.GaussianFactorGraph, sep_dof: dict[int, np.ndarray], dims: dict[int, int]) -> None:
        self.system, self.sep_dof = system, sep_dof
        self.n = sum(len(d) for d in sep_dof.values())
        self.marginals = _zero_marginals(system, list(sep_dof), dims) if self.n else None
        self.lu: SuperLU | None = None
        self.blocks = 0  # partitions' blocks taken from the Bayes tree
        self.columns = 0  # right-hand sides solved with the LU
        self.widest = 0  # the most in one solve (its dense (n, m) result is the driver's peak)
        self.nnz_factor = 0

    def block(self, keys: list[int]) -> np.ndarray:
        """Σ over ``keys``, blocks in their order."""
        if not keys:  # a partition without separators: nothing outside reaches it
            return np.zeros((0, 0))
        assert self.marginals is not None  # there are separators
        self.blocks += 1
        return joint_block(self.marginals, keys)

    def solve(self, B: np.ndarray) -> np.ndarray:
        """Σ B for a dense (n, m) B."""
        self.columns += B.shape[1]
        self.widest = max(self.widest, B.shape[1])
        if not self.n or not B.shape[1]:
            return np.zeros_like(B)
        if self.lu is None:
            H = _Blocks()
            H.add_factors(self.system, self.sep_dof)
            self.lu = _spd_lu(H.matrix(self.n))
            self.nnz_factor = self.lu.L.nnz + self.lu.U.nnz
        return self.lu.solve(B)


def partitioned_joint_marginals(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    part_of: dict[int, int],
    key_sets: Sequence[Sequence[int]],
    executor: Executor | ExecutorConfig | None = None,
    cfg: PartitionSolveConfig | None = None,
    recipe_of: RecipeOf | None = None,
    max_query_dim: int = 600,
) -> list[np.ndarray]:
    """Each of ``key_sets`` (distinct keys): the joint marginal covariance of its keys in
    ``graph`` linearised at ``values``, blocks in the set's order (a Pose3's 6 in gtsam's tangent
    order, a vector's its length), computed by partitions (module docstring). ``recipe_of``: the
    recipes of the factors that cannot be pickled (partition.split); ``max_query_dim``: the most
    interior dimensions a task keeps to the end of one elimination (its dense system's size;
    each batch costs one elimination of the partition)."""
    cfg = cfg or PartitionSolveConfig()
    layout, poses, vector = Layout.of(values)
    partitions, coordinator, separators = split(graph, part_of, layout.vector_dims, recipe_of)
    sets = [list(ks) for ks in key_sets]
    joints = _Joints(sets, partitions, separators, layout.vector_dims)
    with using(executor) as ex:
        parts = SharedPartitions(ex, partitions, layout, cfg.worker_cache_nodes)
        try:
            items = [
                JointItem(h, parts.solve, parts.budget, poses[r], vector[f], [ks for _, ks in reach], max_query_dim)
                for h, r, f, reach in zip(parts.handles, parts.rows, parts.flats, joints.reach)
            ]
            with_seps = [i for i, p in enumerate(partitions) if p.separators]
            remaining = run_ordered(ex, _remaining_task, parts.none, [items[i] for i in with_seps])
            marginal = SeparatorMarginal(
                _separator_system(remaining, coordinator, values), joints.sep_dof, layout.vector_dims
            )
            del remaining
            joints.separators_only(marginal)
            asked = [i for i, reach in enumerate(joints.reach) if reach]
            got = 0
            for j, conds in ex.imap(_conditional_task, parts.none, [items[i] for i in asked]):
                joints.arrived(asked[j], conds, marginal)  # and dropped: the driver keeps no partition's answers
                got += 1
            if got != len(asked):
                raise RuntimeError(f"the executor returned no result for {len(asked) - got} of {len(asked)} tasks")
            joints.flush(marginal)
        finally:
            parts.release()
    return joints.result()


class _Joints:
    """The driver's assembly of the key sets' joints as the partitions' conditionals arrive."""

    def __init__(self, sets: list[list[int]], partitions: list[Partition], separators: list[int], dims: dict[int, int]):
        self.sets, self.parts = sets, partitions
        self.dim = lambda k: dims.get(k, 6)
        self.sep_dof = _offsets(separators, self.dim)
        self.home = {k: i for i, p in enumerate(partitions) for k in p.interior}
        unknown = {k for ks in sets for k in ks if k not in self.home and k not in self.sep_dof}
        if unknown:
            raise GeoalignError(f"{len(unknown)} keys of the key sets are not in the graph")
        if any(len(set(ks)) != len(ks) for ks in sets):
            raise GeoalignError("a key set names a key twice")
        # per partition: (set index, the set's keys interior to it, in the set's order)
        self.reach: list[list[tuple[int, list[int]]]] = [[] for _ in partitions]
        self.waiting = [0] * len(sets)  # partitions a set still waits for
        for i, ks in enumerate(sets):
            for p in sorted({self.home[k] for k in ks if k in self.home}):
                self.reach[p].append((i, [k for k in ks if self.home.get(k) == p]))
                self.waiting[i] += 1
        self.pieces: dict[int, dict[int, Conditional]] = {}
        self.out: list[np.ndarray | None] = [None] * len(sets)
        self.queued: list[int] = []  # sets that cross partitions, finished together
        self.chunk = 256  # columns of one solve for them: (separators' dimension, 256) dense

    def separators_only(self, marginal: SeparatorMarginal) -> None:
        for i, n in enumerate(self.waiting):
            if n == 0:
                self._queue(i, marginal)

    def arrived(self, p: int, conds: list[Conditional], marginal: SeparatorMarginal) -> None:
        """Partition ``p``'s conditionals: finish the sets that waited only for them; those inside
        ``p`` (its interior and its separators) through one block Σ over ``p``'s separators."""
        inside = []
        own = set(self.parts[p].separators)
        for (i, _), c in zip(self.reach[p], conds):
            self.pieces.setdefault(i, {})[p] = c
            self.waiting[i] -= 1
            if self.waiting[i]:
                continue
            if len(self.pieces[i]) == 1 and all(k in own for k in self.sets[i] if k in self.sep_dof):
                inside.append(i)
            else:
                self._queue(i, marginal)
        if inside:
            basis = self._dofs(self.parts[p].separators)
            S = marginal.block(self.parts[p].separators)
            lifts = [self._lift(i, basis) for i in inside]
            # one product for all the sets: thousands of small ones crawl where BLAS's threads
            # compete with the workers' (10 ms each, 15x slower, beside two busy processes)
            Y = np.vstack([J for J, _ in lifts]) @ S
            at = 0
            for i, (J, C) in zip(inside, lifts):
                self.out[i] = _symmetric(np.einsum("ik,jk->ij", Y[at : at + len(J)], J) + C)
                at += len(J)
                del self.pieces[i]

    def result(self) -> list[np.ndarray]:
        assert all(o is not None for o in self.out)  # every set got its partitions' answers
        return [o for o in self.out if o is not None]

    def _queue(self, i: int, marginal: SeparatorMarginal) -> None:
        """Set ``i`` (across partitions, or of separators only) to be finished by ``flush``."""
        self.queued.append(i)
        if sum(sum(self.dim(k) for k in self.sets[j]) for j in self.queued) >= self.chunk:
            self.flush(marginal)

    def flush(self, marginal: SeparatorMarginal) -> None:
        """The queued sets: J Σ J^T + C with Σ J^T solved from the sparse system, for all of them in
        one solve (one small solve per set crawls where BLAS's threads compete with the workers')."""
        if not self.queued:
            return
        lifts = [self._lift(i, np.arange(marginal.n)) for i in self.queued]
        X = marginal.solve(np.ascontiguousarray(np.vstack([J for J, _ in lifts]).T))
        at = 0
        for i, (J, C) in zip(self.queued, lifts):
            self.out[i] = _symmetric(np.einsum("ik,kj->ij", J, X[:, at : at + len(J)]) + C)
            at += len(J)
            self.pieces.pop(i, None)
        self.queued = []

    def _dofs(self, keys: Sequence[int]) -> np.ndarray:
        return np.concatenate([self.sep_dof[k] for k in keys]) if keys else np.zeros(0, dtype=np.int64)

    def _lift(self, i: int, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, C) of set ``i`` over the separator entries ``basis`` (sorted): a separator key's rows
        pick its own entries, an interior key's are its partition's A; C the conditionals'
        covariances, block-diagonal by partition."""
        keys = self.sets[i]
        at = _offsets(keys, self.dim)
        d = sum(len(r) for r in at.values())
        J, C = np.zeros((d, len(basis))), np.zeros((d, d))
        for k in keys:
            if k in self.sep_dof:
                J[at[k], np.searchsorted(basis, self.sep_dof[k])] = 1.0
        for p, c in self.pieces.get(i, {}).items():
            rows = np.concatenate([at[k] for k in keys if self.home.get(k) == p])
            J[np.ix_(rows, np.searchsorted(basis, self._dofs(self.parts[p].separators)))] = c.A
            C[np.ix_(rows, rows)] = c.C
        return J, C


def _symmetric(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)
