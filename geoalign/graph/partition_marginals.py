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
or vectors, as in the solve; every factor must pickle (no recipes here).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from geoalign.graph.partition import (
    Layout,
    Partition,
    PartitionSolveConfig,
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


def _remaining_task(shared: Shared[None], item: MarginalItem) -> gtsam.GaussianFactorGraph:
    """The partition's factors on its separators once its interior is eliminated (undamped)."""
    part = worker_partition(item.partition, item.solve, item.budget_nodes)
    lin = part.graph.linearize(values_of(part.keys, item.poses, item.vector, part.vector_dims))
    if not part.separators:
        return gtsam.GaussianFactorGraph()
    return lin.eliminatePartialSequential(part.interior)[1]


def _interior_task(shared: Shared[None], item: MarginalItem) -> list[np.ndarray]:
    """The marginal covariances of ``item.query``: the Bayes net of the interior given the
    separators, times the separators' Gaussian, through ``gtsam.Marginals``."""
    part = worker_partition(item.partition, item.solve, item.budget_nodes)
    if not item.query:
        return []
    lin = part.graph.linearize(values_of(part.keys, item.poses, item.vector, part.vector_dims))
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
) -> dict[int, np.ndarray]:
    """Each key of ``query``: its marginal covariance in ``graph`` linearised at ``values`` (a
    Pose3's (6,6) in gtsam's tangent order: rotation, translation), computed by partitions
    (module docstring)."""
    cfg = cfg or PartitionSolveConfig()
    layout, poses, vector = Layout.of(values)
    partitions, coordinator, separators = split(graph, part_of, layout.vector_dims)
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
                covs = [_joint(marginals, p.separators) if p.separators else None for p in partitions]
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
    """``gtsam.Marginals`` of the separators' reduced system: every partition's remaining factors
    and the coordinator's factors linearised at ``values``."""
    system = gtsam.GaussianFactorGraph()
    for g in remaining:
        system.push_back(g)
    if coordinator.size():
        system.push_back(coordinator.linearize(values))  # it reads only its own keys
    zeros = gtsam.VectorValues()
    for k in separators:
        zeros.insert(k, np.zeros(vector_dims.get(k, 6)))
    return gtsam.Marginals(system, zeros)


def _joint(marginals: gtsam.Marginals, keys: list[int]) -> np.ndarray:
    """The joint marginal covariance of ``keys``, blocks in the order of ``keys``."""
    joint = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    return np.block([[joint.at(a, b) for b in keys] for a in keys])
