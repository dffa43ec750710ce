"""SE(2) helpers for the localizer: poses are arrays [..., 3] of (x, y, theta), metres and radians.

The localizer works in the horizontal plane: a 3-D pose ``T_map_vehicle`` projects to
(x, y, yaw) with ``yaw`` the heading of the vehicle's x axis.
"""

from __future__ import annotations

import numpy as np

from geoalign.geometry import wrap_angle, yaw_of


def from_se3(T: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of poses (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return np.stack([T[..., 0, 3], T[..., 1, 3], yaw_of(T)], axis=-1)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ∘ b: the pose b (expressed in a's frame) in a's parent frame."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ ∘ b: pose b expressed in the frame of pose a."""
    return compose(inverse(a), b)


def uniform_perturbations(rng: np.random.Generator, n: int, xy_m: float, yaw_rad: float) -> np.ndarray:
    """(n, 3) perturbations uniform within ±xy_m in x and y and ±yaw_rad in yaw."""
    u = rng.uniform(-1.0, 1.0, size=(n, 3))
    return u * np.array([xy_m, xy_m, yaw_rad])
