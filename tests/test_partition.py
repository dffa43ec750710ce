"""The partitioned graph solve (graph/partition.py) against gtsam's monolithic one: a synthetic
loop graph, and the tiny world's GNSS + odometry graph with loop closures between its passes,
both judged against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from geoalign.evaluate.truth.graph import graph_truth_report
from geoalign.graph.build import base_graph
from geoalign.graph.config import GraphConfig
from geoalign.graph.factors import loop_factor, node_key
from geoalign.graph.nodes import run_nodes
from geoalign.graph.partition import by_region, by_sequence, region_solver, solve_partitioned, split
from geoalign.graph.solve import optimize, pose_matrices, robust_two_stage
from geoalign.graph.synthetic import circle_laps
from geoalign.parallel import ExecutorConfig
from geoalign.sim.truth import SimTruth


def laps(n: int, seed: int = 0):
    """Laps of a 100 m circle (graph/synthetic.py): (graph, initial, true poses)."""
    return circle_laps(n, seed)


def test_split_gives_every_factor_one_home_and_cuts_only_at_separators():
    graph, values, _ = laps(1500)
    part_of = by_sequence([[node_key(0, k) for k in range(1500)]], 300)
    partitions, coordinator, separators = split(graph, part_of)
    assert len(partitions) == 5
    assert sum(p.graph.size() for p in partitions) + coordinator.size() == graph.size()
    seps = set(separators)
    for p in partitions:
        assert not (set(p.interior) & seps) and set(p.separators) <= seps
        assert len({part_of[k] for k in p.interior}) == 1  # one partition's interior only
    assert 4 <= len(separators) < 100  # one per chunk boundary, plus the loops that cross one


def test_partitioned_solve_equals_the_monolithic_one_on_laps():
    graph, values, T_true = laps(2000)
    keys = [node_key(0, k) for k in range(2000)]
    mono_values = optimize(graph, values, 100, 256)
    mono = pose_matrices(mono_values, keys)
    part = solve_partitioned(graph, values, by_sequence([keys], 400), ExecutorConfig(workers=1))
    T_part = pose_matrices(part.values, keys)
    assert part.partitions == 5 and part.separators > 0
    # the same minimum: poses within 1 mm (gtsam stops at a 1e-7 relative error change), error as low
    assert np.abs(T_part[:, :3, 3] - mono[:, :3, 3]).max() < 1e-3
    assert part.error <= graph.error(mono_values) * (1 + 1e-6)

    # and it is a solution: far nearer the truth than the drifted odometry it started from
    def rms_xy(P: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((P[:, :2, 3] - T_true[:, :2, 3]) ** 2, axis=1))))

    assert rms_xy(T_part) < 0.5 * rms_xy(pose_matrices(values, keys))


def test_a_separator_only_the_coordinator_touches_moves_too():
    import gtsam

    graph, values, _ = laps(600)
    keys = [node_key(0, k) for k in range(600)]
    part_of = by_sequence([keys], 300)
    # a spur node in its own partition, tied only to the first node of the second block (itself a
    # separator): the factor between them has no interior key, so it goes to the coordinator and
    # no partition holds the spur node
    spur, anchor = node_key(0, 600), keys[300]
    offset = gtsam.Pose3(gtsam.Rot3(), np.array([5.0, 0.0, 0.0]))
    graph.add(gtsam.BetweenFactorPose3(anchor, spur, offset, gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    values.insert(spur, values.atPose3(anchor).compose(offset).compose(gtsam.Pose3(gtsam.Rot3(), np.ones(3))))
    part_of[spur] = 2
    partitions, _, separators = split(graph, part_of)
    assert spur in separators and not any(spur in p.keys for p in partitions)
    mono = optimize(graph, values, 100, 256)
    part = solve_partitioned(graph, values, part_of, ExecutorConfig(workers=1)).values
    assert np.abs(part.atPose3(spur).translation() - mono.atPose3(spur).translation()).max() < 1e-3
    assert np.abs(part.atPose3(spur).translation() - values.atPose3(spur).translation()).max() > 0.5


def test_partitions_in_a_process_pool_give_the_same_poses():
    graph, values, _ = laps(1200)
    keys = [node_key(0, k) for k in range(1200)]
    part_of = by_sequence([keys], 300)
    here = pose_matrices(solve_partitioned(graph, values, part_of, ExecutorConfig(workers=1)).values, keys)
    pool = pose_matrices(solve_partitioned(graph, values, part_of, ExecutorConfig(workers=2)).values, keys)
    assert np.abs(here - pool).max() < 1e-9


@pytest.fixture(scope="module")
def tiny_graph(tiny_store):
    """The tiny world's base graph (odometry, GNSS, tilt prior) and loop closures between its
    passes measured from the truth (2 cm, 0.05 deg), every 8th node of run 0 against the nearest
    node of run 1 within 5 m."""
    cfg = GraphConfig(node_every=2)
    runs = [run_nodes(tiny_store, r, cfg) for r in tiny_store.run_names]
    base, initial = base_graph(runs, cfg)
    truth = SimTruth.of(tiny_store)
    T_true = [truth.world_poses_at(r.run, r.t) for r in runs]
    loops = []
    for a in range(0, len(runs[0]), 8):
        d = np.linalg.norm(T_true[1][:, :2, 3] - T_true[0][a, :2, 3], axis=1)
        b = int(np.argmin(d))
        if d[b] < 5.0:
            loops.append((a, b, np.linalg.inv(T_true[0][a]) @ T_true[1][b]))
    assert len(loops) >= 10
    cov = np.diag([np.deg2rad(0.05)] * 3 + [0.02] * 3) ** 2

    def factor(i: int, kernel: str):
        a, b, T_ab = loops[i]
        return loop_factor(node_key(0, a), node_key(1, b), T_ab, cov, kernel, 1.5 if kernel == "huber" else 2.0)

    return runs, base, initial, loops, factor


def test_partitioned_solve_equals_the_monolithic_one_on_tiny(tiny_store, tiny_graph):
    runs, base, initial, loops, factor = tiny_graph
    keys = [[node_key(r, k) for k in range(len(run))] for r, run in enumerate(runs)]
    solvers = {"mono": optimize, "partitioned": region_solver(100.0, ExecutorConfig(workers=1))}
    poses, reports = {}, {}
    for name, solver in solvers.items():
        values, pruned, _ = robust_two_stage(
            base, initial, len(loops), factor, lambda i, v: 0.0, 30.0, 100, 512, solver=solver
        )
        poses[name] = [pose_matrices(values, k) for k in keys]
        reports[name] = graph_truth_report(tiny_store, [r.t for r in runs], poses[name])
    assert len(set(by_region(initial, 100.0).values())) >= 4  # the world is cut into several regions
    diff = max(np.abs(a[:, :3, 3] - b[:, :3, 3]).max() for a, b in zip(poses["mono"], poses["partitioned"]))
    assert diff < 1e-3
    for key in ("consistency_rms_m", "abs_error_rms_m", "abs_error_map_rms_m"):
        assert abs(reports["mono"][key] - reports["partitioned"][key]) < 1e-3, key
    assert reports["partitioned"]["consistency_rms_m"] < 0.05  # the truth loops make the passes agree


def test_partitioned_marginals_equal_gtsam_marginals():
    import gtsam

    from geoalign.graph.partition_marginals import partitioned_marginals

    graph, values, _ = laps(1500)
    keys = [node_key(0, k) for k in range(1500)]
    solution = optimize(graph, values, 100, 256)
    reference = gtsam.Marginals(graph, solution)
    query = keys[::7] + [keys[-1]]
    part_of = by_sequence([keys], 300)
    _, _, separators = split(graph, part_of)
    assert set(separators) & set(query) and set(query) - set(separators)  # both kinds are asked for
    for workers in (1, 2):  # in this process, and through a pool (the separators' factors pickled back)
        got = partitioned_marginals(graph, solution, part_of, query, ExecutorConfig(workers=workers))
        assert sorted(got) == sorted(query)
        for k in query:
            C = reference.marginalCovariance(k)
            assert np.abs(got[k] - C).max() <= 1e-8 * np.abs(C).max(), k


def test_graph_stage_solves_by_partitions_above_the_threshold(tiny_store, count_calls):
    import dataclasses

    import geoalign.graph.partition as partition
    from geoalign.graph.build import build_self_consistent_graph

    calls = count_calls(partition, "solve_partitioned")
    # the scale fitted to each solve: a partitioned graph is never linearised whole, so it cannot
    # take the joint scale step (graph/scale_fit.py), and both solves must refine alike
    loops_off = dataclasses.replace(GraphConfig().loops, enabled=False)
    cfg = GraphConfig(node_every=2, loops=loops_off, scale_refinements=1, scale_joint=False)
    mono = build_self_consistent_graph(tiny_store, cfg)
    assert not calls  # tiny is far below the default threshold: gtsam's one-piece solve
    part = build_self_consistent_graph(
        tiny_store, dataclasses.replace(cfg, partition_above_nodes=100, partition_cell_m=100.0)
    )
    assert len(calls) == 2  # the GNSS + odometry solve, then the scale refinement's (no loops)
    for a, b in zip(mono.T, part.T):
        assert np.abs(a[:, :3, 3] - b[:, :3, 3]).max() < 1e-3
    for a, b in zip(mono.sigma, part.sigma):  # the marginals too, at two solutions within 1 mm
        assert np.allclose(a, b, rtol=1e-3, atol=0)


def test_solver_settings_at_their_defaults_leave_the_config_digest_as_it_was():
    import dataclasses

    from geoalign.graph.config import digest_fields

    cfg = GraphConfig()
    fields = digest_fields(cfg)
    assert "partition_above_nodes" not in fields and "partition_cell_m" not in fields
    assert fields == {k: v for k, v in dataclasses.asdict(cfg).items() if k in fields}
    assert digest_fields(dataclasses.replace(cfg, partition_cell_m=250.0))["partition_cell_m"] == 250.0
