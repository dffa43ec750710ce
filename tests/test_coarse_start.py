"""The coarse start's voting and pose moves, and the degenerate stretches' shared information, on
inputs made here with known answers."""

from __future__ import annotations

import numpy as np

from geoalign.align.coarse_start import (
    CoarseStartConfig,
    NodeSearch,
    apply_offsets,
    inverse_offsets,
    tile_starts,
    vote,
)
from geoalign.align.node_result import NodeResult
from geoalign.align.vehicle_to_map import (
    VehicleToMapConfig,
    shared_stretches,
    widened_for_marginals,
)


def _search(x: float, y: float, d: tuple[float, float], dyaw: float = 0.0, accepted: bool = True) -> NodeSearch:
    return NodeSearch(np.array([x, y]), np.array(d), dyaw, accepted)


def test_each_place_takes_the_median_of_the_accepted_searches_near_it():
    cfg = CoarseStartConfig(radius_m=50.0, min_votes=3, max_radius_m=400.0)
    west = [_search(x, 0.0, (2.0 + 0.1 * i, -1.0)) for i, x in enumerate((0.0, 10.0, 20.0, 30.0))]
    outlier = [_search(15.0, 0.0, (9.0, 9.0)), _search(25.0, 0.0, (-9.0, 9.0), accepted=False)]
    east = [_search(x, 0.0, (-1.0, 0.5), np.radians(1.0)) for x in (300.0, 310.0, 320.0)]
    out = vote(west + outlier + east, np.array([[15.0, 0.0], [310.0, 0.0], [160.0, 0.0]]), cfg)
    np.testing.assert_allclose(out[0], [2.2, -1.0, 0.0])  # the outlier is outvoted, the declined one ignored
    np.testing.assert_allclose(out[1], [-1.0, 0.5, np.radians(1.0)])
    assert np.all(np.isfinite(out[2]))  # far from both: the radius widens until it finds votes
    assert not vote([], np.zeros((2, 2)), cfg).any()  # no accepted search: nothing moves


def test_an_offset_moves_and_turns_each_pose_about_its_own_position():
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = [10.0, 5.0, 1.0]
    moved = apply_offsets(T, np.array([[1.0, 2.0, 0.0], [0.5, -0.5, np.pi / 2]]))
    np.testing.assert_allclose(moved[0, :3, 3], [1.0, 2.0, 0.0])
    np.testing.assert_allclose(moved[1, :3, 3], [10.5, 4.5, 1.0])
    np.testing.assert_allclose(moved[1, :2, 0], [0.0, 1.0], atol=1e-12)  # heading turned by 90°


def test_tile_starts_are_the_inverse_of_the_offset_at_the_tile():
    """A point moved by a vehicle-to-map offset (centred frame) comes back under the tile's start;
    with nothing to search, tiles start at identity."""
    offsets = np.array([[1.5, -0.7, np.radians(2.0)], [0.0, 0.0, 0.0]])
    x = np.array([3.0, -4.0, 1.0])
    c, s = np.cos(offsets[0, 2]), np.sin(offsets[0, 2])
    moved = np.array([c * x[0] - s * x[1] + 1.5, s * x[0] + c * x[1] - 0.7, 1.0])
    K = inverse_offsets(offsets)
    np.testing.assert_allclose(K[0, :3, :3] @ moved + K[0, :3, 3], x, atol=1e-12)
    np.testing.assert_array_equal(K[1], np.eye(4))
    starts = tile_starts(None, np.zeros(3), np.zeros((0, 3)), np.zeros((3, 2)), CoarseStartConfig())  # type: ignore[arg-type]
    np.testing.assert_array_equal(starts, np.tile(np.eye(4), (3, 1, 1)))


def _result(run: int, node: int, degenerate: bool) -> NodeResult:
    return NodeResult(
        run,
        node,
        np.eye(4),
        np.eye(6),
        True,
        "",
        degenerate,
        "tx" if degenerate else "",
        0.9,
        0.1,
        0.1,
        0.05,
        30.0,
        np.zeros(3),
    )


def test_consecutive_degenerate_registrations_share_one_stretchs_information():
    flags = [(0, 0, False), (0, 10, True), (0, 20, True), (0, 30, True), (0, 40, False), (0, 50, True), (1, 0, True)]
    results = [_result(r, k, d) for r, k, d in flags]
    scales = [u.covariance[0, 0] for u in shared_stretches(results[::-1])[::-1]]  # order does not matter
    assert scales == [1.0, 3.0, 3.0, 3.0, 1.0, 1.0, 1.0]  # a run boundary ends a stretch


def test_a_stretchs_correlated_errors_widen_each_members_along_track_variance_by_its_overlapping_neighbours():
    flags = [(0, 0, False), (0, 10, True), (0, 20, True), (0, 30, True), (0, 40, True), (0, 50, False), (1, 0, True)]
    results = [_result(r, k, d) for r, k, d in flags]
    T_sc = [np.tile(np.eye(4), (60, 1, 1)), np.tile(np.eye(4), (1, 1, 1))]
    T_sc[0][:, 0, 3] = 3.0 * np.arange(60)  # nodes 3 m apart: the members lie 30 m apart
    cfg = VehicleToMapConfig()  # rho0 0.7, reach 120 m (twice the 60 m submap range)
    out = widened_for_marginals(results, T_sc, cfg, target_from_points=False)
    assert out is not None and cfg.degenerate_error_correlation == 0.7 and max(cfg.submap_ranges_m) == 60
    # weights 1 - d / 120 to the others: 0.75, 0.5, 0.25 at the ends, 0.75 + 0.75 + 0.5 inside
    np.testing.assert_allclose([u.covariance[3, 3] for u in out], [1.0, 2.05, 2.4, 2.4, 2.05, 1.0, 1.0])
    for u in out:  # only the along-track variance: across the road and in yaw they stay
        np.testing.assert_array_equal(np.delete(np.diag(u.covariance), 3), np.ones(5))
        assert np.count_nonzero(u.covariance - np.diag(np.diag(u.covariance))) == 0
    assert all(np.array_equal(u.covariance, np.eye(6)) for u in results)  # the inputs are left as they were


def test_a_points_targets_shared_error_widens_every_registration_by_its_neighbours_of_any_run():
    """Against a target gridded from airborne points, every accepted registration's horizontal
    variances grow by rho0 times its overlap with the others (of any run: they see the same
    walls), added to a degenerate stretch's along-track term; against the DSM as it is only the
    stretch's term stays, and the inputs are left as they were."""
    flags = [(0, 0, False), (0, 1, True), (0, 2, True), (1, 0, False)]
    results = [_result(r, k, d) for r, k, d in flags]
    T_sc = [np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (1, 1, 1))]
    T_sc[0][:, 0, 3] = [0.0, 10.0, 20.0]  # run 0 along x, 10 m apart
    T_sc[1][0, :2, 3] = [0.0, 14.0]  # run 1's node 14 m from run 0's first: 30 m from its third (none)
    cfg = VehicleToMapConfig(points_error_correlation=0.8, points_error_reach_m=20.0)
    out = widened_for_marginals(results, T_sc, cfg, target_from_points=True)
    # overlaps 1 - d / 20: 0-1 0.5, 0-(run 1) 0.3, 1-2 0.5, 1-(run 1) |(10, -14)| = 17.2 m -> 0.14
    w = np.array([0.5 + 0.3, 0.5 + 0.5 + (1 - np.hypot(10, 14) / 20), 0.5, 0.3 + (1 - np.hypot(10, 14) / 20)])
    stretch = np.array([0.0, 0.7 * (1 - 10 / 120), 0.7 * (1 - 10 / 120), 0.0])  # 1 and 2 are one stretch
    np.testing.assert_allclose([u.covariance[3, 3] for u in out], 1 + stretch + 0.8 * w)
    np.testing.assert_allclose([u.covariance[4, 4] for u in out], 1 + 0.8 * w)
    for u in out:  # height, roll, pitch and yaw stay
        np.testing.assert_array_equal(np.diag(u.covariance)[[0, 1, 2, 5]], np.ones(4))
    dsm_as_is = widened_for_marginals(results, T_sc, cfg, target_from_points=False)
    assert dsm_as_is is not None
    np.testing.assert_allclose([u.covariance[3, 3] for u in dsm_as_is], 1 + stretch)
    np.testing.assert_allclose([u.covariance[4, 4] for u in dsm_as_is], 1.0)
    assert all(np.array_equal(u.covariance, np.eye(6)) for u in results)
