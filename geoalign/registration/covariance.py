"""The registration covariance model: Σ = s·H⁻¹ about the source centroid, degeneracy from the
scaled Hessian's eigenvalues, per-axis floors, and the NEES calibration of the scale ``s``.

Tangent order is gtsam's Pose3 order ``[rx, ry, rz, tx, ty, tz]`` (body frame), the same as
small_gicp's Hessian. See docs/registration.md.
"""

from __future__ import annotations

import gtsam
import numpy as np

from geoalign.errors import GeoalignError
from geoalign.registration.config import RegistrationConfig


def translation_adjoint(c: np.ndarray) -> np.ndarray:
    """Ad of a pure translation by ``c`` in [rot, trans] order: ξ_origin = Ad · ξ_about_c."""
    x, y, z = c
    Ad = np.eye(6)
    Ad[3:, :3] = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return Ad


def scaling(radius: float) -> tuple[np.ndarray, float]:
    """S with ξ_centred = S·u, u = [L·ω, v]: rotations as metres of motion at the cloud radius L."""
    L = max(float(radius), 1.0)
    return np.diag([1.0 / L] * 3 + [1.0] * 3), L


def covariance_from_hessian(
    H: np.ndarray, center: np.ndarray, radius: float, cfg: RegistrationConfig, weak_silent: bool = False
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Σ = s·H⁻¹ about ``center`` with weak directions inflated and per-axis floors.

    ``H`` is small_gicp's Hessian (body frame, about the source frame's origin); the analysis runs
    about the source centroid ``center`` (a far origin would mix rotation into translation) with
    rotations scaled by the cloud's RMS ``radius``, so all six eigenvalues compare. Returns the
    covariance about ``center`` (axes unchanged; ``about_origin`` maps it back), the scaled
    eigenvalues and the weak eigen-directions (unit 6-vectors in the scaled frame). ``weak_silent``:
    the weak directions carry nothing (the weak sigma), as for a result remapped to its start
    there. See docs/registration.md.
    """
    Ad = translation_adjoint(np.asarray(center, dtype=np.float64))
    S, _ = scaling(radius)
    Hu = S @ (Ad.T @ H @ Ad) @ S
    lam, V = np.linalg.eigh(0.5 * (Hu + Hu.T))
    weak_mask = lam < cfg.degeneracy_ratio * max(float(lam[-1]), 1e-300)
    # weak directions: trusted `weak_inflation` times less than H says (their little information is
    # the most easily biased), and a singular one carries none: capped at the weak sigma, not s/λ → ∞
    var = cfg.covariance_scale / np.maximum(lam, 1e-300)
    weak_var = cfg.weak_sigma_m**2 if weak_silent else np.minimum(cfg.weak_inflation * var, cfg.weak_sigma_m**2)
    var = np.where(weak_mask, weak_var, var)
    cov_c = apply_floors(S @ (V * var) @ V.T @ S, cfg)
    return 0.5 * (cov_c + cov_c.T), lam, [V[:, i].copy() for i in np.flatnonzero(weak_mask)]


def about_origin(cov_c: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Covariance about ``center`` → about the source frame's origin (the Pose3 body frame)."""
    Ad = translation_adjoint(center)
    cov = Ad @ cov_c @ Ad.T
    return 0.5 * (cov + cov.T)


def apply_floors(cov: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """Raise each axis' variance to its floor by adding the deficit (keeps Σ positive definite)."""
    floor = np.array([cfg.sigma_floor_rot_rad] * 3 + [cfg.sigma_floor_trans_m] * 3) ** 2
    return cov + np.diag(np.maximum(floor - np.diag(cov), 0.0))


def inverse_spd(A: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V / np.maximum(lam, 1e-300)) @ V.T


def reframe_covariance(cov: np.ndarray, T_old_new: np.ndarray) -> np.ndarray:
    """Covariance of ``X·T_old_new`` given that of ``X`` (both body-frame, [rot, trans] order)."""
    R, t = T_old_new[:3, :3].T, -T_old_new[:3, :3].T @ T_old_new[:3, 3]  # inverse
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ R
    return Ad @ cov @ Ad.T


def tangent_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Logmap(T_true⁻¹ · T_est) in gtsam order: the error that ``covariance`` describes."""
    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T_true) @ T_est)), dtype=np.float64)


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Normalized estimation error squared eᵀ Σ⁻¹ e per sample ((K,6), (K,6,6) -> (K,))."""
    e = np.asarray(errors, dtype=np.float64)
    P = np.asarray(covariances, dtype=np.float64)
    return np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0])


def calibrate_covariance_scale(errors: np.ndarray, covariances: np.ndarray, robust: bool = True) -> float:
    """The factor s that makes Σ consistent with the errors against truth: NEES averages to 6.

    Pass covariances computed with ``covariance_scale=1`` and zero floors (the floors are added,
    not scaled); the new ``covariance_scale`` is then the returned value. ``robust`` uses the
    median NEES against the χ²₆ median (5.35), so a few gross failures do not dominate.
    """
    e = np.asarray(errors, dtype=np.float64)
    P = np.asarray(covariances, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 6 or P.shape != (len(e), 6, 6) or len(e) == 0:
        raise GeoalignError(f"need errors (K,6) and covariances (K,6,6), got {e.shape} and {P.shape}")
    q = nees(e, P)
    return float(np.median(q) / 5.348120627447116 if robust else np.mean(q) / 6.0)
