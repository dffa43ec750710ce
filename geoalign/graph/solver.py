"""Which solver a graph gets: gtsam's Levenberg-Marquardt in one piece (every graph up to
``GraphConfig.partition_above_nodes``: tiny, demo, city) or, for a fleet-sized graph, the
partitioned solve by regions of ``partition_cell_m`` (partition.py) with its marginals
(partition_marginals.py), as tasks of the stage's executor. The map-consistent graph of
vehicle-to-map takes the same choice (its field's Python factors travel as recipes), its field
form's sigmas through ``joint_marginals``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from geoalign.graph.config import GraphConfig
from geoalign.graph.partition import RecipeOf, by_region, region_solver
from geoalign.graph.partition_marginals import joint_block, partitioned_joint_marginals, partitioned_marginals
from geoalign.graph.solve import interpolated_sigmas, marginal_queries, marginal_sigmas, optimize, with_large_stack
from geoalign.parallel import Executor, ExecutorConfig


@dataclass(frozen=True)
class GraphSolver:
    """``solve`` (the signature of ``solve.optimize``, so ``robust_two_stage``'s ``solver``),
    ``sigmas`` (per run, as ``solve.marginal_sigmas`` gives them) and ``joint_marginals`` (of key
    sets: the field form's sigmas)."""

    partitioned: bool
    cell_m: float
    executor: Executor | ExecutorConfig | None

    def solve(
        self,
        graph: gtsam.NonlinearFactorGraph,
        initial: gtsam.Values,
        max_iterations: int,
        stack_mb: int,
        recipes: RecipeOf | None = None,
        places: Mapping[int, np.ndarray] | None = None,
    ) -> gtsam.Values:
        """``recipes`` and ``places`` serve the partitioned solve only (``region_solver``)."""
        if not self.partitioned:
            return optimize(graph, initial, max_iterations, stack_mb)
        return region_solver(self.cell_m, self.executor)(graph, initial, max_iterations, stack_mb, recipes, places)

    def sigmas(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        keys: list[list[int]],
        every: int,
        stack_mb: int,
    ) -> list[np.ndarray]:
        """Per run (``keys``), the (K,6) marginal 1-sigmas at every ``every``-th node,
        interpolated between."""
        if not self.partitioned:
            return [marginal_sigmas(graph, values, k, every, stack_mb) for k in keys]
        idx = [marginal_queries(len(k), every) for k in keys]
        query = [k[i] for k, ix in zip(keys, idx) for i in ix]
        cov = partitioned_marginals(graph, values, by_region(values, self.cell_m), query, self.executor)
        return [interpolated_sigmas(len(k), ix, [cov[k[i]] for i in ix]) for k, ix in zip(keys, idx)]

    def joint_marginals(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        key_sets: Sequence[Sequence[int]],
        stack_mb: int,
        recipes: RecipeOf | None = None,
        places: Mapping[int, np.ndarray] | None = None,
    ) -> list[np.ndarray]:
        """Each key set's joint marginal covariance (blocks in its order): ``gtsam.Marginals`` in
        one piece, or by partitions of ``cell_m`` squares of ``values`` (``recipes`` and ``places``
        as in ``solve``)."""
        if not self.partitioned:
            return one_piece_joint_marginals(graph, values, key_sets, stack_mb)
        part_of = by_region(values, self.cell_m, places)
        return partitioned_joint_marginals(graph, values, part_of, key_sets, self.executor, recipe_of=recipes)


def one_piece_joint_marginals(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, key_sets: Sequence[Sequence[int]], stack_mb: int
) -> list[np.ndarray]:
    """Each key set's joint marginal covariance from ``gtsam.Marginals`` of the whole graph."""

    def compute() -> list[np.ndarray]:
        marginals = gtsam.Marginals(graph, values)
        return [joint_block(marginals, ks) for ks in key_sets]

    return with_large_stack(compute, stack_mb)


def graph_solver(cfg: GraphConfig, nodes: int, executor: Executor | ExecutorConfig | None = None) -> GraphSolver:
    """The solver for a graph of ``nodes`` poses under ``cfg``; ``executor`` runs the partitions."""
    return GraphSolver(nodes > cfg.partition_above_nodes, cfg.partition_cell_m, executor)
