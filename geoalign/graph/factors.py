"""gtsam factors of the self-consistent graph: odometry, GNSS, loop closures, and their noise."""

from __future__ import annotations

import gtsam
import numpy as np

from geoalign.geometry import invert
from geoalign.graph.config import GnssNoise, OdometryNoise


def node_key(run_index: int, node: int) -> int:
    """One gtsam key per node; runs get their own symbol character range (a, b, c, ...)."""
    return (
        gtsam.symbol(chr(ord("a") + run_index), node)
        if run_index < 26
        else gtsam.symbol("z", run_index * 10_000_000 + node)
    )


def odometry_sigmas(T_a: np.ndarray, T_b: np.ndarray, dt: float | np.ndarray, noise: OdometryNoise) -> np.ndarray:
    """[rx, ry, rz, tx, ty, tz] sigmas of the increment from odometry pose a to b: (6,) for one
    pair of (4,4) poses, (N,6) for N pairs."""
    dist = np.linalg.norm(np.asarray(T_b)[..., :3, 3] - np.asarray(T_a)[..., :3, 3], axis=-1)
    tilt = np.full_like(dist, np.deg2rad(noise.tilt_deg))
    yaw = np.broadcast_to(np.deg2rad(noise.floor_deg + noise.yaw_deg_per_s * np.asarray(dt, dtype=float)), dist.shape)
    return np.stack(
        [
            tilt,
            tilt,
            yaw,
            noise.floor_m + noise.translation_per_m * dist,
            noise.floor_m + noise.lateral_per_m * dist,
            noise.floor_m + noise.vertical_per_m * dist,
        ],
        axis=-1,
    )


def odometry_increments(T_odom: np.ndarray, t: np.ndarray, noise: OdometryNoise) -> tuple[np.ndarray, np.ndarray]:
    """A run's consecutive odometry increments ``Z_k = T_{k-1}⁻¹ T_k`` (N-1,4,4) and their sigmas
    (N-1,6), computed for the whole chain at once."""
    return invert(T_odom[:-1]) @ T_odom[1:], odometry_sigmas(T_odom[:-1], T_odom[1:], np.diff(t), noise)


def odometry_chain(keys: list[int], Z: np.ndarray, sigmas: np.ndarray) -> list:
    """One run's odometry chain: a between factor from each of ``keys`` to the next, with the
    increments ``Z`` and ``sigmas`` of ``odometry_increments``."""
    return [
        gtsam.BetweenFactorPose3(keys[k], keys[k + 1], gtsam.Pose3(Z[k]), gtsam.noiseModel.Diagonal.Sigmas(sigmas[k]))
        for k in range(len(Z))
    ]


def gnss_sigma(reported: np.ndarray, noise: GnssNoise) -> np.ndarray:
    return np.maximum(np.asarray(noise.sigma_floor_m), noise.sigma_scale * reported)


def gnss_factor(k: int, xyz: np.ndarray, reported_sigma: np.ndarray, noise: GnssNoise):
    base = gtsam.noiseModel.Diagonal.Sigmas(gnss_sigma(reported_sigma, noise))
    robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(noise.huber_k), base)
    return gtsam.GPSFactor(k, np.asarray(xyz, dtype=float), robust)


def robust_gaussian(covariance: np.ndarray, kernel: str, k: float):
    """A Gaussian noise model under a Huber (convex: safe from a far initial guess) or Cauchy
    (redescending: ignores outliers) kernel of width ``k`` sigmas."""
    m = gtsam.noiseModel.mEstimator
    create = {"huber": m.Huber.Create, "cauchy": m.Cauchy.Create}[kernel]  # the classes' join has no Create
    return gtsam.noiseModel.Robust.Create(create(k), gtsam.noiseModel.Gaussian.Covariance(covariance))


def loop_factor(k_a: int, k_b: int, T_a_b: np.ndarray, covariance: np.ndarray, kernel: str, k: float):
    """Between factor from a registration (covariance in gtsam's [rotation, translation] order)
    with a robust kernel (``robust_gaussian``)."""
    return gtsam.BetweenFactorPose3(k_a, k_b, gtsam.Pose3(T_a_b), robust_gaussian(covariance, kernel, k))


def between_mahalanobis2(T_a: np.ndarray, T_b: np.ndarray, T_a_b: np.ndarray, covariance: np.ndarray) -> float:
    """Squared Mahalanobis distance of a between measurement at the given estimates."""
    err = gtsam.Pose3.Logmap(gtsam.Pose3(T_a_b).between(gtsam.Pose3(invert(T_a) @ T_b)))
    return float(err @ np.linalg.solve(covariance, err))
