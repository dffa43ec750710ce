"""The registration layer: real scan pair, real DSM, degeneracy, rejection, H order, DSM target."""

from __future__ import annotations

import math
from dataclasses import replace

import gtsam
import numpy as np
import pytest
import small_gicp
from affine import Affine
from scipy.spatial.transform import Rotation

from geoalign.errors import GeoalignError
from geoalign.io.pointcloud import read_ply_xyz
from geoalign.io.raster import Raster, read_raster
from geoalign.registration import (
    RegistrationConfig,
    calibrate_covariance_scale,
    covariance_from_hessian,
    prepare,
    reframe_covariance,
    register,
    tangent_error,
)
from geoalign.registration.cross_modal import CrossModalConfig, rasterize_highest, target_from_points
from geoalign.registration.dsm_target import (
    POINTS_COVARIANCE_ANCHORS,
    build_dsm_target,
    dsm_points_in_bounds,
    dsm_surface_points,
    nearest_dsm,
    point_spacing,
    points_covariance_factor,
    registration_dsm,
)

# The reference transform is a small_gicp result at 0.1 m voxels; other voxel sizes land up to
# 0.7 deg away in roll (this pair's weakest axis), so the real-pair tests use the same settings.
REAL_PAIR_CFG = RegistrationConfig(source_voxel_m=0.1, target_voxel_m=0.1, max_correspondence_distance_m=1.0)


def pose(yaw_deg: float = 0.0, xyz=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


def errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) between two poses."""
    dR = T_true[:3, :3].T @ T[:3, :3]
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])), float(np.degrees(Rotation.from_matrix(dR).magnitude()))


@pytest.fixture(scope="module")
def real_pair(real_data):
    src = read_ply_xyz(real_data / "small_gicp_source.ply").astype(np.float64)
    tgt = read_ply_xyz(real_data / "small_gicp_target.ply").astype(np.float64)
    T = np.loadtxt(real_data / "small_gicp_T_target_source.txt")
    U, _, Vt = np.linalg.svd(T[:3, :3])  # the file has 6 digits: re-orthonormalise
    T[:3, :3] = U @ Vt
    return src, tgt, T


@pytest.fixture(scope="module")
def real_dsm(real_data):
    """The AHN DSM, a local origin at its centre, a built-up window and the target built once."""
    raster = read_raster(real_data / "ahn_dsm_0p5m.tif")
    b = raster.bounds()
    origin = np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, 0.0])
    c = np.array([73740.0, 451620.0]) - origin[:2]  # blocks of 10-17 m buildings
    cfg = RegistrationConfig()
    target = build_dsm_target(raster, origin, (c[0] - 80, c[1] - 80, c[0] + 80, c[1] + 80), cfg)
    return raster, origin, c, target, cfg


def synthetic_submap(real_dsm, seed: int = 0) -> np.ndarray:
    """A 60 m x 60 m "LiDAR submap" from the DSM with walls: half the points, 2 cm noise."""
    raster, origin, c, _, _ = real_dsm
    pts = dsm_surface_points(raster, origin, (c[0] - 30, c[1] - 30, c[0] + 30, c[1] + 30))
    rng = np.random.default_rng(seed)
    pts = pts[rng.random(len(pts)) < 0.5]
    return pts + rng.normal(0.0, 0.02, pts.shape)


# --- real scan pair ---------------------------------------------------------------------------


@pytest.mark.parametrize("yaw_deg, xyz", [(3.0, (1.0, 0.0, 0.0)), (-3.0, (0.0, 1.0, 0.0)), (3.0, (0.7, -0.7, 0.0))])
def test_real_pair_recovered_from_perturbed_start(real_pair, yaw_deg, xyz):
    src, tgt, T_ref = real_pair
    cfg = REAL_PAIR_CFG
    res = register(prepare(src, cfg), prepare(tgt, cfg, "target"), T_ref @ pose(yaw_deg, xyz), cfg)
    dt, dr = errors(res.T_target_source, T_ref)
    assert dt < 0.05 and dr < 0.1, (dt, dr)
    assert res.accepted, res.reason
    assert res.reason == ""
    assert res.inlier_ratio > 0.9
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
    np.testing.assert_allclose(res.information @ res.covariance, np.eye(6), atol=1e-6)
    assert not res.degenerate


def test_real_pair_vgicp_and_raw_covariance(real_pair):
    src, tgt, T_ref = real_pair
    cfg = RegistrationConfig(source_voxel_m=0.25, target_voxel_m=0.25, registration_type="VGICP", vgicp_voxel_m=0.5)
    res = register(prepare(src, cfg), prepare(tgt, cfg, "target"), T_ref @ pose(1.0, (0.3, 0.0, 0.0)), cfg)
    assert res.accepted, res.reason
    assert errors(res.T_target_source, T_ref)[0] < 0.05
    # raw H⁻¹ claims millimetres; the reported sigmas are scaled and floored
    assert np.sqrt(np.diag(np.linalg.inv(res.hessian)))[3:].max() < 0.005
    assert np.all(res.sigmas[3:] >= cfg.sigma_floor_trans_m - 1e-12)
    assert np.all(res.sigmas[:3] >= cfg.sigma_floor_rot_rad - 1e-12)


def test_hessian_is_gtsam_order_with_right_perturbations(real_pair):
    """small_gicp's H equals a numerical Gauss-Newton of the same error over Pose3.retract."""
    src, tgt, T_ref = real_pair
    cfg = RegistrationConfig(source_voxel_m=0.5, target_voxel_m=0.5, max_correspondence_distance_m=1.0)
    # a source far from its origin, so rotations and translations mix unless the order is right
    shift = pose(0.0, (30.0, 0.0, 0.0))
    s, t = prepare(src + [30.0, 0.0, 0.0], cfg), prepare(tgt, cfg, "target")
    T0 = T_ref @ np.linalg.inv(shift)
    raw = small_gicp.align(
        t.cloud, s.cloud, t.tree, init_T_target_source=T0, max_correspondence_distance=1.0, max_iterations=1
    )  # H is linearised at T0 exactly
    a, b, M = _correspondences(s, t, T0, 1.0)
    assert len(a) == raw.num_inliers
    H_right = _numeric_gn(a, b, M, T0, lambda P, d: P.retract(d))
    H_left = _numeric_gn(a, b, M, T0, lambda P, d: gtsam.Pose3.Expmap(d).compose(P))
    H_swapped = _numeric_gn(a, b, M, T0, lambda P, d: P.retract(np.r_[d[3:], d[:3]]))
    scale = np.abs(raw.H).max()
    assert np.abs(H_right - raw.H).max() / scale < 1e-6
    assert np.abs(H_left - raw.H).max() / scale > 0.1
    assert np.abs(H_swapped - raw.H).max() / scale > 0.1


def _correspondences(s, t, T, max_dist):
    """Nearest-neighbour pairs and GICP Mahalanobis matrices as small_gicp forms them at T."""
    A, B = s.points, t.points
    CA = np.array(s.cloud.covs())[:, :3, :3]
    CB = np.array(t.cloud.covs())[:, :3, :3]
    idx, sq = t.tree.batch_nearest_neighbor_search(A @ T[:3, :3].T + T[:3, 3], 1)
    idx, sq = np.asarray(idx).ravel(), np.asarray(sq).ravel()
    ok = sq < max_dist**2
    R = T[:3, :3]
    return A[ok], B[idx[ok]], np.linalg.inv(CB[idx[ok]] + R @ CA[ok] @ R.T)


def _numeric_gn(a, b, M, T0, perturb, h=1e-6):
    """Σ Jᵀ M J with J = ∂(b − T(ξ)a)/∂ξ by central differences."""
    P0 = gtsam.Pose3(T0)
    J = np.zeros((len(a), 3, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        Tp, Tm = perturb(P0, d).matrix(), perturb(P0, -d).matrix()
        J[:, :, k] = ((a @ Tm[:3, :3].T + Tm[:3, 3]) - (a @ Tp[:3, :3].T + Tp[:3, 3])) / (2 * h)
    return np.einsum("nik,nij,njl->kl", J, M, J)


# --- real DSM ---------------------------------------------------------------------------------


def test_dsm_submap_recovered_against_dsm_target(real_dsm):
    _, _, c, target, cfg = real_dsm
    sub = synthetic_submap(real_dsm)
    # the known error: 0.8, -0.6, 0.2 m and 1.5 deg yaw about the window centre
    C = pose(0.0, (c[0], c[1], 0.0))
    M = C @ pose(1.5, (0.8, -0.6, 0.2)) @ np.linalg.inv(C)
    moved = (sub - M[:3, 3]) @ M[:3, :3]  # M⁻¹ · sub: registering it back must give M
    res = register(prepare(moved, cfg), target, np.eye(4), cfg)
    dt, dr = errors(res.T_target_source, M)
    assert res.accepted, res.reason
    assert dt < 0.05 and dr < 0.05, (dt, dr)
    # the tangent error the covariance describes is small too, and consistent with the floors
    e = tangent_error(res.T_target_source, M)
    assert np.all(np.abs(e[:3]) < np.deg2rad(0.05)) and np.all(np.abs(e[3:]) < 0.05)


def test_far_start_is_rejected(real_dsm):
    _, _, _, target, cfg = real_dsm
    cfg = replace(cfg, max_iterations=20, source_voxel_m=1.0)  # a wrong basin never settles: keep it fast
    src = prepare(synthetic_submap(real_dsm, seed=1), cfg)
    for start in ((10.0, 0.0, 0.0), (0.0, -10.0, 0.0)):
        res = register(src, target, pose(0.0, start), cfg)
        assert not res.accepted
        assert res.reason
    res = register(src, target, pose(0.0, (3.0, 0.0, 0.0)), cfg)  # recovered, but too far to trust
    assert not res.accepted
    assert res.reason.startswith("jump 3.0 m > 2.0 m"), res.reason


def test_random_points_are_rejected(real_dsm):
    _, _, c, target, cfg = real_dsm
    cfg = replace(cfg, max_iterations=20)
    rng = np.random.default_rng(3)
    junk = np.column_stack([rng.uniform(-30, 30, (5000, 2)) + c, rng.uniform(-5, 40, 5000)])
    res = register(prepare(junk, cfg), target, np.eye(4), cfg)
    assert not res.accepted
    assert res.reason.startswith("inlier ratio"), res.reason


def test_empty_source_is_rejected(real_dsm):
    _, _, _, target, cfg = real_dsm
    res = register(prepare(np.zeros((0, 3)), cfg), target, np.eye(4), cfg)
    assert not res.accepted and res.reason.startswith("too few points")
    assert np.all(res.sigmas[3:] >= cfg.weak_sigma_m - 1e-9)


# --- degeneracy -------------------------------------------------------------------------------


def _plane(rng, origin, u, v, lu, lv, spacing=0.25):
    s = rng.random((int(lu * lv / spacing**2), 2))
    return np.asarray(origin) + s[:, :1] * lu * np.asarray(u) + s[:, 1:] * lv * np.asarray(v)


def _corridor(rng, with_features: bool) -> np.ndarray:
    """Ground and two 80 m walls along x; optionally end walls and a box: a scene with corners."""
    parts = [
        _plane(rng, [-40, -5, 0], [1, 0, 0], [0, 1, 0], 80, 10),
        _plane(rng, [-40, -5, 0], [1, 0, 0], [0, 0, 1], 80, 5),
        _plane(rng, [-40, 5, 0], [1, 0, 0], [0, 0, 1], 80, 5),
    ]
    if with_features:
        parts += [
            _plane(rng, [-40, -5, 0], [0, 1, 0], [0, 0, 1], 10, 5),
            _plane(rng, [40, -5, 0], [0, 1, 0], [0, 0, 1], 10, 5),
            _plane(rng, [0, -5, 0], [0, 1, 0], [0, 0, 1], 3, 3),
            _plane(rng, [0, -2, 0], [1, 0, 0], [0, 0, 1], 4, 3),
        ]
    p = np.concatenate(parts)
    return p + rng.normal(0.0, 0.01, p.shape)


@pytest.mark.parametrize("with_features", [False, True])
def test_corridor_is_degenerate_along_x_and_box_is_not(with_features):
    cfg = RegistrationConfig(source_voxel_m=0.25, target_voxel_m=0.25)
    rng = np.random.default_rng(0)
    target = prepare(_corridor(rng, with_features), cfg, "target")
    source = prepare(_corridor(rng, with_features), cfg)  # another sampling of the same scene
    res = register(source, target, pose(0.0, (0.3, 0.2, 0.1)), cfg)
    assert res.accepted, res.reason
    assert abs(res.T_target_source[1, 3]) < 0.01 and abs(res.T_target_source[2, 3]) < 0.01
    if with_features:
        assert not res.degenerate and res.weak_axes == ()
        assert res.sigmas[3] < 0.1
    else:
        assert res.degenerate and res.weak_axes == ("tx",)
        assert abs(res.weak_directions[0][3]) > 0.99
        assert res.sigmas[3] > 5 * res.sigmas[4]  # inflated along the corridor ...
        assert res.sigmas[4] < 0.1 and res.sigmas[5] < 0.1  # ... not across it


def test_remapped_result_keeps_its_start_along_the_corridor_only():
    """Solution remapping: the weak direction (along the corridor) stays where it started and
    carries nothing (the weak sigma), the constrained ones are solved as without it."""
    cfg = RegistrationConfig(source_voxel_m=0.25, target_voxel_m=0.25)
    rng = np.random.default_rng(0)
    target = prepare(_corridor(rng, False), cfg, "target")
    source = prepare(_corridor(rng, False), cfg)
    start = pose(1.0, (0.3, 0.2, 0.1))
    free = register(source, target, start, cfg)
    kept = register(source, target, start, replace(cfg, remap_weak=True))
    assert kept.accepted and kept.weak_axes == ("tx",)
    # along x: at the start to the millimetre (GICP alone slides on there) ...
    centre_start = start[:3, :3] @ kept.center + start[:3, 3]
    centre_kept = kept.T_target_source[:3, :3] @ kept.center + kept.T_target_source[:3, 3]
    assert abs(centre_kept[0] - centre_start[0]) < 1e-3
    # ... across it and in height and yaw, where GICP put it
    np.testing.assert_allclose(kept.T_target_source[1:3, 3], free.T_target_source[1:3, 3], atol=5e-3)
    assert abs(kept.T_target_source[1, 3]) < 0.01 and errors(kept.T_target_source, pose())[1] < 0.05
    assert math.isclose(kept.sigmas[3], cfg.weak_sigma_m, rel_tol=0.01) and free.sigmas[3] < 0.5 * cfg.weak_sigma_m
    np.testing.assert_allclose(kept.sigmas[4:], free.sigmas[4:], rtol=0.05)


# --- covariance model -------------------------------------------------------------------------


def test_covariance_scale_floor_and_inflation():
    H = np.diag([1e8, 1e8, 1e8, 1e6, 1e6, 1e6])
    base = RegistrationConfig(covariance_scale=1.0, sigma_floor_rot_rad=0.0, sigma_floor_trans_m=0.0)
    c1, _, weak = covariance_from_hessian(H, np.zeros(3), 1.0, base)
    np.testing.assert_allclose(np.diag(c1), 1.0 / np.diag(H), rtol=1e-9)
    assert weak == []
    c4, _, _ = covariance_from_hessian(H, np.zeros(3), 1.0, replace(base, covariance_scale=4.0))
    np.testing.assert_allclose(c4, 4.0 * c1, rtol=1e-9)
    floored, _, _ = covariance_from_hessian(H, np.zeros(3), 1.0, RegistrationConfig(covariance_scale=1.0))
    np.testing.assert_allclose(np.sqrt(np.diag(floored)), [np.deg2rad(0.05)] * 3 + [0.03] * 3, rtol=1e-9)
    Hw = H.copy()
    Hw[4, 4] = 1.0  # no information along y
    cw, _, weak = covariance_from_hessian(Hw, np.zeros(3), 1.0, base)
    assert len(weak) == 1 and abs(weak[0][4]) > 0.999
    # a weak direction is trusted weak_inflation times less than H says ...
    assert math.isclose(cw[4, 4], base.weak_inflation * 1.0, rel_tol=1e-6)
    Hw[4, 4] = 0.0  # ... and one with no information at all gets the weak sigma, not infinity
    cs, _, _ = covariance_from_hessian(Hw, np.zeros(3), 1.0, base)
    assert math.isclose(math.sqrt(cs[4, 4]), base.weak_sigma_m, rel_tol=1e-6)


def test_covariance_about_a_far_centre_maps_back_to_the_origin():
    """The body-frame covariance equals the centred one moved by the adjoint of the centre."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    H = A @ A.T * 1e4 + np.eye(6) * 1e3
    center = np.array([120.0, -40.0, 3.0])
    cfg = RegistrationConfig(
        covariance_scale=1.0, sigma_floor_rot_rad=0.0, sigma_floor_trans_m=0.0, degeneracy_ratio=1e-12
    )
    cov_c, _, _ = covariance_from_hessian(H, center, 5.0, cfg)
    Ad = gtsam.Pose3(gtsam.Rot3(), center).AdjointMap()
    np.testing.assert_allclose(Ad @ cov_c @ Ad.T, np.linalg.inv(H), rtol=1e-6, atol=1e-12)


def test_reframe_covariance_matches_gtsam_adjoint():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T
    T = pose(20.0, (3.0, -2.0, 1.0))
    Ad = gtsam.Pose3(np.linalg.inv(T)).AdjointMap()
    np.testing.assert_allclose(reframe_covariance(cov, T), Ad @ cov @ Ad.T, atol=1e-12)


def test_calibrate_covariance_scale_recovers_the_factor():
    rng = np.random.default_rng(2)
    K = 4000
    A = rng.normal(size=(K, 6, 6)) * 0.1
    covs = A @ np.swapaxes(A, 1, 2) + np.eye(6) * 1e-3
    L = np.linalg.cholesky(9.0 * covs)  # true errors are 3x the claimed sigmas
    e = np.einsum("kij,kj->ki", L, rng.normal(size=(K, 6)))
    assert calibrate_covariance_scale(e, covs) == pytest.approx(9.0, rel=0.08)
    assert calibrate_covariance_scale(e, covs, robust=False) == pytest.approx(9.0, rel=0.08)
    with pytest.raises(GeoalignError, match=r"need errors \(K,6\) and covariances \(K,6,6\), got \(4000, 3\)"):
        calibrate_covariance_scale(e[:, :3], covs)


def test_config_is_validated():
    with pytest.raises(GeoalignError, match="registration_type"):
        RegistrationConfig(registration_type="NDT")
    with pytest.raises(GeoalignError, match="source_voxel_m"):
        RegistrationConfig(source_voxel_m=0.0)
    with pytest.raises(GeoalignError, match=r"\(N, 3\)"):
        prepare(np.zeros((5, 2)), RegistrationConfig())


# --- the DSM as a target ----------------------------------------------------------------------


def _box_raster() -> tuple[Raster, np.ndarray]:
    """40 x 40 px at 0.5 m, ground 0, one 10 m box on pixels [10:30, 10:30], NaN at (2, 3) and (12, 30)."""
    h = np.zeros((40, 40), dtype=np.float32)
    h[10:30, 10:30] = 10.0
    h[2, 3] = np.nan
    h[12, 30] = np.nan  # beside the box's east face: no wall against a missing pixel
    transform = Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 4000020.0)
    return Raster(h[None], transform, "EPSG:32632", float("nan"), ("height",)), np.array([500000.0, 4000000.0, 100.0])


def test_dsm_surface_points_centres_and_nan():
    raster, origin = _box_raster()
    pts = dsm_surface_points(raster, origin, with_walls=False)
    assert len(pts) == 40 * 40 - 2
    assert np.all(np.isfinite(pts))
    # pixel centres: x = 0.25 + 0.5 j, y = 20 - 0.25 - 0.5 i, z = height - 100
    j = (pts[:, 0] - 0.25) / 0.5
    assert np.allclose(j, np.round(j))
    assert not np.any(np.isclose(pts[:, 0], 0.25 + 0.5 * 3) & np.isclose(pts[:, 1], 20 - 0.25 - 0.5 * 2))
    assert set(np.round(pts[:, 2], 6)) == {-100.0, -90.0}


def test_dsm_surface_points_walls_on_the_box_edges_only():
    raster, origin = _box_raster()
    with_walls = dsm_surface_points(raster, origin)
    walls = with_walls[len(dsm_surface_points(raster, origin, with_walls=False)) :] - [0.0, 0.0, -100.0]
    x0, x1, y1, y0 = 5.0, 15.0, 15.0, 5.0  # box footprint: columns 10..29 → x 5..15, rows → y 15..5
    on_x = np.isclose(walls[:, 0], x0) | np.isclose(walls[:, 0], x1)
    on_y = np.isclose(walls[:, 1], y0) | np.isclose(walls[:, 1], y1)
    assert len(walls) > 0 and np.all(on_x | on_y)  # none elsewhere
    assert np.all((walls[:, 2] >= -1e-9) & (walls[:, 2] <= 10 + 1e-9))
    columns = {tuple(np.round(p, 3)) for p in walls[:, :2]}
    assert len(columns) == 4 * 20 - 1  # one column per boundary pixel, one missing beside the NaN
    z = np.unique(np.round(walls[:, 2], 6))
    assert z[0] == 0.0 and z[-1] == 10.0 and np.diff(z).max() <= 0.5 + 1e-9
    assert not np.any(np.isclose(walls[:, 0], x1) & np.isclose(walls[:, 1], 20 - 0.25 - 0.5 * 12))


def test_dsm_surface_points_crop_and_raw_crop():
    raster, origin = _box_raster()
    pts = dsm_surface_points(raster, origin, bounds_local=(0.0, 0.0, 5.0, 5.0), with_walls=True)
    assert len(pts) == 100 and pts[:, 0].max() < 5.0 and pts[:, 1].max() < 5.0
    raw = np.array([[1.0, 1.0, 0.0], [6.0, 1.0, 0.0], [4.9, 4.9, 1.0], [5.0, 1.0, 0.0]])
    np.testing.assert_array_equal(dsm_points_in_bounds(raw, (0.0, 0.0, 5.0, 5.0)), raw[[0, 2]])


def _roof_edges_survey(rng: np.random.Generator, density: float) -> tuple[np.ndarray, np.ndarray]:
    """Airborne-like points (local frame, z noise 0.1 m) over 8 strips 40 m long, each a 10 m roof
    for x < edge and ground beyond; the edges sit at 8 phases of a 1 m cell. Returns the edges."""
    edges = 10.0 + np.arange(8) / 8 + 0.03
    parts = []
    for i, edge in enumerate(edges):
        n = rng.poisson(density * 20.0 * 40.0)
        xy = np.column_stack([rng.uniform(0.0, 20.0, n), rng.uniform(50.0 * i, 50.0 * i + 40.0, n)])
        z = np.where(xy[:, 0] < edge, 10.0, 0.0) + rng.normal(0.0, 0.1, n)
        parts.append(np.column_stack([xy, z]))
    return np.concatenate(parts), edges


def _wall_x(raster: Raster, origin: np.ndarray, strip: int) -> float:
    """Mean x of the wall points of one strip (its middle 30 m, clear of the strip's ends)."""
    walls = dsm_surface_points(raster, origin)[np.isfinite(raster.data[0]).sum() :]
    y = walls[:, 1] - 50.0 * strip
    inner = (y > 5.0) & (y < 35.0) & (walls[:, 0] > 5.0) & (walls[:, 0] < 15.0)
    return float(walls[inner, 0].mean())


def test_nearest_dsm_puts_walls_where_the_edges_are_and_highest_cells_do_not():
    # 2 points/m² (USGS QL2): the highest return per 1 m cell pushes each roof out (0.13-0.18 m
    # on average over rng seeds 0-5) and snaps its wall to a cell edge; the nearest point at
    # 0.5 m leaves the walls unbiased (mean within 0.035 m, RMS 0.04-0.06 m over those seeds)
    rng = np.random.default_rng(3)
    points, edges = _roof_edges_survey(rng, 2.0)
    origin = np.array([500000.0, 4000000.0, 100.0])
    nearest = nearest_dsm(points, origin, "EPSG:32632", 0.5)
    highest = rasterize_highest(points, origin, 1.0, "EPSG:32632")
    err_nearest = np.array([_wall_x(nearest, origin, i) - e for i, e in enumerate(edges)])
    err_highest = np.array([_wall_x(highest, origin, i) - e for i, e in enumerate(edges)])
    assert abs(err_nearest.mean()) < 0.05 and np.sqrt(np.mean(err_nearest**2)) < 0.08
    assert err_highest.mean() > 0.08  # outward: toward the ground side of every edge
    assert np.sqrt(np.mean(err_highest**2)) > 2 * np.sqrt(np.mean(err_nearest**2))


def test_sparse_airborne_points_target_for_a_walled_source_has_its_walls_on_the_edges():
    # geoalign register's target from 2 points/m² for a source that sees walls: a DSM gridded by
    # the nearest point at 0.5 m, so its walls sit on the roof edges (the highest point per 1.4 m
    # cell, twice the spacing, which it used to be, put them 0.41-0.48 m out over rng seeds 0, 1, 5)
    rng = np.random.default_rng(5)
    points, edges = _roof_edges_survey(rng, 2.0)
    origin = np.array([500000.0, 4000000.0, 100.0])
    target = target_from_points(points, origin, "EPSG:32632", CrossModalConfig(), with_walls=True)
    assert target.form == "dsm" and target.spacing_m == 0.5
    walls = target.points[(target.points[:, 2] > 1.0) & (target.points[:, 2] < 9.0)]  # roof 10 m, ground 0
    err = []
    for i, edge in enumerate(edges):
        y = walls[:, 1] - 50.0 * i
        err.append(walls[(y > 5.0) & (y < 35.0), 0].mean() - edge)
    assert abs(np.mean(err)) < 0.05 and np.sqrt(np.mean(np.square(err))) < 0.08
    # without walls wanted (an airborne-like source) the points stay as they are
    plain = target_from_points(points, origin, "EPSG:32632", CrossModalConfig(), with_walls=False)
    assert plain.form == "points" and len(plain.points) == len(points)


def test_nearest_dsm_keeps_holes_and_heights():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0.0, 30.0, (1800, 2))  # 2 points/m²
    xy = xy[np.hypot(xy[:, 0] - 15.0, xy[:, 1] - 15.0) > 5.0]  # a pond of radius 5 m: no returns
    points = np.column_stack([xy, np.full(len(xy), 2.0)])
    origin = np.array([1000.0, 2000.0, 50.0])
    assert point_spacing(points) == pytest.approx(1 / np.sqrt(2.0), rel=0.3)
    dsm = nearest_dsm(points, origin, "EPSG:32632", 0.5, bounds_local=(0.0, 0.0, 30.0, 30.0))
    assert dsm.shape == (60, 60) and dsm.resolution == (0.5, 0.5)
    assert dsm.bounds() == (1000.0, 2000.0, 1030.0, 2030.0)
    h = dsm.data[0]
    rows, cols = np.mgrid[0:60, 0:60]
    x, y = dsm.rowcol_to_xy(rows.astype(float), cols.astype(float))
    r = np.hypot(x - 1015.0, y - 2015.0)
    assert np.all(np.isnan(h[r < 3.5]))  # the pond's middle stays a hole
    inner = (x > 1002) & (x < 1028) & (y > 2002) & (y < 2028) & (r > 6.5)
    assert np.isnan(h[inner]).mean() < 0.01  # within 1.5 spacings of a point: all but ~0.1 %
    assert np.all(h[inner][np.isfinite(h[inner])] == 52.0)  # map heights
    with pytest.raises(GeoalignError):
        nearest_dsm(np.zeros((0, 3)), origin, "EPSG:32632", 0.5)
    with pytest.raises(GeoalignError):
        nearest_dsm(points, origin, "EPSG:32632", 0.0)


def test_registration_dsm_grids_points_only_under_a_coarser_dsm():
    raster, origin = _box_raster()  # 0.5 m pixels
    points = dsm_surface_points(raster, origin, with_walls=False)
    reads: list[int] = []

    def read_points() -> np.ndarray:
        reads.append(1)
        return points

    as_is = registration_dsm(raster, read_points, origin, 0.5)
    assert as_is.raster is raster and not as_is.from_points and as_is.covariance_factor == 1.0
    assert not reads  # a DSM as fine as the voxel: the points are not even read
    assert registration_dsm(raster, None, origin, 0.25).raster is raster
    gridded = registration_dsm(raster, read_points, origin, 0.25, bounds_local=(0.0, 0.0, 20.0, 20.0))
    assert reads == [1]
    assert gridded.from_points and gridded.point_spacing_m == pytest.approx(0.5)
    assert gridded.covariance_factor == pytest.approx(POINTS_COVARIANCE_ANCHORS[0][1])
    fine = gridded.raster
    assert fine.resolution == (0.25, 0.25) and fine.shape == (80, 80)
    assert np.nanmax(fine.data[0]) == 10.0 and np.nanmin(fine.data[0]) == 0.0  # the box and the ground, map heights


def test_points_covariance_factor_passes_its_anchors_and_grows_with_the_spacing():
    for spacing, factor in POINTS_COVARIANCE_ANCHORS:
        assert points_covariance_factor(spacing) == pytest.approx(factor)
    spacings = np.linspace(0.2, 2.0, 50)
    factors = np.array([points_covariance_factor(s) for s in spacings])
    assert np.all(np.diff(factors) >= 0) and factors.min() == 1.0  # never more confident than the exact DSM
    assert points_covariance_factor(1.42) == pytest.approx(4 * POINTS_COVARIANCE_ANCHORS[1][1], rel=0.01)
