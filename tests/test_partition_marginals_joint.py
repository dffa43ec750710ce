"""Joint marginals of key sets on a partitioned graph (graph/partition_marginals.py,
``partitioned_joint_marginals``) against ``gtsam.Marginals`` of the whole graph: the synthetic
field graph of test_partition_field.py (Pose3 poses, 4-vector field nodes, Python measurements as
recipes), with key sets inside one partition, across two, of separators, and mixed."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from test_partition_field import field_graph

import geoalign.graph.partition_marginals as pm
from geoalign.errors import GeoalignError
from geoalign.graph.partition import by_region, split
from geoalign.graph.partition_marginals import partitioned_joint_marginals
from geoalign.parallel import ExecutorConfig


@pytest.fixture(scope="module")
def solved():
    """The field graph at its minimum, cut by 60 m squares, and gtsam's marginals of it whole."""
    graph, initial, grid, recipes = field_graph()
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    values = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    part_of = by_region(values, 60.0, grid.places())
    return graph, values, grid, recipes, part_of, gtsam.Marginals(graph, values)


def reference(marginals: gtsam.Marginals, keys: list[int]) -> np.ndarray:
    joint = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    return np.block([[joint.at(a, b) for b in keys] for a in keys])


def key_sets(graph, values, grid, recipes, part_of):
    """Named key sets of every kind, and the separators' dimension."""
    field = set(grid.places())
    partitions, _, separators = split(graph, part_of, {k: 4 for k in field}, recipes)
    poses = [[k for k in p.interior if k not in field] for p in partitions]
    nodes = [[k for k in p.interior if k in field] for p in partitions]
    a, b = next((i, j) for i in range(len(partitions)) for j in range(i + 1, len(partitions)) if poses[i] and poses[j])
    held = {k for p in partitions for k in p.separators}
    orphan = next(k for k in separators if k not in held)  # only the coordinator's factors touch it
    local = next(i for i, p in enumerate(partitions) if poses[i] and nodes[i] and p.separators)
    sets = {
        "two interiors": [poses[a][0], poses[b][-1], poses[a][1]],
        "separators": [separators[0], orphan, separators[-1]],
        "one partition": [poses[local][0], nodes[local][0], *partitions[local].separators[:2]],
        "interior and others' separators": [
            poses[a][0],
            *[k for k in separators if k not in partitions[a].separators][:2],
        ],
    }
    # the map-consistent pose's sets: W and the four grid nodes at the car, every 20th pose
    for k in range(0, 240, 20):
        W = values.atPose3(k).translation()
        sets[f"car {k}"] = [k] + [c for c, _ in grid.corners(W[:2])]
    assert any(k in field for k in separators) and any(k not in field for k in separators)
    dof = sum(4 if k in field else 6 for k in separators)
    return sets, dof, partitions


@pytest.mark.parametrize("workers", [1, 2])
def test_joint_marginals_equal_gtsams_whole_graph(solved, workers, monkeypatch):
    graph, values, grid, recipes, part_of, marginals = solved
    sets, dof, partitions = key_sets(graph, values, grid, recipes, part_of)
    home = {k: i for i, p in enumerate(partitions) for k in p.interior}
    # the car's sets include one across partitions and one with a separator
    cars = [ks for name, ks in sets.items() if name.startswith("car")]
    assert any(len({home.get(k, -1) for k in ks}) > 1 for ks in cars)
    assert any(any(k not in home for k in ks) for ks in cars)
    made = []

    class Counted(pm.SeparatorMarginal):
        def __init__(self, *args):
            super().__init__(*args)
            made.append(self)

    monkeypatch.setattr(pm, "SeparatorMarginal", Counted)
    # a pool (workers=2): the partitions, with the measurements' recipes, pickled to the workers
    got = partitioned_joint_marginals(
        graph, values, part_of, list(sets.values()), ExecutorConfig(workers=workers), recipe_of=recipes
    )
    assert len(got) == len(sets)
    for (name, ks), G in zip(sets.items(), got):
        C = reference(marginals, ks)
        assert G.shape == C.shape, name
        assert np.abs(G - C).max() <= 1e-8 * np.abs(C).max(), name
    # the cross-partition block is not zero: it comes from A1 Σ A2^T, not from one partition
    C = got[0]
    assert np.abs(C[:6, 6:12]).max() > 1e-3 * np.abs(C).max()
    # the driver never forms Σ over every separator: a block per partition with sets inside it,
    # and for the sets that cross, only as many columns as they have rows, 256 at a time
    (marginal,) = made

    def inside(ks: list[int]) -> int | None:
        """The partition a set lies inside (its interior and its separators), if one."""
        homes = {home[k] for k in ks if k in home}
        p = homes.pop() if len(homes) == 1 else None
        return p if p is not None and all(k in home or k in partitions[p].separators for k in ks) else None

    assert marginal.n == dof and 0 < marginal.blocks <= len({inside(ks) for ks in sets.values()} - {None})
    crossing = [G.shape[0] for ks, G in zip(sets.values(), got) if inside(ks) is None]
    assert marginal.columns == sum(crossing) and 0 < marginal.widest <= min(sum(crossing), 256 + max(crossing)) < dof


def test_small_batches_and_one_partition_give_the_same_joints(solved):
    graph, values, grid, recipes, part_of, marginals = solved
    sets, _, _ = key_sets(graph, values, grid, recipes, part_of)
    chosen = [sets["one partition"], sets["two interiors"], sets["car 40"]]
    # a task keeps at most 12 interior dimensions per elimination: one set (or less) at a time
    small = partitioned_joint_marginals(graph, values, part_of, chosen, recipe_of=recipes, max_query_dim=12)
    whole = partitioned_joint_marginals(
        graph, values, {k: 0 for k in part_of}, chosen, recipe_of=recipes
    )  # no separators
    for ks, a, b in zip(chosen, small, whole):
        C = reference(marginals, ks)
        assert np.abs(a - C).max() <= 1e-8 * np.abs(C).max()
        assert np.abs(b - C).max() <= 1e-8 * np.abs(C).max()


def test_unknown_or_repeated_keys_are_refused(solved):
    graph, values, _, recipes, part_of, _ = solved
    with pytest.raises(GeoalignError, match="not in the graph"):
        partitioned_joint_marginals(graph, values, part_of, [[0, 10_000]], recipe_of=recipes)
    with pytest.raises(GeoalignError, match="twice"):
        partitioned_joint_marginals(graph, values, part_of, [[0, 1, 0]], recipe_of=recipes)
