"""De-skew: move the points of one spinning-LiDAR revolution to where they were at one instant.

A spinning LiDAR measures its points over a whole revolution (0.1 s at 10 Hz) while the vehicle
moves (1 m at 36 km/h); a raw spin is smeared along the motion. With the sensor's motion over the
spin taken as constant (a body-frame twist ``xi = [wx, wy, wz, vx, vy, vz]``, rad/s and m/s, in the
sensor frame, rotation first as in geometry.py), the sensor frame at time ``t`` sits at
``exp((t - t_ref) xi)`` in the sensor frame at ``t_ref``, so a point ``p`` measured at ``t`` is
``exp((t - t_ref) xi) p`` at ``t_ref``. ``deskew`` applies this per point (exactly, not to first
order); ``sensor_twist`` gets the twist from odometry; ``azimuth_times`` gives each point's time
from its azimuth for sensors whose logs keep no per-point times (KITTI).
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses, invert
from geoalign.ingest.drive import Odometry


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1 - cos t)/t^2 and (t - sin t)/t^3, the left Jacobian's coefficients, stable near 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return a, b


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Transforms (..., 4, 4) of twists (..., 6) ``[rotation vector, translation]``."""
    xi = np.asarray(xi, dtype=np.float64)
    phi, u = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(phi, axis=-1)
    a, b = _coefficients(theta)
    cross = np.cross(phi, u)
    t = u + a[..., None] * cross + b[..., None] * np.cross(phi, cross)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(xi.shape[:-1] + (3, 3))
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """The twist (6,) ``[rotation vector, translation]`` of one rigid transform (4, 4): gtsam's
    Pose3 logarithm, the inverse of ``se3_exp`` (which is vectorised here for per-point times)."""
    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(T, dtype=np.float64))), dtype=np.float64)


def sensor_twist(odometry: Odometry, t: float, T_vehicle_sensor: np.ndarray, *, span_s: float) -> np.ndarray:
    """The sensor's body twist (6,) at ``t``: its mean motion over ``[t - span/2, t + span/2]``
    (one revolution), from the odometry poses interpolated there (clamped to the odometry's span)."""
    if span_s <= 0:
        raise GeoalignError(f"sensor_twist: span must be positive, got {span_s}")
    t0, t1 = t - span_s / 2, t + span_s / 2
    T_odom_vehicle = interpolate_poses(np.array([t0, t1]), odometry.t, odometry.T_odom_vehicle)
    T_vs = np.asarray(T_vehicle_sensor, dtype=np.float64)
    # the sensor frame at t1 seen from the sensor frame at t0
    T_s0_s1 = invert(T_vs) @ invert(T_odom_vehicle[0]) @ T_odom_vehicle[1] @ T_vs
    return se3_log(T_s0_s1) / span_s


def deskew(xyz: np.ndarray, t_point: np.ndarray, t_ref: float, motion: np.ndarray) -> np.ndarray:
    """Points (M, 3) measured at times ``t_point`` (M,) in the moving sensor frame, expressed in
    the sensor frame at ``t_ref``, for a sensor moving with the constant body twist ``motion`` (6,)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    dt = np.asarray(t_point, dtype=np.float64) - float(t_ref)
    motion = np.asarray(motion, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or dt.shape != (len(xyz),) or motion.shape != (6,):
        raise GeoalignError(
            f"deskew: need xyz (M,3), t_point (M,), motion (6,); got {xyz.shape}, {dt.shape}, {motion.shape}"
        )
    T = se3_exp(dt[:, None] * motion[None, :])
    return np.einsum("mij,mj->mi", T[:, :3, :3], xyz) + T[:, :3, 3]


def azimuth_times(
    xyz: np.ndarray, *, t_ref: float, period_s: float, clockwise: bool, ref_azimuth_rad: float = 0.0
) -> np.ndarray:
    """Each point's time (M,) on a sensor that spins once per ``period_s`` and faces
    ``ref_azimuth_rad`` (atan2(y, x), counter-clockwise from x) at ``t_ref``, the middle of the
    revolution: the spin starts and ends half a turn from there, at the seam."""
    xyz = np.asarray(xyz, dtype=np.float64)
    az = np.arctan2(xyz[:, 1], xyz[:, 0]) - ref_azimuth_rad
    az = (az + np.pi) % (2.0 * np.pi) - np.pi  # [-pi, pi): 0 at the reference direction
    turned = -az if clockwise else az  # angle the head has turned since t_ref
    return float(t_ref) + turned / (2.0 * np.pi) * float(period_s)
