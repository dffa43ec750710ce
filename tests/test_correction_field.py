"""The correction field: registrations as measurements of the map's misregistration where their
features are (align/correction_field.py), on small problems with exact truth."""

from __future__ import annotations

import gtsam
import numpy as np

from geoalign.align.correction_field import (
    FieldConfig,
    FieldGrid,
    map_pose_sigmas,
    map_poses,
    measurement,
    measurement_error,
    measurement_factor,
    solve_with_field,
)
from geoalign.align.vehicle_to_map import NodeResult
from geoalign.graph.factors import node_key
from geoalign.registration import horizontal_centre


def test_the_feature_centre_is_where_each_horizontal_direction_is_measured():
    rng = np.random.default_rng(0)
    # a wall facing y at y = 20 (x in 0..10), one facing x at x = 30 (y in -5..5), and much ground
    wall_y = np.column_stack([rng.uniform(0, 10, 300), np.full(300, 20.0), rng.uniform(0, 3, 300)])
    wall_x = np.column_stack([np.full(300, 30.0), rng.uniform(-5, 5, 300), rng.uniform(0, 3, 300)])
    ground = np.column_stack([rng.uniform(-40, 40, 3000), rng.uniform(-40, 40, 3000), np.zeros(3000)])
    points = np.vstack([wall_y, wall_x, ground])
    normals = np.vstack(
        [np.tile([0.0, 1.0, 0.0], (300, 1)), np.tile([1.0, 0.0, 0.0], (300, 1)), np.tile([0.0, 0.0, 1.0], (3000, 1))]
    )
    c = horizontal_centre(points, normals)
    # x where the x-facing wall is, y where the y-facing wall is (not their mean, not the ground's)
    assert abs(c[0] - 30.0) < 0.5 and abs(c[1] - 20.0) < 0.5 and c[2] == 0.0
    # one wall only: its direction from it, the other filled by the weighted centroid
    c1 = horizontal_centre(wall_y, np.tile([0.0, 1.0, 0.0], (300, 1)))
    assert abs(c1[1] - 20.0) < 1e-6 and abs(c1[0] - wall_y[:, 0].mean()) < 1e-6


def test_measurement_jacobians_match_numerical_derivatives():
    grid = FieldGrid(0.0, 0.0, 40.0, (5, 5))
    W = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.02, -0.03, 1.2), np.array([50.0, 60.0, 3.0]))
    X = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.01, -0.02, 1.21), np.array([50.5, 59.7, 3.1])).matrix()
    m = measurement(node_key(0, 0), X, np.diag([1e-4] * 3 + [1e-2] * 3), np.array([20.0, -10.0, 0.0]), W.matrix(), grid)
    values = gtsam.Values()
    values.insert(m.pose_key, W)
    rng = np.random.default_rng(1)
    for r in range(5):
        for c in range(5):
            values.insert(grid.key(r, c), rng.normal(size=4) * 0.3)
    A, _ = measurement_factor(m, "huber", 1e6).linearize(values).jacobian()  # whitened
    whiten = np.linalg.cholesky(np.linalg.inv(m.covariance)).T

    def error(v: gtsam.Values) -> np.ndarray:
        return measurement_error(m, v.atPose3(m.pose_key).matrix(), sum(w * v.atVector(k) for k, w in m.corners))

    numeric = []
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = 1e-6
        moved = gtsam.Values(values)
        moved.update(m.pose_key, W.retract(xi))
        numeric.append((error(moved) - error(values)) / 1e-6)
    key_order = list(gtsam.KeyVector([m.pose_key] + [k for k, _ in m.corners]))
    assert key_order[0] == m.pose_key
    # the pose block: whitening is an invertible 4x4 map, so compare unwhitened
    unwhitened = np.linalg.solve(whiten, A[:, :6])
    np.testing.assert_allclose(unwhitened, np.array(numeric).T, atol=1e-4)


def _rigid_at(q: np.ndarray, shear: float) -> np.ndarray:
    """The local rigid transform at q of the field d = (shear * y, 0): rotate by its local yaw
    (-shear / 2) about q, then shift q by d(q)."""
    th = -shear / 2
    E = np.eye(4)
    E[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    E[:2, 3] = q[:2] + np.array([shear * q[1], 0.0]) - E[:2, :2] @ q[:2]
    return E


def _road_between_two_rows_of_features(shear: float, n: int = 80, every: int = 4):
    """A car driving along x between features 30 m to its left and 30 m to its right, a map
    sheared across the road (d_x = shear * y: the features see ±30·shear, the road 0).
    Registrations are exact where their features are: left ones along the first half of the
    drive, right ones along the second (a rigid reading of either is off the same way all along
    its half, so smoothing along the drive cannot average it out). Returns
    (base graph, initial, unaries, T_sc, true map poses)."""
    W_true = np.tile(np.eye(4), (n, 1, 1))
    W_true[:, 0, 3] = 5.0 * np.arange(n)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4] * 3 + [0.002] * 3))
    for k in range(n):
        initial.insert(node_key(0, k), gtsam.Pose3(W_true[k]))
        if k:
            graph.add(
                gtsam.BetweenFactorPose3(
                    node_key(0, k - 1), node_key(0, k), gtsam.Pose3(np.linalg.inv(W_true[k - 1]) @ W_true[k]), odo
                )
            )
    graph.add(
        gtsam.PriorFactorPose3(
            node_key(0, 0), gtsam.Pose3(W_true[0]), gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3] * 3 + [2.0] * 3))
        )
    )
    cov = np.diag([np.deg2rad(0.02) ** 2] * 3 + [0.02**2] * 3)
    unaries = []
    for k in range(0, n, every):
        centre = np.array([0.0, 30.0 if k < n // 2 else -30.0, 0.0])
        X = _rigid_at(W_true[k][:3, 3] + centre, shear) @ W_true[k]
        unaries.append(NodeResult(0, k, X, cov, True, "", False, "", 1.0, 0.02, 0.0, 0.02, 60.0, centre))
    X_true = np.array([_rigid_at(T[:3, 3], shear) @ T for T in W_true])
    return graph, initial, unaries, [W_true], X_true


def test_a_map_sheared_across_the_road_is_followed_to_the_car_from_features_off_it():
    shear = 2e-3  # the features 30 m either side are shifted ±6 cm along the road, the road not
    graph, initial, unaries, T_sc, X_true = _road_between_two_rows_of_features(shear)
    # read as a pose at the car (the reference's unary), each registration is 3 cm off: the
    # shift where the features are, less the field's rotation carried back over the 30 m
    at_car = np.array([np.linalg.norm(u.T_map_vehicle[:2, 3] - X_true[u.node][:2, 3]) for u in unaries])
    assert np.allclose(at_car, 15 * shear, rtol=0.05)
    final, values, grid, pruned = solve_with_field(
        graph, initial, unaries, T_sc, FieldConfig(), (3.0, 2.0), 30.0, 100, 512, 60.0
    )
    assert pruned == []
    keys = [node_key(0, k) for k in range(len(X_true))]
    X = map_poses(values, grid, keys)
    err = np.linalg.norm(X[:, :2, 3] - X_true[:, :2, 3], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.1 * 15 * shear
    sig = map_pose_sigmas(final, values, grid, keys, 10, 512)
    assert sig.shape == (len(keys), 6) and np.all(np.isfinite(sig)) and np.all(sig[:, 3:5] > 0)


def test_the_field_prior_leaves_affine_fields_free_and_charges_curvature_and_twist():
    from geoalign.align.correction_field import field_prior

    grid = FieldGrid(0.0, 0.0, 80.0, (6, 6))
    cfg = FieldConfig(level_sigma_m=1e6, level_sigma_deg=1e6)  # the level prior out of the way
    graph = gtsam.NonlinearFactorGraph()
    for f in field_prior(grid, cfg):
        graph.add(f)

    def error_of(fn) -> float:
        values = gtsam.Values()
        for r in range(6):
            for c in range(6):
                x, y = 80.0 * c, 80.0 * r
                values.insert(grid.key(r, c), np.array(fn(x, y)))
        return graph.error(values)

    affine = error_of(lambda x, y: [0.3 + 1e-3 * x - 2e-3 * y, -0.2 + 5e-4 * y, 0.1, 1e-5 * x])
    bend = error_of(lambda x, y: [1e-4 * x * x, 0.0, 0.0, 0.0])  # second difference 1.3 m, ~5 sigma
    twist = error_of(lambda x, y: [1e-4 * x * y, 0.0, 0.0, 0.0])  # invisible along rows and columns
    assert affine < 1e-6 and bend > 10.0 and twist > 10.0
