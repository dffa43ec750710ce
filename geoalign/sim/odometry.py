"""Wheel/IMU odometry of a simulated drive.

Error model (docs/simulator.md, "Odometry"): the true increments between consecutive samples,
taken in the vehicle frame, are corrupted by a per-run scale factor, a per-run yaw-rate bias and
random-walk noise, then integrated. Roll and pitch are not integrated: the IMU observes gravity,
so the odometry's tilt stays at truth plus small white noise and never drifts.

Tangent vectors and sigmas are ordered [rx, ry, rz, tx, ty, tz] (gtsam Pose3, rotation first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.config import OdometryConfig
from geoalign.errors import GeoalignError
from geoalign.geometry import body_increments, invert, pose_from_xyz_rpy, rpy_of, wrap_angle


@dataclass(frozen=True)
class OdometryMeasurements:
    t: np.ndarray  # (N,) float64 seconds, the truth sample times
    T_odom_vehicle: np.ndarray  # (N,4,4); identity at t[0]: odom = vehicle frame at the first sample
    scale: float  # the run's true scale factor applied to every translation increment
    yaw_rate_bias_rps: float  # the run's true yaw-rate bias, rad/s

    def __len__(self) -> int:
        return len(self.t)


def simulate_odometry(
    t: np.ndarray, T_world_vehicle: np.ndarray, cfg: OdometryConfig, rng: np.random.Generator
) -> OdometryMeasurements:
    """Integrated odometry poses at the truth times ``t`` (see the module docstring)."""
    t = np.asarray(t, dtype=np.float64)
    T = np.asarray(T_world_vehicle, dtype=np.float64)
    if len(t) < 1 or T.shape != (len(t), 4, 4):
        raise GeoalignError(f"simulate_odometry: inconsistent shapes t{t.shape} T{T.shape}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise GeoalignError("simulate_odometry: times must be strictly increasing")

    # per-run constants first, then per-step noise, in a fixed order so a seed fixes the run
    scale = 1.0 + cfg.scale_error_sigma * rng.standard_normal()
    bias = np.radians(cfg.yaw_rate_bias_sigma_dps) * rng.standard_normal()
    d = body_increments(T)  # the true increments, in the vehicle frame of each step's start
    dist = np.linalg.norm(d, axis=1)
    step_sigma = np.sqrt(dist)[:, None] * [
        cfg.translation_noise_m_per_sqrt_m,
        cfg.translation_noise_m_per_sqrt_m,
        cfg.z_noise_m_per_sqrt_m,
    ]
    d_meas = scale * d + step_sigma * rng.standard_normal(d.shape)

    rpy = rpy_of(T)
    dyaw = wrap_angle(np.diff(rpy[:, 2]))
    yaw_walk = np.radians(cfg.yaw_noise_deg_per_sqrt_s) * np.sqrt(dt)
    dyaw_meas = dyaw + bias * dt + yaw_walk * rng.standard_normal(len(dt))
    tilt = rpy[:, :2] + np.radians(cfg.roll_pitch_noise_deg) * rng.standard_normal((len(t), 2))

    # integrate in a gravity-aligned frame (yaw referenced to the true start heading), then
    # re-express relative to the first pose so the odometry starts at identity
    yaw = rpy[0, 2] + np.concatenate([[0.0], np.cumsum(dyaw_meas)])
    L = pose_from_xyz_rpy(np.zeros((len(t), 3)), np.column_stack([tilt, yaw]))
    steps = np.einsum("kij,kj->ki", L[:-1, :3, :3], d_meas)
    L[:, :3, 3] = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    T_odom = invert(L[0]) @ L
    return OdometryMeasurements(t=t, T_odom_vehicle=T_odom, scale=float(scale), yaw_rate_bias_rps=float(bias))


def odometry_increment_sigmas(
    dist_m: float | np.ndarray, dt_s: float | np.ndarray, cfg: OdometryConfig, min_sigma: float = 1e-6
) -> np.ndarray:
    """1-sigma [rx, ry, rz, tx, ty, tz] (rad, m) of one odometry increment, for a BetweenFactor.

    Marginal per increment and honest about the per-run constants: the scale error enters the
    along-track sigma (motion is along vehicle x) and the yaw-rate bias the yaw sigma. Roll and
    pitch increments are differences of two white tilt errors, hence sqrt(2). Scalars give (6,),
    arrays broadcast to (...,6). ``min_sigma`` keeps a standstill factor invertible.

    Scale and bias are constant over a run, so their errors are correlated between increments; a
    chain of independent factors under-states their long-range effect (see docs/simulator.md).
    """
    dist = np.abs(np.asarray(dist_m, dtype=np.float64))
    dt = np.abs(np.asarray(dt_s, dtype=np.float64))
    dist, dt = np.broadcast_arrays(dist, dt)
    tilt = np.sqrt(2.0) * np.radians(cfg.roll_pitch_noise_deg) * np.ones_like(dist)
    yaw = np.hypot(np.radians(cfg.yaw_noise_deg_per_sqrt_s) * np.sqrt(dt), np.radians(cfg.yaw_rate_bias_sigma_dps) * dt)
    tx = np.hypot(cfg.translation_noise_m_per_sqrt_m * np.sqrt(dist), cfg.scale_error_sigma * dist)
    ty = cfg.translation_noise_m_per_sqrt_m * np.sqrt(dist)
    tz = cfg.z_noise_m_per_sqrt_m * np.sqrt(dist)
    return np.maximum(np.stack([tilt, tilt, yaw, tx, ty, tz], axis=-1), min_sigma)
