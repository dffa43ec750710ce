"""How good a set of poses is against simulator truth: consistency between passes and absolute
error in the world and in the map frame. Used by the graph's and the alignments' reports."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoalign.geometry import arc_length, invert, wrap_angle, yaw_of


def pass_pairs(
    t: list[np.ndarray],
    T_true: list[np.ndarray],
    radius: float = 8.0,
    every_m: float = 2.0,
    min_separation_s: float = 30.0,
) -> list[tuple[int, int, int, int]]:
    """(run_a, i, run_b, j): true places where two passes (other runs, or the same run later) meet."""
    xy = np.vstack([T[:, :2, 3] for T in T_true])
    owner = np.concatenate([np.full(len(T), r) for r, T in enumerate(T_true)])
    index = np.concatenate([np.arange(len(T)) for T in T_true])
    tree = cKDTree(xy)
    pairs = []
    for ra, T in enumerate(T_true):
        dist = arc_length(T[:, :2, 3])
        for i in np.unique(np.searchsorted(dist, np.arange(0.0, dist[-1], every_m))):
            best: dict[int, tuple[float, int]] = {}
            for f in tree.query_ball_point(T[i, :2, 3], radius):
                rb, j = int(owner[f]), int(index[f])
                if rb < ra or (rb == ra and (j <= i or t[ra][j] - t[ra][i] < min_separation_s)):
                    continue  # count each pair once
                d = float(np.linalg.norm(xy[f] - T[i, :2, 3]))
                if rb not in best or d < best[rb][0]:
                    best[rb] = (d, j)
            pairs += [(ra, int(i), rb, j) for rb, (_, j) in best.items()]
    return pairs


def consistency(T_est: list[np.ndarray], T_true: list[np.ndarray], pairs) -> tuple[float, float]:
    """RMS translation (m) and rotation (deg) error of the relative poses between passes."""
    if not pairs:
        return float("nan"), float("nan")
    trans, rot = [], []
    for ra, i, rb, j in pairs:
        rel_est = invert(T_est[ra][i]) @ T_est[rb][j]
        rel_true = invert(T_true[ra][i]) @ T_true[rb][j]
        E = invert(rel_true) @ rel_est
        trans.append(np.linalg.norm(E[:3, 3]))
        rot.append(np.rad2deg(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())))
    return float(np.sqrt(np.mean(np.square(trans)))), float(np.sqrt(np.mean(np.square(rot))))


def absolute_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal position error (N,) in m and yaw error (N,) in degrees."""
    return (
        np.linalg.norm(T_est[:, :2, 3] - T_true[:, :2, 3], axis=1),
        np.rad2deg(np.abs(wrap_angle(yaw_of(T_est) - yaw_of(T_true)))),
    )


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")
