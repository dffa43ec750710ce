"""Trajectory metrics against hand-made poses: where passes meet, their consistency, absolute
errors and RMS. Every expected number is derived by hand in a comment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geoalign.evaluate.trajectory_metrics import absolute_errors, consistency, pass_pairs, rms


def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis, deg: float) -> np.ndarray:
    """Rodrigues: rotation by ``deg`` about the unit vector ``axis``."""
    k = np.asarray(axis, dtype=np.float64)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * K + (1.0 - math.cos(a)) * K @ K


def pose(R: np.ndarray = np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def track(xy) -> np.ndarray:
    """(N,4,4) poses at the (N,2) positions, level, heading +x."""
    xy = np.asarray(xy, dtype=np.float64)
    T = np.tile(np.eye(4), (len(xy), 1, 1))
    T[:, :2, 3] = xy
    return T


# ---------------------------------------------------------------- pass_pairs


def test_two_runs_crossing_meet_once_at_the_nearest_pose():
    # run 0 drives along y = 0 from x = 0 to 20 (1 m, 1 s apart); run 1 drives along x = 10 with
    # y = -9.6, -8.6, ..., 10.4 (index k at y = k - 9.6), an hour later.
    run0 = track([(x, 0.0) for x in range(21)])
    run1 = track([(10.0, k - 9.6) for k in range(21)])
    t = [np.arange(21.0), 3600.0 + np.arange(21.0)]
    pairs = pass_pairs(t, [run0, run1], radius=1.5, every_m=2.0)
    # Run 0 is sampled every 2 m: i = 0, 2, ..., 18. Only i = 10, at (10, 0), has run 1 within
    # 1.5 m (the others are >= 2 m from x = 10): k = 9 (y = -0.6, 0.6 m), k = 10 (y = 0.4, 0.4 m)
    # and k = 11 (y = 1.4, 1.4 m); the nearest, k = 10, is kept. Run 1's samples find run 0 too,
    # but a pair is counted once (from the lower run), and neither run meets itself: its
    # neighbours are 1 s away, under the 30 s separation.
    assert pairs == [(0, 10, 1, 10)]


def test_one_run_meets_itself_only_after_the_separation_time():
    # Out along y = 0 (pose k at (k, 0), k = 0..10), then back on a lane 1 m over (pose k at
    # (21 - k, 1), k = 11..21), 1 m and 1 s per pose: arc length and time of pose k are both k.
    xy = [(k, 0.0) for k in range(11)] + [(21 - k, 1.0) for k in range(11, 22)]
    T = track(xy)
    t = [np.arange(22.0)]
    pairs = pass_pairs(t, [T], radius=1.5, every_m=2.0, min_separation_s=9.5)
    # Samples i = 0, 2, ..., 20. Going out at (x, 0) = pose x, the lane back passes (x, 1) at pose
    # 21 - x, 1 m away, 21 - 2x s later; (x +- 1, 1) are sqrt(2) = 1.41 m away, poses 21 - x -+ 1.
    #   i = 0: 21 s later at pose 21 -> (0, 0, 0, 21)
    #   i = 2: 17 s later at pose 19 -> (0, 2, 0, 19)
    #   i = 4: 13 s later at pose 17 -> (0, 4, 0, 17)
    #   i = 6: pose 15 is only 9 s later (< 9.5 s); pose 16 at (5, 1), sqrt(2) m and 10 s away, is
    #          the nearest that counts -> (0, 6, 0, 16)
    #   i = 8, 10: every neighbour is under 9.5 s away; i >= 12 are on the way back, and only
    #          later poses count: those are 1-2 s away.
    assert pairs == [(0, 0, 0, 21), (0, 2, 0, 19), (0, 4, 0, 17), (0, 6, 0, 16)]
    # with a separation longer than any revisit (21 s), the run never meets itself
    assert pass_pairs(t, [T], radius=1.5, every_m=2.0, min_separation_s=22.0) == []


# ---------------------------------------------------------------- consistency


def test_consistency_is_the_rms_of_the_relative_pose_errors():
    # truth: run 0 with three poses, run 1 with two
    true0 = np.stack(
        [pose(rot_z(10.0), (0.0, 0.0, 0.0)), pose(rot_z(95.0), (20.0, 5.0, 0.5)), pose(rot_z(-30.0), (3.0, 1.0, 0.0))]
    )
    true1 = np.stack([pose(rot_z(170.0), (50.0, 50.0, 1.0)), pose(rot_z(-80.0), (1.0, 2.0, 0.2))])
    # the estimate is the truth moved as a whole (which consistency must ignore), with two poses
    # further perturbed in their own frame:
    #   run 1 pose 1 by 0.3 m (0.18, -0.24, 0: a 3-4-5 triangle) and 2 deg about a tilted axis
    #   run 0 pose 1 by 0.4 m (straight up) and 1 deg about x
    G = pose(rot_z(30.0) @ rot_x(1.0), (100.0, -50.0, 2.0))
    E1 = pose(rot_axis((0.6, 0.0, 0.8), 2.0), (0.18, -0.24, 0.0))
    E2 = pose(rot_x(1.0), (0.0, 0.0, 0.4))
    est0, est1 = G @ true0, G @ true1
    est1[1] = est1[1] @ E1
    est0[1] = est0[1] @ E2
    T_true, T_est = [true0, true1], [est0, est1]
    # pair (0, 0, 1, 1): rel_est = inv(G T00) G T11 E1 = rel_true E1, so the error is E1:
    # 0.3 m and 2 deg. Pair (0, 2, 0, 1) the same way: E2, 0.4 m and 1 deg.
    trans, rot = consistency(T_est, T_true, [(0, 0, 1, 1)])
    assert trans == pytest.approx(0.3, abs=1e-9)
    assert rot == pytest.approx(2.0, abs=1e-9)
    # both pairs: sqrt((0.3^2 + 0.4^2) / 2) = sqrt(0.125) = 0.35355339 m and
    # sqrt((2^2 + 1^2) / 2) = sqrt(2.5) = 1.58113883 deg
    trans, rot = consistency(T_est, T_true, [(0, 0, 1, 1), (0, 2, 0, 1)])
    assert trans == pytest.approx(0.35355339, abs=1e-8)
    assert rot == pytest.approx(1.58113883, abs=1e-8)
    # a pair between two unperturbed poses (0, 0, 1, 0) adds a zero: sqrt((0.09 + 0.16 + 0) / 3) =
    # sqrt(0.083333) = 0.28867513 m and sqrt((4 + 1 + 0) / 3) = 1.29099445 deg
    trans, rot = consistency(T_est, T_true, [(0, 0, 1, 1), (0, 2, 0, 1), (0, 0, 1, 0)])
    assert trans == pytest.approx(0.28867513, abs=1e-8)
    assert rot == pytest.approx(1.29099445, abs=1e-8)


def test_consistency_of_a_moved_copy_of_the_truth_is_zero():
    T = [track([(0.0, 0.0), (5.0, 0.0), (10.0, 1.0)])]
    G = pose(rot_z(-45.0), (7.0, 8.0, 9.0))
    trans, rot = consistency([G @ T[0]], T, [(0, 0, 0, 2)])
    assert trans == pytest.approx(0.0, abs=1e-9) and rot == pytest.approx(0.0, abs=1e-9)


def test_consistency_without_pairs_is_nan():
    T = [track([(0.0, 0.0), (1.0, 0.0)])]
    trans, rot = consistency(T, T, [])
    assert math.isnan(trans) and math.isnan(rot)


# ---------------------------------------------------------------- absolute errors


def test_absolute_errors_are_horizontal_distance_and_wrapped_yaw():
    T_true = np.stack(
        [
            pose(rot_z(40.0), (10.0, 20.0, 5.0)),
            pose(rot_z(179.0), (0.0, 0.0, 0.0)),
            pose(rot_z(-170.0), (1.0, 1.0, 1.0)),
            pose(rot_z(-20.0), (0.0, 0.0, 0.0)),
            pose(rot_z(90.0), (0.0, 0.0, 0.0)),
        ]
    )
    T_est = np.stack(
        [
            pose(rot_z(40.0), (13.0, 24.0, 15.0)),  # 3-4-5 horizontally; the 10 m up does not count; yaw 0
            pose(rot_z(-179.0), (0.6, -0.8, 0.0)),  # 1 m; -179 - 179 = -358 wraps to 2 deg
            pose(rot_z(175.0), (1.0, 1.0, 1.0)),  # 0 m; 175 - (-170) = 345 wraps to -15 deg: 15
            pose(rot_z(10.0) @ rot_y(3.0) @ rot_x(5.0), (0.0, 0.0, 0.0)),  # pitch and roll leave yaw: 30 deg
            pose(rot_z(-90.0), (0.0, 0.0, 0.0)),  # a half turn: 180 deg
        ]
    )
    pos, yaw = absolute_errors(T_est, T_true)
    assert pos.shape == (5,) and yaw.shape == (5,)
    np.testing.assert_allclose(pos, [5.0, 1.0, 0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(yaw, [0.0, 2.0, 15.0, 30.0, 180.0], atol=1e-9)


# ---------------------------------------------------------------- rms


def test_rms_of_known_numbers_and_of_nothing():
    assert rms(np.array([3.0, 4.0])) == pytest.approx(3.53553391, abs=1e-8)  # sqrt((9 + 16) / 2)
    assert rms(np.array([1.0, -1.0, 1.0, -1.0])) == pytest.approx(1.0, abs=1e-12)  # signs do not matter
    assert rms(np.array([1.0, 2.0, 3.0, 4.0, 5.0])) == pytest.approx(3.31662479, abs=1e-8)  # sqrt(55 / 5)
    assert rms(np.array([-2.0])) == pytest.approx(2.0, abs=1e-12)
    assert math.isnan(rms(np.array([])))
