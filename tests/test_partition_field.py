"""The partitioned solve (graph/partition.py) on the map-consistent graph's field form: Pose3 and
4-vector variables, Python ``CustomFactor`` measurements sent to the workers as recipes, linear
field-prior factors; against gtsam's monolithic LM, and through vehicle-to-map's solve and
sigmas on tiny (the field form's by joint marginals, graph/partition_marginals.py)."""

from __future__ import annotations

import dataclasses
import pickle

import gtsam
import numpy as np
import pytest

import geoalign.graph.partition as partition
import geoalign.graph.solver as solver
from geoalign.align.correction_field import (
    FieldConfig,
    FieldGrid,
    compose,
    field_prior,
    measurement,
    measurement_factor,
)
from geoalign.align.node_result import NodeResult
from geoalign.align.vehicle_to_map import VehicleToMapConfig, map_consistent_graph
from geoalign.graph.build import base_graph
from geoalign.graph.config import GraphConfig
from geoalign.graph.factors import node_key
from geoalign.graph.nodes import run_nodes
from geoalign.graph.partition import PartitionSolveConfig, Recipe, Recipes, by_region, solve_partitioned, split
from geoalign.graph.solve import optimize, pose_matrices
from geoalign.graph.stage import SelfConsistentGraph
from geoalign.parallel import ExecutorConfig, using
from geoalign.sim.truth import SimTruth
from geoalign.types import Trajectory, TrajectorySet


def true_field(q: np.ndarray) -> np.ndarray:
    """A smooth map misregistration [dx, dy, dz, dyaw] at the place q."""
    return np.array([0.8 + 0.003 * q[0], -0.5 + 0.002 * q[1], 0.1, 0.002 + 1e-5 * q[0]])


def field_graph(n: int = 240, seed: int = 0):
    """A 100 m circle of ``n`` poses (odometry, GNSS-like priors every 30th) with a correction
    field on a 40 m grid and a field measurement at every 4th pose, its features 15 m to the
    side: (graph, initial, grid, recipes)."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    W = [gtsam.Pose3(gtsam.Rot3.Yaw(t + np.pi / 2), np.array([100 * np.cos(t), 100 * np.sin(t), 0.0])) for t in a]
    graph = gtsam.NonlinearFactorGraph()
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.002] * 3 + [0.02] * 3))
    for k in range(n - 1):
        graph.add(gtsam.BetweenFactorPose3(k, k + 1, W[k].between(W[k + 1]), odo))
    gnss = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05] * 3 + [1.0] * 3))
    for k in range(0, n, 30):
        graph.add(gtsam.PriorFactorPose3(k, W[k].compose(gtsam.Pose3.Expmap(0.1 * rng.standard_normal(6))), gnss))
    T = np.array([w.matrix() for w in W])
    grid = FieldGrid.covering(T[:, :2, 3], 20.0, 40.0)
    for f in field_prior(grid, FieldConfig(spacing_m=40.0)):
        graph.add(f)
    recipes = Recipes()
    c = np.array([15.0, 8.0, 1.5])
    cov = np.diag([1e-4, 1e-4, 3e-5, 0.03**2, 0.03**2, 0.05**2])
    for k in range(0, n, 4):
        q = (T[k, :3, :3] @ c + T[k, :3, 3])[:2]
        X = compose(T[k], true_field(q)) @ gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), cov)).matrix()
        m = measurement(k, X, cov, c, T[k], grid)
        graph.add(recipes.make(Recipe(measurement_factor, (m, "huber", 3.0))))
    initial = gtsam.Values()
    for k, w in enumerate(W):
        initial.insert(
            k, w.compose(gtsam.Pose3.Expmap(np.r_[0.005 * rng.standard_normal(3), 0.3 * rng.standard_normal(3)]))
        )
    for key in grid.places():
        initial.insert(key, np.zeros(4))
    return graph, initial, grid, recipes


def test_split_sends_python_factors_as_recipes_and_every_partition_pickles():
    graph, initial, grid, recipes = field_graph()
    part_of = by_region(initial, 60.0, grid.places())
    dims = {k: 4 for k in grid.places()}
    partitions, coordinator, separators = split(graph, part_of, dims, recipes)
    assert len(partitions) >= 4
    assert any(k in dims for k in separators)  # field nodes are cut too
    # and some separators only the coordinator's factors touch (three cut field nodes in a row):
    # the driver moves those itself
    assert set(separators) - {k for p in partitions for k in p.separators}
    assert sum(p.graph.size() + len(p.recipes) for p in partitions) + coordinator.size() == graph.size()
    assert sum(len(p.recipes) for p in partitions) > 0
    for p in partitions:
        assert not any(isinstance(p.graph.at(i), gtsam.CustomFactor) for i in range(p.graph.size()))
        back = pickle.loads(pickle.dumps(p)).loaded()  # as a worker gets and loads it
        assert back.graph.size() == p.graph.size() + len(p.recipes) and not back.recipes
        assert set(back.vector_dims) == set(p.keys) & set(dims)
    assert not split(graph, part_of, dims)[0][0].recipes  # without recipe_of: the factors themselves


def test_partitioned_field_solve_equals_gtsams_monolithic_lm():
    graph, initial, grid, recipes = field_graph()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    mono = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    cfg = PartitionSolveConfig(relative_error_tol=1e-12, step_tol=1e-9)
    part_of = by_region(initial, 60.0, grid.places())
    # a process pool: the partitions, and the recipes in them, are pickled to the workers
    res = solve_partitioned(graph, initial, part_of, ExecutorConfig(workers=2), cfg, recipes)
    assert res.partitions >= 4 and res.separators > 0
    poses = np.array([res.values.atPose3(k).translation() for k in range(240)])
    ref = np.array([mono.atPose3(k).translation() for k in range(240)])
    assert np.abs(poses - ref).max() < 1e-6
    field = np.array([res.values.atVector(k) for k in grid.places()])
    field_ref = np.array([mono.atVector(k) for k in grid.places()])
    assert np.abs(field - field_ref).max() < 1e-6
    assert abs(res.error - graph.error(mono)) <= 1e-9 * graph.error(mono)
    # and it solved: the start's 0.3 m noise is gone, the field's level found
    assert np.abs(poses - np.array([initial.atPose3(k).translation() for k in range(240)])).max() > 0.3
    assert np.abs(field[:, 0].mean() - 0.8) < 0.3


@pytest.fixture(scope="module")
def tiny_sc(tiny_store):
    return tiny_inputs(tiny_store)


def tiny_inputs(tiny_store):
    """tiny's GNSS + odometry graph solved (as the self-consistent graph, without loops) and
    registrations made from the truth with a smooth misregistration and 3 cm noise:
    (self-consistent graph, registrations, graph config)."""
    cfg = GraphConfig(node_every=2)
    runs = [run_nodes(tiny_store, r, cfg) for r in tiny_store.run_names]
    base, initial = base_graph(runs, cfg)
    values = optimize(base, initial, 100, 512)
    T = [pose_matrices(values, [node_key(r, k) for k in range(len(run))]) for r, run in enumerate(runs)]
    sc = SelfConsistentGraph(
        runs,
        TrajectorySet(tuple(Trajectory(r.run, r.t, t, np.zeros((len(r), 6)), r.spin) for r, t in zip(runs, T))),
        [],
    )
    truth = SimTruth.of(tiny_store)
    rng = np.random.default_rng(1)
    cov = np.diag([1e-5, 1e-5, 3e-5, 0.03**2, 0.03**2, 0.05**2])
    c = np.array([12.0, 6.0, 2.0])
    results = []
    for r, run in enumerate(runs):
        W = truth.world_poses_at(run.run, run.t)
        for k in range(0, len(run), 10):
            q = (W[k, :3, :3] @ c + W[k, :3, 3])[:2]
            X = compose(W[k], true_field(q)) @ gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), cov)).matrix()
            results.append(NodeResult(r, k, X, cov, True, "", False, "", 1.0, 0.05, 0.0, 0.03, 30.0, c))
    return sc, results, cfg


@pytest.mark.parametrize("unaries", ["field", "pose"])
def test_map_consistent_graph_solves_by_partitions_above_the_threshold(tiny_sc, unaries, count_calls):
    sc, results, graph_cfg = tiny_sc
    cfg = VehicleToMapConfig(unaries=unaries)
    calls = count_calls(partition, "solve_partitioned")
    joint_calls = count_calls(solver, "partitioned_joint_marginals")
    mono, mono_sigmas, mono_pruned = map_consistent_graph(sc, results, graph_cfg, cfg)
    assert not calls and not joint_calls  # tiny is far below the default threshold
    lowered = dataclasses.replace(graph_cfg, partition_above_nodes=100, partition_cell_m=100.0)
    with using(ExecutorConfig(workers=2)) as ex:  # the stage's executor: a pool, so the recipes are pickled
        part, part_sigmas, part_pruned = map_consistent_graph(sc, results, lowered, cfg, executor=ex)
    # field: the free-scale pass and the final graph, each Huber then Cauchy; pose: Huber, Cauchy
    assert len(calls) == (4 if unaries == "field" else 2)
    # the field form's sigmas: one partitioned joint-marginal pass for all runs (pose: one key at a time)
    assert len(joint_calls) == (1 if unaries == "field" else 0)
    assert part_pruned == mono_pruned
    for a, b in zip(mono, part):
        assert np.abs(a[:, :3, 3] - b[:, :3, 3]).max() < 1e-3
    assert mono_sigmas is not None and part_sigmas is not None
    for a, b in zip(mono_sigmas, part_sigmas):  # by partitions, at poses within 1 mm
        assert np.allclose(a, b, rtol=1e-3, atol=0)
