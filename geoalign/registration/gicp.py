"""GICP / VGICP through small_gicp: prepared clouds, one registration with its verdict.

Loop closures of the self-consistent graph and both alignments (vehicle-to-map, map-to-vehicle)
call ``prepare`` once per cloud and ``register`` per pair. ``register`` never raises on a bad
pair: it returns a result with ``accepted=False`` and a one-line ``reason`` for the per-node report.

Tangent order everywhere is gtsam's Pose3 order ``[rx, ry, rz, tx, ty, tz]`` with right-multiplied
(body-frame) perturbations ``T · Exp(ξ)``; small_gicp's Hessian uses the same convention
(``tests/test_registration.py`` checks this numerically). See docs/registration.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import gtsam
import numpy as np
import small_gicp
from scipy.spatial.transform import Rotation

from geoalign.errors import GeoalignError
from geoalign.registration.config import AXIS_NAMES, RegistrationConfig
from geoalign.registration.covariance import (
    about_origin,
    covariance_from_hessian,
    inverse_spd,
    scaling,
    translation_adjoint,
)


@dataclass(eq=False)
class PreparedCloud:
    """A downsampled cloud with per-point covariances and its KdTree, built once and reused."""

    cloud: small_gicp.PointCloud | None  # None for an empty cloud
    tree: small_gicp.KdTree | None
    voxel_m: float
    num_neighbors: int
    _voxelmaps: dict[float, small_gicp.GaussianVoxelMap] = field(default_factory=dict, repr=False)
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return 0 if self.cloud is None else int(self.cloud.size())

    @property
    def points(self) -> np.ndarray:
        """The downsampled points (N,3) float64 (cached: do not modify)."""
        if "points" not in self._cache:
            p = np.zeros((0, 3)) if self.cloud is None else np.asarray(self.cloud.points())[:, :3].copy()
            self._cache["points"] = p
        return self._cache["points"]

    @property
    def normals(self) -> np.ndarray:
        """Unit normals (N,3) from the covariance estimation (for point-to-plane residuals)."""
        if "normals" not in self._cache:
            n = np.zeros((0, 3)) if self.cloud is None else np.asarray(self.cloud.normals())[:, :3].copy()
            self._cache["normals"] = n
        return self._cache["normals"]

    def voxelmap(self, resolution: float) -> small_gicp.GaussianVoxelMap:
        """The Gaussian voxel map VGICP needs, built on first use per resolution."""
        if self.cloud is None:
            raise GeoalignError("an empty cloud has no voxel map")
        if resolution not in self._voxelmaps:
            vm = small_gicp.GaussianVoxelMap(resolution)
            vm.insert(self.cloud)
            self._voxelmaps[resolution] = vm
        return self._voxelmaps[resolution]


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """One registration: the estimate, its covariance model and the accept/reject verdict."""

    T_target_source: np.ndarray  # (4,4)
    covariance: np.ndarray  # (6,6) body frame of T_target_source, [rx ry rz tx ty tz]
    covariance_at_center: np.ndarray  # (6,6) the same about ``center`` (axes unchanged)
    information: np.ndarray  # (6,6) inverse of covariance
    hessian: np.ndarray  # (6,6) small_gicp's raw Gauss-Newton H (same frame and order)
    center: np.ndarray  # (3,) source centroid: the origin of the frame the analysis uses
    feature_centre: np.ndarray  # (3,) source frame, z = 0: where it measures horizontal position
    radius_m: float  # RMS distance of the source points from ``center`` (the rotation scale)
    eigenvalues: np.ndarray  # (6,) of H about ``center``, rotations scaled by the cloud radius
    degenerate: bool
    weak_directions: tuple[np.ndarray, ...]  # unit 6-vectors in that centred, scaled frame
    weak_axes: tuple[str, ...]  # dominant axis of each weak direction, e.g. "tx"
    inlier_ratio: float  # inliers / source points
    num_inliers: int
    error_per_inlier: float  # small_gicp's error (½ Σ Mahalanobis²) / inliers
    rmse_m: float  # point-to-nearest-point RMS of inliers after alignment
    plane_rmse_m: float  # the same along the target normal: ≈ noise when aligned
    iterations: int
    converged: bool
    jump_m: float  # displacement of the source centroid from the initial guess
    jump_deg: float  # rotation from the initial guess
    accepted: bool
    reason: str  # '' when accepted

    @property
    def sigmas(self) -> np.ndarray:
        """√diag(covariance_at_center): [rx ry rz] rad, [tx ty tz] m at the source centroid."""
        return np.sqrt(np.diag(self.covariance_at_center))


def prepare(points: np.ndarray, cfg: RegistrationConfig, role: Literal["source", "target"] = "source") -> PreparedCloud:
    """Downsample ``points`` (N,3) and estimate covariances; ``role`` picks the voxel size."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeoalignError(f"points must be (N, 3), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise GeoalignError(f"points contain {int((~np.isfinite(pts)).any(axis=1).sum())} non-finite rows")
    voxel = cfg.source_voxel_m if role == "source" else cfg.target_voxel_m
    if len(pts) < cfg.num_neighbors:
        return PreparedCloud(None, None, voxel, cfg.num_neighbors)
    cloud, tree = small_gicp.preprocess_points(pts, voxel, cfg.num_neighbors, cfg.num_threads)
    if cloud.size() < cfg.num_neighbors:
        return PreparedCloud(None, None, voxel, cfg.num_neighbors)
    return PreparedCloud(cloud, tree, voxel, cfg.num_neighbors)


def register(
    source: PreparedCloud, target: PreparedCloud, T_target_source_init: np.ndarray, cfg: RegistrationConfig
) -> RegistrationResult:
    """Align ``source`` to ``target`` from the initial guess; never raises on a bad pair."""
    T0 = np.asarray(T_target_source_init, dtype=np.float64)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise GeoalignError(f"T_target_source_init must be a finite 4x4 matrix, got shape {T0.shape}")
    if len(source) < cfg.min_inliers or len(target) < cfg.num_neighbors:
        return _empty_result(T0, f"too few points (source {len(source)}, target {len(target)})", cfg)
    raw = _run_small_gicp(source, target, T0, cfg)
    T = np.asarray(raw.T_target_source, dtype=np.float64)
    pts = source.points
    center = pts.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((pts - center) ** 2, axis=1))))
    H = np.asarray(raw.H, dtype=np.float64)
    if not np.all(np.isfinite(H)):
        H = np.zeros((6, 6))  # a diverged run: every direction weak, and rejected below
    # remapped (below), a weak direction keeps the start: it then carries nothing
    cov_c, eig, weak = covariance_from_hessian(H, center, radius, cfg, weak_silent=cfg.remap_weak)
    cov = about_origin(cov_c, center)
    converged = bool(raw.converged) or (
        bool(weak) and _settled_where_constrained(source, target, T, center, radius, weak, cfg)
    )
    if weak and cfg.remap_weak and np.all(np.isfinite(T)):
        T = _without_weak_motion(T0, T, center, radius, weak)
    n_in = int(raw.num_inliers)
    jump_m, jump_deg = _jump(T0, T, center)
    rmse, plane_rmse, feature_centre = _inlier_fit(
        source, target, T, cfg.max_correspondence_distance_m, cfg.num_threads
    )
    ratio = n_in / len(source)
    checks = {
        "finite": bool(np.all(np.isfinite(T)) and np.isfinite(raw.error)),
        "converged": converged,
        "iterations": int(raw.iterations),
        "num_inliers": n_in,
        "ratio": ratio,
        "plane_rmse": plane_rmse,
        "jump_m": jump_m,
        "jump_deg": jump_deg,
    }
    reason = _reject_reason(checks, cfg)
    return RegistrationResult(
        T_target_source=T,
        covariance=cov,
        covariance_at_center=cov_c,
        information=inverse_spd(cov),
        hessian=H,
        center=center,
        feature_centre=feature_centre,
        radius_m=radius,
        eigenvalues=eig,
        degenerate=bool(weak),
        weak_directions=tuple(weak),
        weak_axes=tuple(AXIS_NAMES[int(np.argmax(np.abs(v)))] for v in weak),
        inlier_ratio=ratio,
        num_inliers=n_in,
        error_per_inlier=float(raw.error) / max(n_in, 1),
        rmse_m=rmse,
        plane_rmse_m=plane_rmse,
        iterations=int(raw.iterations),
        converged=converged,
        jump_m=jump_m,
        jump_deg=jump_deg,
        accepted=not reason,
        reason=reason,
    )


def _run_small_gicp(source: PreparedCloud, target: PreparedCloud, T0: np.ndarray, cfg: RegistrationConfig):
    common = {
        "init_T_target_source": T0,
        "max_correspondence_distance": cfg.max_correspondence_distance_m,
        "num_threads": cfg.num_threads,
        "max_iterations": cfg.max_iterations,
        "rotation_epsilon": cfg.rotation_epsilon_rad,
        "translation_epsilon": cfg.translation_epsilon_m,
    }
    if cfg.registration_type == "VGICP":
        return small_gicp.align(target.voxelmap(cfg.vgicp_voxel_m), source.cloud, **common)
    return small_gicp.align(target.cloud, source.cloud, target.tree, registration_type="GICP", **common)


def _reject_reason(c: dict, cfg: RegistrationConfig) -> str:
    """The first failed check, as a short phrase for the per-node report ('' if none)."""
    if not c["finite"]:
        return "non-finite result"
    if c["num_inliers"] < cfg.min_inliers:
        return f"{c['num_inliers']} inliers < {cfg.min_inliers}"
    if c["ratio"] < cfg.min_inlier_ratio:
        return f"inlier ratio {c['ratio']:.2f} < {cfg.min_inlier_ratio:.2f}"
    if not c["converged"]:
        return f"not converged after {c['iterations']} iterations"
    if not c["plane_rmse"] <= cfg.max_plane_rmse_m:
        return f"point-to-plane RMS {c['plane_rmse']:.2f} m > {cfg.max_plane_rmse_m:.2f} m"
    if c["jump_m"] > cfg.max_jump_m:
        return f"jump {c['jump_m']:.1f} m > {cfg.max_jump_m:.1f} m"
    if c["jump_deg"] > cfg.max_jump_deg:
        return f"jump {c['jump_deg']:.1f} deg > {cfg.max_jump_deg:.1f} deg"
    return ""


def _settled_where_constrained(
    source: PreparedCloud,
    target: PreparedCloud,
    T: np.ndarray,
    center: np.ndarray,
    radius: float,
    weak: list[np.ndarray],
    cfg: RegistrationConfig,
) -> bool:
    """Whether one more step moves the pose only along weak directions (below the epsilons).

    Along a degenerate direction (a straight corridor) GICP keeps sliding and small_gicp reports
    no convergence; what matters is that the constrained directions have settled.
    """
    if not np.all(np.isfinite(T)):
        return False
    one = _run_small_gicp(source, target, T, replace(cfg, max_iterations=1))
    xi = np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T) @ one.T_target_source)), dtype=np.float64)
    S, _ = scaling(radius)
    u = np.linalg.solve(S, np.linalg.solve(translation_adjoint(center), xi))  # centred, scaled step
    for v in weak:
        u = u - v * (v @ u)
    step = S @ u
    return bool(
        np.linalg.norm(step[:3]) < cfg.rotation_epsilon_rad and np.linalg.norm(step[3:]) < cfg.translation_epsilon_m
    )


def _centred_step(T_from: np.ndarray, T_to: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """The body-frame step from ``T_from`` to ``T_to`` as u = [L·ω, d]: the rotation about
    ``center`` (scaled by the cloud radius L) and the centre's displacement, the frame the weak
    directions live in (to first order the tangent about the centre)."""
    D = np.linalg.inv(T_from) @ T_to
    _, L = scaling(radius)
    omega = Rotation.from_matrix(D[:3, :3]).as_rotvec()
    return np.r_[L * omega, D[:3, :3] @ center + D[:3, 3] - center]


def _without_weak_motion(
    T0: np.ndarray, T: np.ndarray, center: np.ndarray, radius: float, weak: list[np.ndarray]
) -> np.ndarray:
    """``T`` moved back towards ``T0`` along the weak directions only (solution remapping): the
    step back is taken in ``T``'s body frame, the frame its Hessian and weak directions are in."""
    back = _centred_step(T, T0, center, radius)
    u = sum((v * (v @ back) for v in weak), np.zeros(6))
    _, L = scaling(radius)
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(u[:3] / L).as_matrix()
    D[:3, 3] = center + u[3:] - D[:3, :3] @ center
    return T @ D


def _empty_result(T0: np.ndarray, reason: str, cfg: RegistrationConfig) -> RegistrationResult:
    """A rejected result that carries no information (weak sigma on every axis)."""
    cov = np.eye(6) * cfg.weak_sigma_m**2
    return RegistrationResult(
        T_target_source=T0.copy(),
        covariance=cov,
        covariance_at_center=cov.copy(),
        information=np.linalg.inv(cov),
        hessian=np.zeros((6, 6)),
        center=np.zeros(3),
        feature_centre=np.zeros(3),
        radius_m=0.0,
        eigenvalues=np.zeros(6),
        degenerate=True,
        weak_directions=tuple(np.eye(6)),
        weak_axes=AXIS_NAMES,
        inlier_ratio=0.0,
        num_inliers=0,
        error_per_inlier=float("nan"),
        rmse_m=float("nan"),
        plane_rmse_m=float("nan"),
        iterations=0,
        converged=False,
        jump_m=0.0,
        jump_deg=0.0,
        accepted=False,
        reason=reason,
    )


def _jump(T0: np.ndarray, T: np.ndarray, center: np.ndarray) -> tuple[float, float]:
    """How far the result moved from the guess: centroid displacement (m) and rotation (deg)."""
    if not np.all(np.isfinite(T)):
        return float("inf"), float("inf")
    moved = (T[:3, :3] - T0[:3, :3]) @ center + (T[:3, 3] - T0[:3, 3])
    dR = T0[:3, :3].T @ T[:3, :3]
    return float(np.linalg.norm(moved)), float(np.degrees(Rotation.from_matrix(dR).magnitude()))


def _inlier_fit(
    source: PreparedCloud, target: PreparedCloud, T: np.ndarray, max_dist: float, threads: int
) -> tuple[float, float, np.ndarray]:
    """RMS point-to-point and point-to-plane distance of the source points within ``max_dist``,
    and the feature centre of those inliers (``horizontal_centre``)."""
    if not np.all(np.isfinite(T)):
        return float("nan"), float("nan"), np.zeros(3)
    moved = source.points @ T[:3, :3].T + T[:3, 3]
    assert target.tree is not None  # register() returned early for an empty target
    idx, sq = target.tree.batch_nearest_neighbor_search(moved, threads)
    idx = np.asarray(idx, dtype=np.int64).ravel()
    sq = np.asarray(sq, dtype=np.float64).ravel()
    ok = (idx >= 0) & np.isfinite(sq) & (sq <= max_dist**2)
    if not ok.any():
        return float("nan"), float("nan"), np.zeros(3)
    normals = target.normals[idx[ok]]
    d = moved[ok] - target.points[idx[ok]]
    along_normal = np.einsum("ij,ij->i", d, normals)
    centre = horizontal_centre(source.points[ok], normals @ T[:3, :3])  # normals into the source frame
    return float(np.sqrt(sq[ok].mean())), float(np.sqrt(np.mean(along_normal**2))), centre


def horizontal_centre(points: np.ndarray, normals: np.ndarray, ridge: float = 1e-2) -> np.ndarray:
    """Where a registration measures horizontal position, (3,) with z = 0: the centroid of the
    points, each weighted by the horizontal information of its normal (n_xy n_xyᵀ), so a wall
    counts where it is across its face. Under a misregistration that is not rigid, the registration
    reports the field here, not at the sensor. Along a direction nothing constrains, the plain
    weighted centroid fills in (``ridge``, a fraction of the strongest direction)."""
    nxy = normals[:, :2]
    w = np.einsum("ij,ij->i", nxy, nxy)
    if w.sum() <= 1e-9:
        return np.zeros(3)
    A = nxy.T @ nxy  # Σ n nᵀ
    b = np.einsum("ni,nj,nj->i", nxy, nxy, points[:, :2])  # Σ n nᵀ p
    c0 = w @ points[:, :2] / w.sum()
    lam = ridge * float(np.linalg.eigvalsh(A)[-1])
    return np.r_[np.linalg.solve(A + lam * np.eye(2), b + lam * c0), 0.0]
