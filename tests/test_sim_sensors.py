"""GNSS and odometry error models: statistics against the configured parameters.

Every bound below is derived from the model (see docs/simulator-sensors.md) and uses fixed seeds,
so the tests are deterministic; tolerances are 3-4 standard errors of the estimate.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoalign.config import GnssConfig, OdometryConfig
from geoalign.geometry import invert, pose_from_xyz_rpy, rpy_of
from geoalign.sim.gnss import GnssMeasurements, gauss_markov, simulate_gnss, sky_mask_directions
from geoalign.sim.odometry import odometry_increment_sigmas, simulate_odometry

DT = 0.1  # truth rate 10 Hz
SPEED = 10.0


def straight(duration_s: float, speed: float = SPEED) -> tuple[np.ndarray, np.ndarray]:
    """A straight, level drive along +x starting at the origin."""
    t = np.arange(int(round(duration_s / DT)) + 1) * DT
    xyz = np.column_stack([speed * t, np.zeros_like(t), np.zeros_like(t)])
    return t, pose_from_xyz_rpy(xyz, np.zeros((len(t), 3)))


def sky_pattern(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A repeating 10-minute street: open sky, a mildly blocked stretch, a canyon, an overpass."""
    phase = t % 600.0
    sky = np.full_like(t, 0.1)
    sky[(phase >= 100) & (phase < 200)] = 0.3  # below the multipath threshold
    canyon = (phase >= 250) & (phase < 450)
    sky[canyon] = 0.6 + 0.4 * ((phase[canyon] - 250.0) / 200.0)  # 0.6 .. 1.0
    cover = (phase >= 500) & (phase < 515)
    return sky, cover


@pytest.fixture(scope="module")
def long_run() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, GnssMeasurements]:
    t, T = straight(2 * 3600.0)
    sky, cover = sky_pattern(t)
    return t, T, sky, cover, simulate_gnss(t, T, sky, cover, GnssConfig(), np.random.default_rng(11))


# ---------------------------------------------------------------- Gauss-Markov


def test_gauss_markov_std_and_autocorrelation() -> None:
    dt, sigma, tau = 0.5, 2.0, 20.0
    x = gauss_markov(200_000, dt, sigma, tau, np.random.default_rng(1))
    assert abs(x.std() / sigma - 1.0) < 0.10
    lag = int(round(tau / dt))
    rho = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert abs(rho - np.exp(-1.0)) < 0.1
    # the first sample is already stationary (no start-up transient from zero)
    rng = np.random.default_rng(2)
    first = np.array([gauss_markov(2, dt, sigma, tau, rng)[0] for _ in range(3000)])
    assert abs(first.std() / sigma - 1.0) < 0.10


# ---------------------------------------------------------------- GNSS


def test_sky_mask_directions() -> None:
    d = sky_mask_directions((15, 30, 45), 12)
    assert d.shape == (36, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sort(np.unique(np.round(np.degrees(np.arcsin(d[:, 2])), 9))), [15, 30, 45])
    az = np.degrees(np.arctan2(d[:12, 1], d[:12, 0])) % 360
    np.testing.assert_allclose(az, np.arange(12) * 30.0, atol=1e-9)


def test_gnss_positions_are_truth_plus_error(long_run) -> None:
    t, _, _, _, g = long_run
    truth = np.column_stack([SPEED * g.t, np.zeros_like(g.t), np.zeros_like(g.t)])
    np.testing.assert_allclose(g.xyz_world - truth, g.true_error, atol=1e-6)


def test_gnss_white_noise_of_first_difference(long_run) -> None:
    _, _, _, _, g = long_run
    cfg = GnssConfig()
    clean = ~g.multipath[1:] & ~g.multipath[:-1] & np.isclose(np.diff(g.t), DT)
    d = np.diff(g.true_error, axis=0)[clean]
    # var(diff) = 2 white^2 + 2 bias^2 (1 - phi): the bias moves a little in 0.1 s too
    phi = np.exp(-DT / cfg.bias_time_constant_s)
    expected = np.sqrt(2 * np.square(cfg.white_sigma_m) + 2 * np.square(cfg.bias_sigma_m) * (1 - phi))
    np.testing.assert_allclose(d.std(axis=0) / expected, 1.0, atol=0.05)


def test_gnss_bias_std_and_time_constant_across_runs() -> None:
    cfg = GnssConfig()
    t, T = straight(400.0)
    sky, cover = np.zeros_like(t), np.zeros(len(t), dtype=bool)
    rng = np.random.default_rng(5)
    lag = int(round(cfg.bias_time_constant_s / DT))
    start, later = [], []
    for _ in range(300):
        e = simulate_gnss(t, T, sky, cover, cfg, rng).true_error
        start.append(e[:50].mean(axis=0))  # 5 s mean: white noise averages out, bias does not
        later.append(e[lag : lag + 50].mean(axis=0))
    start, later = np.array(start), np.array(later)
    np.testing.assert_allclose(start.std(axis=0) / np.asarray(cfg.bias_sigma_m), 1.0, atol=0.15)
    rho = np.mean([np.corrcoef(start[:, i], later[:, i])[0, 1] for i in range(3)])
    assert abs(rho - np.exp(-1.0)) < 0.12


def test_gnss_dropouts_under_cover(long_run) -> None:
    t, _, _, cover, g = long_run
    covered_times = t[cover]
    assert len(g) == len(t) - cover.sum()
    assert not np.isin(np.round(g.t / DT), np.round(covered_times / DT)).any()
    assert np.isin(np.round(t[~cover] / DT), np.round(g.t / DT)).all()


def test_gnss_multipath_only_where_blocked_and_larger(long_run) -> None:
    _, _, _, _, g = long_run
    cfg = GnssConfig()
    sky, _ = sky_pattern(g.t)
    blocked = sky > cfg.multipath_sky_block_threshold
    assert g.multipath.any()
    assert not (g.multipath & ~blocked).any()
    # bursts start as a Poisson process: onsets per second of blocked, burst-free exposure
    prev = np.concatenate([[False], g.multipath[:-1]])
    exposed = blocked & ~prev
    onsets = (g.multipath & ~prev).sum()
    expected = exposed.sum() * (1 - np.exp(-cfg.multipath_burst_rate_hz * DT))
    assert abs(onsets - expected) < 4 * np.sqrt(expected)
    # extra horizontal variance in a burst is (multipath_sigma * sky_blocked)^2 per axis
    e = g.true_error
    extra = e[g.multipath, :2].var(axis=0) - e[~g.multipath & blocked, :2].var(axis=0)
    predicted = np.mean((cfg.multipath_sigma_m * sky[g.multipath]) ** 2)
    np.testing.assert_allclose(extra / predicted, 1.0, atol=0.3)


def test_gnss_reported_sigma_is_optimistic(long_run) -> None:
    _, _, _, _, g = long_run
    cfg = GnssConfig()
    assert (g.sigma >= cfg.reported_sigma_floor_m).all()
    assert (g.sigma.mean(axis=0) < g.true_error.std(axis=0)).all()
    mp = g.multipath
    assert (g.sigma[mp, :2].mean(axis=0) < g.true_error[mp, :2].std(axis=0)).all()
    clean = np.maximum(cfg.reported_sigma_factor * np.asarray(cfg.white_sigma_m), cfg.reported_sigma_floor_m)
    np.testing.assert_allclose(g.sigma[~mp], np.broadcast_to(clean, g.sigma[~mp].shape))
    # larger reported sigma where multipath is active (receiver sees the degraded geometry)
    assert (g.sigma[mp, :2] > clean[:2]).all()


def test_gnss_rate_and_determinism() -> None:
    t, T = straight(120.0)
    sky, cover = sky_pattern(t + 200.0)  # covers the 0.3 -> canyon transition
    cfg = dataclasses.replace(GnssConfig(), rate_hz=1.0)
    a = simulate_gnss(t, T, sky, cover, cfg, np.random.default_rng(3))
    b = simulate_gnss(t, T, sky, cover, cfg, np.random.default_rng(3))
    c = simulate_gnss(t, T, sky, cover, cfg, np.random.default_rng(4))
    np.testing.assert_allclose(np.diff(a.t), 1.0)
    assert len(a) == 121
    for field in dataclasses.fields(GnssMeasurements):
        np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name))
    assert not np.allclose(a.xyz_world, c.xyz_world)


def test_gnss_lever_arm_and_interpolation_on_a_tilted_turning_drive() -> None:
    t = np.arange(301) * DT
    rpy = np.column_stack([0.05 * np.sin(t), 0.08 * np.cos(t / 3), 0.2 * t])
    xyz = np.column_stack([20 * np.sin(0.2 * t), 20 * (1 - np.cos(0.2 * t)), 0.5 * t])
    T = pose_from_xyz_rpy(xyz, rpy)
    sky, cover = np.ones_like(t), np.zeros(len(t), bool)
    noiseless = dataclasses.replace(
        GnssConfig(),
        rate_hz=4.0,
        bias_sigma_m=(0.0, 0.0, 0.0),
        white_sigma_m=(0.0, 0.0, 0.0),
        multipath_sigma_m=0.0,
    )
    g = simulate_gnss(t, T, sky, cover, noiseless, np.random.default_rng(0))
    np.testing.assert_allclose(np.diff(g.t), 0.25)
    truth_xyz = np.column_stack([np.interp(g.t, t, xyz[:, i]) for i in range(3)])
    # without noise the fix is the vehicle origin: a lever arm left in would be ~1.8 m off
    np.testing.assert_allclose(g.xyz_world, truth_xyz, atol=1e-9)
    np.testing.assert_allclose(g.true_error, 0.0, atol=1e-9)


# ---------------------------------------------------------------- odometry


def zero_noise(cfg: OdometryConfig) -> OdometryConfig:
    return dataclasses.replace(cfg, **{f.name: 0.0 for f in dataclasses.fields(cfg)})


def hilly_drive(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A turning drive over rolling hills; each step moves along the vehicle's own x axis."""
    t = np.arange(n) * DT
    rpy = np.column_stack([0.04 * np.sin(t / 7) + 0.02, 0.05 * np.cos(t / 11) - 0.03, 2.5 + 0.05 * t])
    T = pose_from_xyz_rpy(np.zeros((n, 3)), rpy)
    steps = SPEED * DT * T[:-1, :3, 0]  # non-holonomic: no sideways slip
    T[1:, :3, 3] = np.cumsum(steps, axis=0)
    return t, T


def test_odometry_without_noise_reproduces_truth() -> None:
    t, T = hilly_drive(3000)
    o = simulate_odometry(t, T, zero_noise(OdometryConfig()), np.random.default_rng(0))
    assert o.scale == 1.0 and o.yaw_rate_bias_rps == 0.0
    np.testing.assert_allclose(o.T_odom_vehicle[0], np.eye(4), atol=1e-12)
    rel_true = invert(T[:-1]) @ T[1:]
    rel_odom = invert(o.T_odom_vehicle[:-1]) @ o.T_odom_vehicle[1:]
    np.testing.assert_allclose(rel_odom, rel_true, atol=1e-9)
    np.testing.assert_allclose(o.T_odom_vehicle, invert(T[0]) @ T, atol=1e-8)


def circle(length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A level counter-clockwise loop of circumference ``length_m``, start heading +x."""
    duration = length_m / SPEED
    t = np.arange(int(round(duration / DT)) + 1) * DT
    w = 2 * np.pi / duration
    r = SPEED / w
    xyz = np.column_stack([r * np.sin(w * t), r * (1 - np.cos(w * t)), np.zeros_like(t)])
    return t, pose_from_xyz_rpy(xyz, np.column_stack([np.zeros_like(t), np.zeros_like(t), w * t]))


def predicted_drift(t: np.ndarray, T: np.ndarray, scale: float, bias: float) -> np.ndarray:
    """Final position error that scale and yaw bias alone cause (noise-free model, planar).

    Each true world step dp_k is scaled and rotated by the heading error b t_{k-1} accumulated so
    far: e = sum_k s Rz(b t_{k-1}) dp_k - sum_k dp_k, expressed in the start frame.
    """
    dp = (invert(T[0]) @ T)[:, :2, 3]
    dp = np.diff(dp, axis=0)
    a = bias * (t[:-1] - t[0])
    c, s = np.cos(a), np.sin(a)
    rotated = np.column_stack([c * dp[:, 0] - s * dp[:, 1], s * dp[:, 0] + c * dp[:, 1]])
    return (scale * rotated - dp).sum(axis=0)


def random_drift_variance(t: np.ndarray, T: np.ndarray, cfg: OdometryConfig) -> float:
    """2D variance of the final error from the random walks (heading and translation).

    A heading random walk theta(s) = sigma W(s) gives e = sigma int dW(s) J (p_T - p_s), so
    var = sigma^2 int |p_T - p_s|^2 ds; translation noise adds 2 sigma_t^2 L.
    """
    p = T[:, :2, 3]
    sig_yaw = np.radians(cfg.yaw_noise_deg_per_sqrt_s)
    heading = sig_yaw**2 * np.sum(np.sum((p[-1] - p[:-1]) ** 2, axis=1) * np.diff(t))
    length = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()
    return float(heading + 2 * cfg.translation_noise_m_per_sqrt_m**2 * length)


@pytest.mark.parametrize("shape", ["loop", "straight"])
def test_odometry_drift_is_what_scale_and_yaw_bias_predict(shape: str) -> None:
    """1 km at 10 m/s (T = 100 s, L = 1000 m).

    Loop (w = 2 pi / T): heading error b t turns the velocity V e^{iwt} into s V e^{i(w+b)t}, so
    e = s V (e^{ibT} - 1) / (i (w + b)) ~ b L T / (2 pi) along the start heading: 5.6 m at
    1-sigma b; the scale error closes out. Straight: e ~ ((s - 1) L, b L T / 2).
    """
    cfg = OdometryConfig()
    t, T = circle(1000.0) if shape == "loop" else straight(100.0)
    var = random_drift_variance(t, T, cfg)
    errors, predictions = [], []
    for seed in range(20):
        o = simulate_odometry(t, T, cfg, np.random.default_rng(seed))
        errors.append(o.T_odom_vehicle[-1, :2, 3] - (invert(T[0]) @ T[-1])[:2, 3])
        predictions.append(predicted_drift(t, T, o.scale, o.yaw_rate_bias_rps))
        if shape == "loop":  # the closed form for a circle agrees with the sum over steps
            b, w = o.yaw_rate_bias_rps, 2 * np.pi / 100.0
            closed = o.scale * SPEED * np.array([np.sin(b * 100.0), 1 - np.cos(b * 100.0)]) / (w + b)
            np.testing.assert_allclose(predictions[-1], closed, rtol=0.01, atol=0.01)
    e, p = np.array(errors), np.array(predictions)
    slope = np.sum(e * p) / np.sum(p * p)
    assert abs(slope - 1.0) < 0.05
    resid2 = np.sum((e - p) ** 2, axis=1) / var
    assert resid2.max() < 9.0  # within 3 sigma (2D) on every seed
    assert 0.4 < resid2.mean() < 1.8  # the random part is present and of the derived size
    assert np.median(np.linalg.norm(p, axis=1)) > 5 * np.sqrt(var)  # the systematic part dominates


def test_odometry_roll_pitch_stay_near_truth() -> None:
    cfg = OdometryConfig()
    t, T = hilly_drive(6000)
    o = simulate_odometry(t, T, cfg, np.random.default_rng(9))
    est = T[0] @ o.T_odom_vehicle  # odom frame = vehicle frame at the first sample
    err = rpy_of(est)[:, :2] - rpy_of(T)[:, :2]
    sigma = np.radians(cfg.roll_pitch_noise_deg)
    assert np.abs(err).max() < 7 * sigma
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert ((rms > 0.7 * sigma) & (rms < 2.5 * sigma)).all()
    # no drift: integrating tilt would make the last stretch sqrt(6000) times worse than the first
    first, last = np.sqrt(np.mean(err[:600] ** 2)), np.sqrt(np.mean(err[-600:] ** 2))
    assert last < 1.5 * first


def test_odometry_increment_sigmas_are_honest() -> None:
    cfg = OdometryConfig()
    t, T = hilly_drive(31)
    rel_true = invert(T[:-1]) @ T[1:]
    dist = np.linalg.norm(rel_true[:, :3, 3], axis=1)
    sig = odometry_increment_sigmas(dist, np.diff(t), cfg)
    assert sig.shape == (30, 6)
    normalized = []
    rng = np.random.default_rng(21)
    for _ in range(300):  # many runs: the scale and bias are per-run constants
        o = simulate_odometry(t, T, cfg, rng)
        rel = invert(o.T_odom_vehicle[:-1]) @ o.T_odom_vehicle[1:]
        d_rot = np.einsum("kji,kjl->kil", rel_true[:, :3, :3], rel[:, :3, :3])
        rot_err = Rotation.from_matrix(d_rot).as_rotvec()
        trans_err = rel[:, :3, 3] - rel_true[:, :3, 3]
        normalized.append(np.column_stack([rot_err, trans_err]) / sig)
    z = np.concatenate(normalized)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.15)
    # a single scalar call gives the gtsam-ordered (6,) vector
    one = odometry_increment_sigmas(1.0, 0.1, cfg)
    assert one.shape == (6,) and one[3] > one[4]  # scale error lengthens the along-track sigma
