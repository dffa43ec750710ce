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
    """The SE(2) filter of the module docstring; ``pose`` and ``cov`` (the pose's 3x3) are plain
    arrays.

    ``bias_share`` (3,): the share of each axis' measurement variance that is *correlated* from
    window to window (the matcher sees the same scene from overlapping rasters, so its errors
    persist); that part is a state, a first-order Gauss-Markov bias ``b`` in the vehicle frame with
    correlation length ``bias_length_m`` (per axis, or one for all) of distance travelled: ``Z = X ∘ Exp(b + v)``, v white.
    Its variance follows the measurements' (``share · R`` of the last one). Share 0 (default)
    makes the bias vanish and the filter the plain one exactly."""

    def __init__(
        self,
        pose: np.ndarray,
        cov: np.ndarray,
        bias_share: np.ndarray | None = None,
        bias_length_m: float | np.ndarray = float("inf"),
    ) -> None:
        self.share = np.zeros(3) if bias_share is None else np.clip(np.asarray(bias_share, dtype=np.float64), 0, 0.99)
        self.length = np.broadcast_to(np.asarray(bias_length_m, dtype=np.float64), (3,)).copy()  # per axis
        self.reset(pose, cov)

    def reset(self, pose: np.ndarray, cov: np.ndarray) -> None:
        pose, cov = np.asarray(pose, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        if pose.shape != (3,) or cov.shape != (3, 3) or not (np.isfinite(pose).all() and np.isfinite(cov).all()):
            raise GeoalignError(f"a filter state needs a finite pose (3,) and covariance (3,3), got {pose.shape}")
        if np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) <= 0):
            raise GeoalignError("the filter covariance must be positive definite")
        self.pose = pose.copy()
        self.bias = np.zeros(3)
        self.full = np.zeros((6, 6))  # [pose tangent, bias]; the bias block is set by the first measurement
        self.full[:3, :3] = 0.5 * (cov + cov.T)
        self._bias_var: np.ndarray | None = None  # share · R of the last measurement

    @property
    def cov(self) -> np.ndarray:
        return self.full[:3, :3]

    def predict(self, increment: np.ndarray, process_cov: np.ndarray) -> None:
        self.pose = pose_array(as_pose2(self.pose).compose(as_pose2(increment)))
        f = np.eye(6)
        f[:3, :3] = as_pose2(increment).inverse().AdjointMap()
        q = np.zeros((6, 6))
        q[:3, :3] = process_cov
        if self._bias_var is not None:
            phi = np.exp(-float(np.hypot(increment[0], increment[1])) / self.length)
            f[3:, 3:] *= phi
            self.bias *= phi
            q[3:, 3:] = np.diag((1.0 - phi**2) * self._bias_var)
        self.full = f @ self.full @ f.T + q

    def _white(self, measurement_cov: np.ndarray) -> np.ndarray:
        """The white (uncorrelated) part of R."""
        keep = np.sqrt(1.0 - self.share)
        return measurement_cov * np.outer(keep, keep)

    def _prior(self, measurement_cov: np.ndarray) -> np.ndarray:
        """The 6x6 covariance before a measurement: the bias block starts at its share of R."""
        if self._bias_var is not None:
            return self.full
        full = self.full.copy()
        full[3:, 3:] = np.diag(self.share * np.diag(measurement_cov))
        return full

    def innovation(self, measured: np.ndarray, measurement_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ν, S) of a measured pose: ν without the bias, S with its covariance and the white part."""
        full = self._prior(measurement_cov)
        s = full[:3, :3] + full[:3, 3:] + full[3:, :3] + full[3:, 3:] + self._white(measurement_cov)
        return log_between(self.pose, measured) - self.bias, s

    def update(self, measured: np.ndarray, measurement_cov: np.ndarray) -> None:
        nu, s = self.innovation(measured, measurement_cov)
        self.full = self._prior(measurement_cov)
        self._bias_var = self.share * np.diag(measurement_cov)
        h = np.hstack([np.eye(3), np.eye(3)])
        gain = self.full @ h.T @ np.linalg.inv(s)
        delta = gain @ nu
        self.pose = pose_array(as_pose2(self.pose).compose(gtsam.Pose2.Expmap(delta[:3])))
        self.bias = self.bias + delta[3:]
        keep = np.eye(6) - gain @ h
        cov = keep @ self.full @ keep.T + gain @ self._white(measurement_cov) @ gain.T
        self.full = 0.5 * (cov + cov.T)
