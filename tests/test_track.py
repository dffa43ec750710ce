"""The tracker: the SE(2) filter on synthetic measurements (known truth, noisy odometry, outliers,
a stretch of bad measurements), the sigma calibration, and the whole loop on the tiny store."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from geoalign.localize import se2
from geoalign.track.calibration import per_axis_scale, read_sigma_scale
from geoalign.track.config import TrackerConfig
from geoalign.track.ekf import log_between
from geoalign.track.filter import Measurement, TrackFilter, odometry_cov

SIGMA = np.array([0.15, 0.15, math.radians(0.3)])  # the synthetic matcher's true 1-sigma


def drive(n: int, rng: np.random.Generator, cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(truth (n,3), measured odometry increments (n-1,3)): 5 m steps along a winding road; the
    odometry's errors are drawn from the filter's own process noise, so the filter is exact."""
    truth = [np.array([0.0, 0.0, 0.3])]
    odometry = []
    for k in range(n - 1):
        step = np.array([5.0, 0.0, math.radians(4.0) * math.sin(k / 15.0)])
        truth.append(se2.compose(truth[-1], step))
        noise = rng.multivariate_normal(np.zeros(3), odometry_cov(step, cfg))
        odometry.append(se2.compose(step, noise))
    return np.array(truth), np.array(odometry)


def measure(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.array([se2.compose(p, rng.normal(0.0, SIGMA)) for p in truth])


def outlier(pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A wrong match: 1.5-3.5 m off in a random direction, up to 3 degrees."""
    a, r = rng.uniform(0, 2 * np.pi), rng.uniform(1.5, 3.5)
    return se2.compose(pose, np.array([r * np.cos(a), r * np.sin(a), math.radians(rng.uniform(-3, 3))]))


def run_filter(cfg: TrackerConfig, truth: np.ndarray, odometry: np.ndarray, meas: np.ndarray, prior: np.ndarray):
    f = TrackFilter(cfg, prior, np.diag([1.5**2, 1.5**2, math.radians(1.5) ** 2]))
    steps = []
    for k in range(len(truth)):
        if k:
            f.predict(odometry[k - 1])
        steps.append(f.correct(Measurement(meas[k], SIGMA)))
    return steps


def errors(truth: np.ndarray, poses: np.ndarray) -> np.ndarray:
    return np.array([log_between(t, p) for t, p in zip(truth, poses)])


def test_the_filter_rejects_outliers_beats_the_raw_measurements_and_is_consistent() -> None:
    cfg = TrackerConfig()
    rng = np.random.default_rng(3)
    truth, odometry = drive(400, rng, cfg)
    meas = measure(truth, rng)
    bad = rng.random(len(truth)) < 0.06
    bad[:5] = False  # the acquisition needs two good windows
    meas[bad] = [outlier(p, rng) for p in truth[bad]]
    steps = run_filter(cfg, truth, odometry, meas, se2.compose(truth[0], np.array([2.0, -2.0, math.radians(2.5)])))
    mode = np.array([s.mode for s in steps])
    accepted = np.array([s.accepted for s in steps])
    assert mode[0] == "acquiring" and mode[1] == "tracking" and (mode[1:] == "tracking").all()
    tracking = np.arange(len(truth)) >= 2
    assert not (accepted & bad).any()  # every outlier (>= 1.5 m off) is gated out
    assert accepted[tracking & ~bad].mean() > 0.97  # and almost no good measurement
    filtered = errors(truth, np.array([s.pose for s in steps]))[tracking]
    raw = errors(truth, meas)[tracking & ~bad]
    rms_f, rms_r = np.sqrt(np.mean(filtered**2, axis=0)), np.sqrt(np.mean(raw**2, axis=0))
    assert (rms_f < 0.8 * rms_r).all(), (rms_f, rms_r)
    cov = np.array([s.cov for s in steps])[tracking]
    nees = np.einsum("ni,nij,nj->n", filtered, np.linalg.inv(cov), filtered)
    assert 2.3 < nees.mean() < 3.8, nees.mean()  # its dof is 3


def test_a_stretch_of_bad_measurements_loses_the_track_and_it_is_reacquired() -> None:
    cfg = TrackerConfig()
    rng = np.random.default_rng(5)
    truth, odometry = drive(160, rng, cfg)
    meas = measure(truth, rng)
    stretch = np.arange(60, 80)
    meas[stretch] = [outlier(p, rng) for p in truth[stretch]]
    steps = run_filter(cfg, truth, odometry, meas, truth[0])
    mode = np.array([s.mode for s in steps])
    assert (mode[2:62] == "tracking").all()
    assert (mode[60 + cfg.lost_after - 1 : 80] == "lost").all()  # lost after lost_after rejections
    assert not any(s.accepted for s in steps[60:80])  # no bad one was believed, not even while lost
    assert mode[81] == "tracking" and steps[81].reacquired  # two good windows agree: re-acquired
    assert (mode[81:] == "tracking").all()
    err = errors(truth, np.array([s.pose for s in steps]))
    sigma = np.sqrt(np.array([np.diag(s.cov) for s in steps]))
    assert (np.abs(err[60:80]) < 4 * sigma[60:80]).all()  # while lost the odometry carries the pose, honestly
    assert np.sqrt(np.mean(err[90:, :2] ** 2)) < 0.12


def test_per_axis_scale_recovers_a_known_miscalibration_despite_outliers() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 1.0, (3000, 3)) * np.array([0.4, 0.5, 2.0])  # sigma 2.5x, 2x too big, 2x too small
    z[:60] *= 25.0  # 2 % gross outliers
    scale, inliers = per_axis_scale(z)
    assert scale == pytest.approx([0.4, 0.5, 2.0], rel=0.06)
    assert 0.015 < 1 - inliers.mean() < 0.04


def test_the_believed_sigma_is_floored_before_and_after_the_calibration_scale() -> None:
    from geoalign.track.tracker import believed_sigma

    floor = np.array([0.1, 0.1, 0.01])
    raw = np.array([0.001, 0.3, 0.05])  # x collapsed onto one cell, y and yaw above the floor
    # a scale above one multiplies the floored sigma: the collapsed axis ends above the floor
    np.testing.assert_allclose(believed_sigma(raw, floor, np.array([2.0, 2.0, 2.0])), [0.2, 0.6, 0.1])
    # a scale below one cannot take any axis under the floor
    np.testing.assert_allclose(believed_sigma(raw, floor, np.array([0.25, 0.25, 0.1])), [0.1, 0.1, 0.01])
    np.testing.assert_allclose(believed_sigma(raw, floor, np.ones(3)), [0.1, 0.3, 0.05])


def test_a_model_without_calibration_keeps_its_sigma(tmp_path) -> None:
    assert (read_sigma_scale(tmp_path) == 1.0).all()
    (tmp_path / "calibration.json").write_text(json.dumps({"sigma_scale": [0.5, 0.5, -1]}))
    from geoalign.errors import GeoalignError

    with pytest.raises(GeoalignError, match="positive"):
        read_sigma_scale(tmp_path)
    (tmp_path / "model.pt").write_bytes(b"weights")  # a calibration of other weights is ignored
    (tmp_path / "calibration.json").write_text(json.dumps({"sigma_scale": [0.5, 2.0, 1.0], "model_digest": "0" * 16}))
    assert (read_sigma_scale(tmp_path) == 1.0).all()


# --- the whole loop on the tiny store ------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_model(tiny_store, tmp_path_factory):
    """A tiny DSM model trained on the truth labels (600 steps, as test_localize_train's)."""
    from geoalign.evaluate.truth.labels import truth_labels
    from geoalign.localize.config import localizer_preset
    from geoalign.localize.train import train

    cfg = localizer_preset("tiny", steps=600, val_every=600, checkpoint_every=600)
    out = tmp_path_factory.mktemp("track") / "model"
    train(tiny_store, truth_labels(tiny_store, "dsm"), "dsm", cfg, out)
    return out


def test_tracking_a_tiny_run_from_a_3m_prior(tiny_store, tiny_model, tmp_path) -> None:
    from geoalign import api
    from geoalign.io.tables import read_table

    offset = (2.0, -2.0, 2.5)  # 2.8 m and 2.5 degrees off: beyond the model's ±2.4 m search
    res = api.track_run(
        store=tiny_store.root, model=tiny_model, run="run_01", labels="truth", start_offset=offset, out=tmp_path
    )
    r = res.report
    keys = ("rms_lateral_m", "rms_longitudinal_m", "rms_yaw_deg", "p99_lateral_m", "p99_longitudinal_m")
    for k in keys + ("p99_yaw_deg", "lost_fraction", "nees_filtered", "nees_raw", "hz", "acquire_s", "reacquire_s"):
        assert k in r, k
    # measured 0.23 / 0.21 m, 0.6 deg RMS: far below the cold start's 2.8 m and 2.5 deg
    assert math.hypot(r["rms_lateral_m"], r["rms_longitudinal_m"]) < 0.3 * math.hypot(*offset[:2])
    assert r["rms_yaw_deg"] < 0.5 * offset[2]
    assert r["lost_fraction"] < 0.1 and r["acquire_s"] <= 2.0 and r["hz"] > 0
    assert 0.3 < r["nees_raw"] < 10 and 0.3 < r["nees_filtered"] < 30  # finite, the right order
    # the same over the held-out frames only, when the run enters the held-out region
    held = res.held_out & ~res.log.lost
    assert (r["nees_filtered_held_out"] is None) == (not held.any())
    if held.any():
        assert 0.1 < r["nees_filtered_held_out"] < 100
    cal = json.loads((tiny_model / "calibration.json").read_text())  # stored beside the model
    assert r["sigma_scale"] == pytest.approx(cal["sigma_scale"])
    assert 2.0 < cal["nees_after"] < 4.0 and cal["samples"] >= 10 and len(cal["model_digest"]) == 16
    table = read_table(tmp_path / "trajectory.parquet", ["t", "x", "y", "yaw", "sigma_x", "sigma_y", "sigma_yaw"])
    assert len(table["t"]) == r["frames"] and (table["sigma_x"] > 0).all()
    assert len((tmp_path / "trajectory.tum").read_text().splitlines()) == r["frames"]
    assert (tmp_path / "track.png").stat().st_size > 30_000
    assert json.loads((tmp_path / "report.json").read_text())["frames"] == r["frames"]


def test_track_command_bad_input(tiny_store, tmp_path) -> None:
    from geoalign.cli import app

    runner = CliRunner()
    for args, words in (
        (["--model", str(tmp_path / "none"), "--run", "run_00"], "no trained model"),
        (["--model", str(tmp_path / "none"), "--run", "run_99"], "unknown run 'run_99'"),
    ):
        result = runner.invoke(app, ["track", str(tiny_store.root), "--labels", "truth", *args])
        lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
        assert result.exit_code == 2 and len(lines) == 1 and "Traceback" not in result.output, result.output
        assert words in lines[0]


def test_benchmark_tracked_rows(tiny_store, tiny_model, tmp_path) -> None:
    """``geoalign benchmark --track``: each model tracks every run; its row scores the held-out frames."""
    from geoalign.evaluate.benchmark import track_all
    from geoalign.evaluate.benchmark_plan import BenchmarkPlan, BenchmarkResult
    from geoalign.evaluate.benchmark_report import results_table
    from geoalign.progress import NullProgress

    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "vehicle-to-map-dsm").symlink_to(tiny_model)  # stands in for a benchmark model
    plan = BenchmarkPlan("tiny", "tiny", ("vehicle-to-map",), ("dsm",), track=True)
    tracks = track_all(tiny_store, tmp_path, plan, NullProgress())
    assert len(tracks) == 1 and tracks[0].metrics["n"] > 10
    assert tracks[0].metrics["horizontal"]["rms_m"] < 1.0  # against a 2.8 m cold start
    assert set(tracks[0].info["runs"]) == set(tiny_store.run_names)
    table = results_table(BenchmarkResult(tmp_path, plan, {}, tracks=tracks))
    assert "| vehicle-to-map (tracked) | dsm |" in table


def test_a_kidnapped_tracker_is_lost_and_reacquires(tiny_store, tiny_model) -> None:
    """The filter's pose moved 5 m across the road (beyond the model's ±2.4 m search) without
    telling it: the verification search contradicts the model's answers there, the track is
    declared lost, searched wide and re-acquired near the truth."""
    from geoalign.evaluate.metrics import vehicle_frame_errors
    from geoalign.evaluate.truth.labels import truth_labels, truth_se2
    from geoalign.localize.infer import load_localizer
    from geoalign.localize.raster import AerialMaps
    from geoalign.track import Tracker, replay_windows
    from geoalign.track.calibration import calibrate_sigma
    from geoalign.track.tracker import sigma_floor

    model = load_localizer(tiny_model)
    labels = truth_labels(tiny_store, "dsm")
    windows = list(replay_windows(tiny_store, "run_01", model.cfg, last_spin=400))
    T, _, _ = labels.run("run_01").at(np.array([windows[0].t]))
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    scale = calibrate_sigma(tiny_store, model, labels, floor=sigma_floor(model.cfg, TrackerConfig())).sigma_scale
    tracker = Tracker(model, maps, tiny_store.meta.T_vehicle_lidar, prior=se2.from_se3(T[0]), sigma_scale=scale)
    kidnap, out = 40, []
    for i, w in enumerate(windows):
        if i == kidnap:
            tracker.filter.ekf.pose = se2.compose(tracker.filter.ekf.pose, np.array([0.0, 5.0, 0.0]))
        out.append(tracker.step(w))
    mode = [e.mode for e in out]
    # the model can match the wrong place confidently for a window or two before the tracker's
    # verification search contradicts it (seen: lost 2 to 4 windows after the kidnap)
    assert mode[kidnap - 1] == "tracking" and "lost" in mode[kidnap : kidnap + 6]
    back = next(i for i in range(kidnap, len(out)) if out[i].reacquired)
    assert back - kidnap <= 8 and all(m == "tracking" for m in mode[back:])
    truth = truth_se2(tiny_store, labels, "dsm", np.full(len(out), "run_01"), np.array([e.t for e in out]))
    err = vehicle_frame_errors(truth, np.array([e.pose for e in out]))
    assert np.hypot(err[kidnap, 0], err[kidnap, 1]) > 4.0  # the kidnap took
    # the verification search found it, and stays quiet on a right track (seen: 0 of 40 before)
    assert any(e.verified and not e.accepted for e in out[kidnap:back])
    assert sum(e.verified for e in out[:kidnap]) <= 4
    # back near the truth: measured 0.35 m at re-acquisition, within 0.9 m after (the tiny model)
    assert np.hypot(err[back, 0], err[back, 1]) < 1.0 and np.abs(err[back:, :2]).max() < 1.5


def test_a_batch_of_tracks_equals_the_tracks_stepped_alone(tiny_store, tiny_model) -> None:
    """BatchTracker: three tracks (two runs, one from a cold start 2.8 m off, one with a gap) in
    one model call per step give what three single Trackers give."""
    from geoalign.evaluate.truth.labels import truth_labels
    from geoalign.localize.infer import load_localizer
    from geoalign.localize.raster import AerialMaps
    from geoalign.track import BatchTracker, Tracker, replay_windows
    from geoalign.track.calibration import read_sigma_scale

    model = load_localizer(tiny_model)
    labels = truth_labels(tiny_store, "dsm")
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    n = 25
    streams = [
        list(replay_windows(tiny_store, "run_00", model.cfg))[:n],
        list(replay_windows(tiny_store, "run_01", model.cfg))[:n],
        list(replay_windows(tiny_store, "run_01", model.cfg, first_spin=300))[:n],
    ]
    offsets = [np.zeros(3), np.array([2.0, -2.0, math.radians(2.5)]), np.array([0.3, 0.2, 0.01])]
    priors = []
    for (run, ws), off in zip((("run_00", streams[0]), ("run_01", streams[1]), ("run_01", streams[2])), offsets):
        T, _, _ = labels.run(run).at(np.array([ws[0].t]))
        priors.append(se2.compose(se2.from_se3(T[0]), off))
    gap = {(2, 7), (2, 8)}  # track 2 gets no window at steps 7 and 8
    scale = read_sigma_scale(tiny_model)
    single = [Tracker(model, maps, tiny_store.meta.T_vehicle_lidar, prior=p, sigma_scale=scale) for p in priors]
    alone = [
        [t.step(w) for k, w in enumerate(ws) if (b, k) not in gap] for b, (t, ws) in enumerate(zip(single, streams))
    ]
    batch = BatchTracker(
        model, maps, tiny_store.meta.T_vehicle_lidar, priors=np.array(priors), sigma_scale=scale, device="cpu"
    )
    together: list[list] = [[], [], []]
    for k in range(n):
        out = batch.step([None if (b, k) in gap else streams[b][k] for b in range(3)])
        for b, e in enumerate(out):
            assert (e is None) == ((b, k) in gap)
            if e is not None:
                together[b].append(e)
    assert any(e.wide for e in alone[1]) and any(e.reacquired for e in alone[1])  # the cold start was searched
    for a_track, b_track in zip(alone, together, strict=True):
        assert len(a_track) == len(b_track)
        for a, b in zip(a_track, b_track, strict=True):
            assert (a.mode, a.accepted, a.wide, a.spin) == (b.mode, b.accepted, b.wide, b.spin)
            # float32 sums in another order (one grouped conv over the batch): 5e-5 m seen
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-3)
            np.testing.assert_allclose(b.cov, a.cov, rtol=1e-3, atol=1e-9)
            if a.measurement is not None:
                np.testing.assert_allclose(b.measurement, a.measurement, atol=1e-3)
                np.testing.assert_allclose(b.measurement_sigma, a.measurement_sigma, rtol=1e-3)


def correlated_errors(n: int, rng: np.random.Generator, share: float, length_m: float, step_m: float) -> np.ndarray:
    """(n,3) measurement errors with SIGMA's variance, ``share`` of it a Gauss-Markov bias of
    correlation length ``length_m`` (windows ``step_m`` apart), the rest white."""
    phi = math.exp(-step_m / length_m)
    bias = np.zeros((n, 3))
    bias[0] = rng.normal(0.0, math.sqrt(share) * SIGMA)
    for k in range(1, n):
        bias[k] = phi * bias[k - 1] + rng.normal(0.0, math.sqrt(share * (1 - phi**2)) * SIGMA)
    return bias + rng.normal(0.0, math.sqrt(1 - share) * SIGMA, (n, 3))


def test_errors_that_persist_from_window_to_window_are_modelled_by_the_bias_state() -> None:
    """Measurement errors 80 % correlated over 50 m (the same scene seen from overlapping rasters):
    the plain filter averages them as independent and is overconfident; with the bias state
    (share, length) it is consistent. Share 0 is the plain filter exactly."""
    cfg = TrackerConfig()
    rng = np.random.default_rng(11)
    truth, odometry = drive(600, rng, cfg)
    e = correlated_errors(len(truth), rng, 0.8, 50.0, 5.0)
    meas = np.array([se2.compose(p, d) for p, d in zip(truth, e)])
    prior_cov = np.diag([1.5**2, 1.5**2, math.radians(1.5) ** 2])

    def nees(share: np.ndarray | None, length: float = 50.0) -> tuple[float, list]:
        f = TrackFilter(cfg, truth[0], prior_cov, share, length)
        steps = []
        for k in range(len(truth)):
            if k:
                f.predict(odometry[k - 1])
            steps.append(f.correct(Measurement(meas[k], SIGMA)))
        err = errors(truth, np.array([s.pose for s in steps]))[20:]
        cov = np.array([s.cov for s in steps])[20:]
        return float(np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err).mean()), steps

    plain, plain_steps = nees(None)
    zero, zero_steps = nees(np.zeros(3))
    biased, _ = nees(np.full(3, 0.8))
    assert plain > 6.0, plain  # overconfident: measured 2-4x its dof
    assert 1.5 < biased < 4.5, biased  # dof 3
    for a, b in zip(plain_steps, zero_steps, strict=True):
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-12)
        np.testing.assert_allclose(b.cov, a.cov, atol=1e-15)


def test_error_correlation_recovers_a_persistent_share_and_its_length() -> None:
    """Samples every 2 m along blocks of a road, normalised errors 60 % a Gauss-Markov bias of
    correlation length 15 m on x, independent on y, a bias that never decays on yaw."""
    from geoalign.track.calibration import error_correlation

    rng = np.random.default_rng(2)
    blocks, per_block, step = 40, 50, 2.0
    run = np.repeat([f"run_{b % 3}" for b in range(blocks)], per_block)
    spin = np.concatenate([b * 1000 + np.arange(per_block) * 2 for b in range(blocks)])
    xy = np.column_stack(
        [np.tile(np.arange(per_block) * step, blocks), np.repeat(np.arange(blocks) * 500.0, per_block)]
    )
    z = np.empty((len(run), 3))
    for b in range(blocks):
        sl = slice(b * per_block, (b + 1) * per_block)
        z[sl] = correlated_errors(per_block, rng, 0.6, 15.0, step) / SIGMA
        z[sl, 1] = rng.normal(size=per_block)
        z[sl, 2] = math.sqrt(0.6) * rng.normal() + math.sqrt(0.4) * rng.normal(size=per_block)
    share, length = error_correlation(z, run, spin, xy, extent_m=51.2)
    # near pairs (<= 12.8 m, 6 m on average) see 0.6 exp(-6/15) = 0.4 of the share
    assert 0.25 < share[0] < 0.55 and 8.0 < length[0] < 30.0, (share, length)
    assert share[1] < 0.08  # independent
    assert 0.45 < share[2] < 0.75 and length[2] > 100.0  # no decay within the extent


def test_track_command_with_correlated_errors(tiny_store, tiny_model, tmp_path) -> None:
    """``geoalign track --correlated-errors``: the filter runs with the calibration's bias state."""
    from geoalign.cli import app

    args = ["track", str(tiny_store.root), "--model", str(tiny_model), "--run", "run_01", "--labels", "truth"]
    result = CliRunner().invoke(app, [*args, "--correlated-errors", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "report.json").read_text())
    cal = json.loads((tiny_model / "calibration.json").read_text())
    assert report["tracker"]["correlated_errors"] is True
    assert report["error_correlation"]["share"] == pytest.approx(cal["correlated_share"])
    assert all(0.0 <= v <= 0.95 for v in cal["correlated_share"]) and len(cal["correlation_length_m"]) == 3
    assert report["frames"] > 50 and np.isfinite(report["rms_lateral_m"])
