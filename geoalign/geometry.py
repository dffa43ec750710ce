"""SE(2)/SE(3) helpers and frame conventions.

Transforms are 4x4 float64 matrices named by frames: ``T_a_b`` maps points in frame ``b`` into
frame ``a``. Quaternions are stored as (qx, qy, qz, qw), the order of TUM files and scipy.
Tangent vectors and covariances follow gtsam and small_gicp: [rotation (3), translation (3)].
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def pose_from_xyz_rpy(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """Poses from positions (N,3) and roll/pitch/yaw (N,3) in radians (Z-Y-X intrinsic)."""
    xyz = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
    rpy = np.atleast_2d(np.asarray(rpy, dtype=np.float64))
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_matrix()
    T[:, :3, 3] = xyz
    return T


def rpy_of(T: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (N,3) of poses (N,4,4)."""
    return Rotation.from_matrix(np.asarray(T)[..., :3, :3]).as_euler("ZYX")[..., ::-1]


def yaw_of(T: np.ndarray) -> np.ndarray:
    """Heading of the x axis in the parent frame's xy plane, radians."""
    T = np.asarray(T)
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def pose_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    xyz = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(np.atleast_2d(quat_xyzw)).as_matrix()
    T[:, :3, 3] = xyz
    return T


def quat_of(T: np.ndarray) -> np.ndarray:
    """Quaternions (N,4) as (qx, qy, qz, qw) with qw >= 0, for a deterministic sign."""
    q = Rotation.from_matrix(np.asarray(T)[..., :3, :3]).as_quat()
    return np.where(q[..., 3:4] < 0, -q, q)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4,4) or many (N,4,4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one rigid transform (4,4) to points (N,3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def arc_length(points: np.ndarray) -> np.ndarray:
    """(N,) distance travelled along a polyline of points (N, 2 or 3), 0 at the first."""
    p = np.asarray(points, dtype=np.float64)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def body_increments(T: np.ndarray) -> np.ndarray:
    """(N-1,3) translation of each step of a pose sequence (N,4,4), in the frame of the step's start."""
    return np.einsum("kji,kj->ki", T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3])


def rotz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def interpolate_poses(t_query: np.ndarray, t: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Poses at times ``t_query`` by linear position and slerp rotation between samples ``t``."""
    t_query = np.clip(np.asarray(t_query, dtype=np.float64), t[0], t[-1])
    xyz = np.stack([np.interp(t_query, t, T[:, i, 3]) for i in range(3)], axis=1)
    rot = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))(t_query)
    out = np.tile(np.eye(4), (len(t_query), 1, 1))
    out[:, :3, :3] = rot.as_matrix()
    out[:, :3, 3] = xyz
    return out
