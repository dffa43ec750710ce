"""A synthetic pose graph with known truth, for the solver's benchmarks and tests: laps of a
100 m circle at 1 m spacing, odometry with a 1 % scale error and a yaw random walk, GNSS every 10
nodes, and a Huber loop closure every 20 nodes to the previous lap."""

from __future__ import annotations

import gtsam
import numpy as np

from geoalign.geometry import pose_from_xyz_rpy
from geoalign.graph.config import GnssNoise, OdometryNoise
from geoalign.graph.factors import gnss_factor, loop_factor, node_key, odometry_chain, odometry_increments


def circle_laps(n: int, seed: int = 0) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray]:
    """(graph, initial values from the odometry, (n,4,4) true poses) of ``n`` nodes of run 0."""
    rng = np.random.default_rng(seed)
    ang = np.arange(n) / 100.0
    T = pose_from_xyz_rpy(
        np.column_stack([100 * np.cos(ang), 100 * np.sin(ang), np.zeros(n)]),
        np.column_stack([np.zeros(n), np.zeros(n), ang + np.pi / 2]),
    )
    step = np.linalg.inv(T[:-1]) @ T[1:]
    step[:, :3, 3] *= 1.01
    yaw = pose_from_xyz_rpy(np.zeros((n - 1, 3)), np.column_stack([np.zeros((n - 1, 2)), rng.normal(0, 2e-4, n - 1)]))
    T_odom = np.empty_like(T)
    T_odom[0] = T[0]
    for k in range(1, n):
        T_odom[k] = T_odom[k - 1] @ step[k - 1] @ yaw[k - 1]
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    lap = int(round(2 * np.pi * 100))
    cov = np.diag([1e-4] * 3 + [0.02] * 3) ** 2
    keys = [node_key(0, k) for k in range(n)]
    odometry = odometry_chain(keys, *odometry_increments(T_odom, 0.1 * np.arange(n), OdometryNoise()))
    for k in range(n):
        values.insert(keys[k], gtsam.Pose3(T_odom[k]))
        if k:
            graph.add(odometry[k - 1])
        if k % 10 == 0:
            graph.add(gnss_factor(node_key(0, k), T[k, :3, 3] + rng.normal(0, 0.3, 3), np.full(3, 0.05), GnssNoise()))
        if k % 20 == 0 and k >= lap:
            graph.add(
                loop_factor(node_key(0, k - lap), node_key(0, k), np.linalg.inv(T[k - lap]) @ T[k], cov, "huber", 1.5)
            )
    return graph, values, T
