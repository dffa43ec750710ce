"""An extended Kalman filter on SE(2): the pose (x, y, yaw) with its covariance in the body frame.

The state is a pose ``X`` (map frame) and a 3x3 covariance ``P`` of a right perturbation
``X_true = X ∘ Exp(ξ)``, ξ = (x, y, θ) in the vehicle frame (gtsam ``Pose2`` tangent order). The
Lie group operations come from gtsam: ``Pose2.Expmap`` / ``Logmap`` and ``AdjointMap``.

- predict with an odometry increment ``U`` (the pose at the new window in the frame of the
  old one): ``X ← X ∘ U``, ``P ← Ad(U⁻¹) P Ad(U⁻¹)ᵀ + Q``;
- a measured pose ``Z`` with covariance ``R`` (in its own frame, which is X's to first order):
  innovation ``ν = Log(X⁻¹ Z)``, ``S = P + R``, Mahalanobis distance ``νᵀ S⁻¹ ν``, and the update
  ``X ← X ∘ Exp(K ν)`` with ``K = P S⁻¹`` and the Joseph form for ``P``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from geoalign.errors import GeoalignError


def as_pose2(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def pose_array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def transport(cov: np.ndarray, increment: np.ndarray) -> np.ndarray:
    """A body-frame covariance at X carried to X ∘ U (the frame moves with the increment)."""
    ad = as_pose2(increment).inverse().AdjointMap()
    return ad @ cov @ ad.T


def log_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Log(a⁻¹ b): the tangent vector from pose a to pose b, in a's frame."""
    return np.asarray(gtsam.Pose2.Logmap(as_pose2(a).between(as_pose2(b))))


def mahalanobis2(residual: np.ndarray, cov: np.ndarray) -> float:
    return float(residual @ np.linalg.solve(cov, residual))


class PoseEKF:
    """The SE(2) filter of the module docstring; ``pose`` and ``cov`` are plain arrays."""

    def __init__(self, pose: np.ndarray, cov: np.ndarray) -> None:
        self.reset(pose, cov)

    def reset(self, pose: np.ndarray, cov: np.ndarray) -> None:
        pose, cov = np.asarray(pose, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        if pose.shape != (3,) or cov.shape != (3, 3) or not (np.isfinite(pose).all() and np.isfinite(cov).all()):
            raise GeoalignError(f"a filter state needs a finite pose (3,) and covariance (3,3), got {pose.shape}")
        if np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) <= 0):
            raise GeoalignError("the filter covariance must be positive definite")
        self.pose, self.cov = pose.copy(), 0.5 * (cov + cov.T)

    def predict(self, increment: np.ndarray, process_cov: np.ndarray) -> None:
        self.pose = pose_array(as_pose2(self.pose).compose(as_pose2(increment)))
        self.cov = transport(self.cov, increment) + process_cov

    def innovation(self, measured: np.ndarray, measurement_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ν, S) of a measured pose."""
        return log_between(self.pose, measured), self.cov + measurement_cov

    def update(self, measured: np.ndarray, measurement_cov: np.ndarray) -> None:
        nu, s = self.innovation(measured, measurement_cov)
        gain = self.cov @ np.linalg.inv(s)
        self.pose = pose_array(as_pose2(self.pose).compose(gtsam.Pose2.Expmap(gain @ nu)))
        keep = np.eye(3) - gain
        cov = keep @ self.cov @ keep.T + gain @ measurement_cov @ gain.T
        self.cov = 0.5 * (cov + cov.T)
