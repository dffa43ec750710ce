"""The one registration layer of geoalign: small_gicp GICP/VGICP plus a calibrated covariance.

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

RegistrationType = Literal["GICP", "VGICP"]
AXIS_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


@dataclass(frozen=True)
class RegistrationConfig:
    """Registration settings; the defaults target a LiDAR submap against a 0.5 m DSM."""

    source_voxel_m: float = 0.5  # the DSM has 0.5 m pixels: finer source points add time, not accuracy
    target_voxel_m: float = 0.5
    num_neighbors: int = 10  # covariance neighbourhood (small_gicp's default; 20 blurs roof edges)
    max_correspondence_distance_m: float = 1.5  # > the 0.5-1.5 m GNSS-vs-aerial offsets to recover
    registration_type: RegistrationType = "GICP"
    vgicp_voxel_m: float = 1.0  # VGICP's Gaussian voxel size (only for registration_type="VGICP")
    max_iterations: int = 50
    rotation_epsilon_rad: float = 1e-3  # convergence: last update below both (tighter: oscillation, no gain)
    translation_epsilon_m: float = 1e-3
    num_threads: int = 2
    covariance_scale: float = 150.0  # s in Σ = s·H⁻¹: NEES-calibrated, 1 s submaps vs DSM (docs)
    sigma_floor_rot_rad: float = np.deg2rad(0.05)  # H⁻¹ ignores correlated errors: never trust less
    sigma_floor_trans_m: float = 0.03
    degeneracy_ratio: float = 5e-3  # eigenvalue / largest below this (scaled, centred H): weak
    weak_sigma_m: float = 10.0  # cap of the sigma along weak directions: "this registration says nothing"
    weak_inflation: float = 4.0  # variance factor along weak directions (sigma x2); tiny world: v2m RMS 8.2 -> 7.4 cm vs a flat 10 m
    min_inlier_ratio: float = 0.3
    min_inliers: int = 50
    max_plane_rmse_m: float = 0.3  # aligned: ≈ noise + clutter; a wrong basin: ≈ 0.5-0.8 m
    max_jump_m: float = 2.0  # GNSS-vs-aerial offsets are 0.5-2 m; more is a wrong basin
    max_jump_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.registration_type not in ("GICP", "VGICP"):
            raise GeoalignError(f"registration_type must be 'GICP' or 'VGICP', got {self.registration_type!r}")
        positive = ("source_voxel_m", "target_voxel_m", "max_correspondence_distance_m", "vgicp_voxel_m",
                    "covariance_scale", "weak_sigma_m", "max_jump_m", "max_jump_deg")
        bad = [n for n in positive if not getattr(self, n) > 0]
        if bad or self.num_neighbors < 5 or self.max_iterations < 1 or self.num_threads < 1:
            raise GeoalignError(f"invalid RegistrationConfig: {', '.join(bad) or 'counts'} must be positive")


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
    cov_c, eig, weak = covariance_from_hessian(H, center, radius, cfg)
    cov = _about_origin(cov_c, center)
    converged = bool(raw.converged) or (
        bool(weak) and _settled_where_constrained(source, target, T, center, radius, weak, cfg)
    )
    n_in = int(raw.num_inliers)
    jump_m, jump_deg = _jump(T0, T, center)
    rmse, plane_rmse, feature_centre = _inlier_fit(source, target, T, cfg.max_correspondence_distance_m, cfg.num_threads)
    ratio = n_in / len(source)
    checks = {"finite": bool(np.all(np.isfinite(T)) and np.isfinite(raw.error)), "converged": converged,
              "iterations": int(raw.iterations), "num_inliers": n_in, "ratio": ratio,
              "plane_rmse": plane_rmse, "jump_m": jump_m, "jump_deg": jump_deg}
    reason = _reject_reason(checks, cfg)
    return RegistrationResult(
        T_target_source=T, covariance=cov, covariance_at_center=cov_c, information=_inverse_spd(cov),
        hessian=H, center=center, feature_centre=feature_centre, radius_m=radius, eigenvalues=eig,
        degenerate=bool(weak), weak_directions=tuple(weak),
        weak_axes=tuple(AXIS_NAMES[int(np.argmax(np.abs(v)))] for v in weak),
        inlier_ratio=ratio, num_inliers=n_in, error_per_inlier=float(raw.error) / max(n_in, 1),
        rmse_m=rmse, plane_rmse_m=plane_rmse,
        iterations=int(raw.iterations), converged=converged, jump_m=jump_m, jump_deg=jump_deg,
        accepted=not reason, reason=reason,
    )


def _run_small_gicp(source: PreparedCloud, target: PreparedCloud, T0: np.ndarray, cfg: RegistrationConfig):
    common = {
        "init_T_target_source": T0, "max_correspondence_distance": cfg.max_correspondence_distance_m,
        "num_threads": cfg.num_threads, "max_iterations": cfg.max_iterations,
        "rotation_epsilon": cfg.rotation_epsilon_rad, "translation_epsilon": cfg.translation_epsilon_m,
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


def _settled_where_constrained(source: PreparedCloud, target: PreparedCloud, T: np.ndarray, center: np.ndarray,
                               radius: float, weak: list[np.ndarray], cfg: RegistrationConfig) -> bool:
    """Whether one more step moves the pose only along weak directions (below the epsilons).

    Along a degenerate direction (a straight corridor) GICP keeps sliding and small_gicp reports
    no convergence; what matters is that the constrained directions have settled.
    """
    if not np.all(np.isfinite(T)):
        return False
    one = _run_small_gicp(source, target, T, replace(cfg, max_iterations=1))
    xi = np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T) @ one.T_target_source)), dtype=np.float64)
    S, _ = _scaling(radius)
    u = np.linalg.solve(S, np.linalg.solve(translation_adjoint(center), xi))  # centred, scaled step
    for v in weak:
        u = u - v * (v @ u)
    step = S @ u
    return bool(np.linalg.norm(step[:3]) < cfg.rotation_epsilon_rad
                and np.linalg.norm(step[3:]) < cfg.translation_epsilon_m)


def _empty_result(T0: np.ndarray, reason: str, cfg: RegistrationConfig) -> RegistrationResult:
    """A rejected result that carries no information (weak sigma on every axis)."""
    cov = np.eye(6) * cfg.weak_sigma_m**2
    return RegistrationResult(
        T_target_source=T0.copy(), covariance=cov, covariance_at_center=cov.copy(),
        information=np.linalg.inv(cov), hessian=np.zeros((6, 6)),
        center=np.zeros(3), feature_centre=np.zeros(3), radius_m=0.0, eigenvalues=np.zeros(6), degenerate=True,
        weak_directions=tuple(np.eye(6)), weak_axes=AXIS_NAMES, inlier_ratio=0.0, num_inliers=0,
        error_per_inlier=float("nan"), rmse_m=float("nan"), plane_rmse_m=float("nan"), iterations=0, converged=False,
        jump_m=0.0, jump_deg=0.0, accepted=False, reason=reason,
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


# --- covariance model -------------------------------------------------------------------------


def translation_adjoint(c: np.ndarray) -> np.ndarray:
    """Ad of a pure translation by ``c`` in [rot, trans] order: ξ_origin = Ad · ξ_about_c."""
    x, y, z = c
    Ad = np.eye(6)
    Ad[3:, :3] = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return Ad


def _scaling(radius: float) -> tuple[np.ndarray, float]:
    """S with ξ_centred = S·u, u = [L·ω, v]: rotations as metres of motion at the cloud radius L."""
    L = max(float(radius), 1.0)
    return np.diag([1.0 / L] * 3 + [1.0] * 3), L


def covariance_from_hessian(
    H: np.ndarray, center: np.ndarray, radius: float, cfg: RegistrationConfig
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Σ = s·H⁻¹ about ``center`` with weak directions inflated and per-axis floors.

    ``H`` is small_gicp's Hessian (body frame, about the source frame's origin); the analysis runs
    about the source centroid ``center`` (a far origin would mix rotation into translation) with
    rotations scaled by the cloud's RMS ``radius``, so all six eigenvalues compare. Returns the
    covariance about ``center`` (axes unchanged; ``_about_origin`` maps it back), the scaled
    eigenvalues and the weak eigen-directions (unit 6-vectors in the scaled frame). See
    docs/registration.md.
    """
    Ad = translation_adjoint(np.asarray(center, dtype=np.float64))
    S, _ = _scaling(radius)
    Hu = S @ (Ad.T @ H @ Ad) @ S
    lam, V = np.linalg.eigh(0.5 * (Hu + Hu.T))
    weak_mask = lam < cfg.degeneracy_ratio * max(float(lam[-1]), 1e-300)
    # weak directions: trusted `weak_inflation` times less than H says (their little information is
    # the most easily biased), and a singular one carries none: capped at the weak sigma, not s/λ → ∞
    var = cfg.covariance_scale / np.maximum(lam, 1e-300)
    var = np.where(weak_mask, np.minimum(cfg.weak_inflation * var, cfg.weak_sigma_m**2), var)
    cov_c = _apply_floors(S @ (V * var) @ V.T @ S, cfg)
    return 0.5 * (cov_c + cov_c.T), lam, [V[:, i].copy() for i in np.flatnonzero(weak_mask)]


def _about_origin(cov_c: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Covariance about ``center`` → about the source frame's origin (the Pose3 body frame)."""
    Ad = translation_adjoint(center)
    cov = Ad @ cov_c @ Ad.T
    return 0.5 * (cov + cov.T)


def _apply_floors(cov: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """Raise each axis' variance to its floor by adding the deficit (keeps Σ positive definite)."""
    floor = np.array([cfg.sigma_floor_rot_rad] * 3 + [cfg.sigma_floor_trans_m] * 3) ** 2
    return cov + np.diag(np.maximum(floor - np.diag(cov), 0.0))


def _inverse_spd(A: np.ndarray) -> np.ndarray:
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
