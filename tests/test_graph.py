"""The self-consistent graph on the tiny world, against simulator truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geoalign.errors import GeoalignError
from geoalign.evaluate.truth import truth_judge
from geoalign.evaluate.truth.graph import graph_truth_report
from geoalign.graph.build import build_self_consistent_graph
from geoalign.graph.config import GraphConfig
from geoalign.graph.export import kitti_text, tum_text
from geoalign.graph.stage import graph_report, read_trajectories, run_graph_stage
from geoalign.io.store import DatasetStore
from geoalign.io.tables import read_table, write_table
from geoalign.progress import NullProgress

CFG = GraphConfig(node_every=2)


def report_with_truth(store, result) -> dict:
    """The stage's report and the truth evaluation's, as the stage writes them for a simulated store."""
    return {**graph_report(result), **graph_truth_report(store, [r.t for r in result.runs], result.T)}


@pytest.fixture(scope="module")
def clean(tiny_store):
    result = build_self_consistent_graph(tiny_store, CFG)
    return result, report_with_truth(tiny_store, result)


def test_graph_is_consistent_and_as_accurate_as_gnss_allows(clean):
    result, report = clean
    assert report["loop_closures_accepted"] >= 5
    assert report["consistency_pairs"] >= 20
    assert report["consistency_rms_m"] <= 0.05
    assert report["consistency_rms_deg"] <= 0.05
    # absolute error: the averaged GNSS bias remains (no better than GNSS allows, no worse either)
    assert 0.1 < report["abs_error_rms_m"] < 1.5
    # against the map-frame truth it is off by the misregistration as well: that is the alignment's job
    assert report["abs_error_map_rms_m"] > 0.3


def test_loops_are_what_makes_the_passes_agree(tiny_store, clean):
    _, with_loops = clean
    cfg = dataclasses.replace(CFG, loops=dataclasses.replace(CFG.loops, enabled=False))
    without = report_with_truth(tiny_store, build_self_consistent_graph(tiny_store, cfg))
    assert without["consistency_rms_m"] > 3 * with_loops["consistency_rms_m"]


def test_false_loops_and_a_gnss_outage_do_not_wreck_the_graph(tiny_store, clean):
    result, clean_report = clean
    run = tiny_store.run_names[0]
    cfg = dataclasses.replace(
        CFG, gnss_outage=(run, 10.0, 30.0), loops=dataclasses.replace(CFG.loops, inject_false_fraction=0.10)
    )
    result2 = build_self_consistent_graph(tiny_store, cfg)
    report = report_with_truth(tiny_store, result2)
    injected = [i for i, lc in enumerate(result2.loops) if lc.injected]
    assert injected and set(injected) <= set(result2.pruned)  # every false loop was found and dropped
    assert report["consistency_rms_m"] <= 2 * clean_report["consistency_rms_m"] + 0.005
    assert report["consistency_rms_deg"] <= 2 * clean_report["consistency_rms_deg"] + 0.005
    # the marginal sigmas know about the outage
    nodes, sigma = result2.runs[0], result2.sigma[0]
    t = nodes.t - nodes.t[0]
    outage = (t > 25) & (t < 35)
    # (loops to the other run still hold it, so the growth is modest)
    assert np.median(sigma[outage, 3:5]) > 1.1 * np.median(sigma[~outage & (t > 45), 3:5])


def test_stage_writes_poses_loops_reports_and_trajectories(tiny_store, tmp_path, monkeypatch, copy_store):
    store = copy_store(tiny_store, tmp_path / "copy")
    cfg = dataclasses.replace(CFG, node_every=4)
    outcome = run_graph_stage(store, cfg, NullProgress(), judge=truth_judge("graph", store))
    report, out = outcome.report, outcome.out
    assert not outcome.reused and out == store.stage_dir("graphs", "self_consistent")
    for name in (
        "poses.parquet",
        "loop_closures.parquet",
        "report.json",
        "meta.json",
        "config.yaml",
        "graph.png",
        "graph_truth.png",
    ):
        assert (out / name).is_file(), name
    for key in (
        "consistency_rms_m",
        "consistency_rms_deg",
        "abs_error_rms_m",
        "abs_error_map_rms_m",
        "nodes",
        "loop_closures_accepted",
        "loop_closures_rejected",
    ):
        assert key in report
    poses = read_trajectories(store)
    assert sum(len(p) for p in poses) == report["nodes"]
    run = store.run_names[0]
    tum = np.loadtxt(out / "tum" / f"{run}.txt")
    np.testing.assert_allclose(tum[:, 1:4], poses[run].T[:, :3, 3], atol=1e-5)
    # the truth at the same times beside it, for evo: its horizontal RMS is the report's, pooled over runs
    errors = []
    for r in store.run_names:
        est, true = np.loadtxt(out / "tum" / f"{r}.txt"), np.loadtxt(out / "tum" / "truth_world" / f"{r}.txt")
        np.testing.assert_allclose(est[:, 0], true[:, 0])
        errors.append(np.linalg.norm(est[:, 1:3] - true[:, 1:3], axis=1))
    assert np.sqrt(np.mean(np.concatenate(errors) ** 2)) == pytest.approx(report["abs_error_rms_m"], abs=2e-6)
    kitti = np.loadtxt(out / "kitti" / f"{store.run_names[0]}.txt")
    assert kitti.shape == (len(tum), 12)
    # a second run with the same inputs does nothing
    mtime = (out / "poses.parquet").stat().st_mtime_ns
    assert run_graph_stage(store, cfg, NullProgress()).reused
    assert (out / "poses.parquet").stat().st_mtime_ns == mtime


def test_tum_and_kitti_text_round_trip():
    from geoalign.geometry import pose_from_xyz_rpy

    T = pose_from_xyz_rpy(np.array([[1.0, 2, 3], [4, 5, 6]]), np.array([[0.1, -0.2, 0.3], [0, 0, -2.0]]))
    tum = np.array([[float(v) for v in line.split()] for line in tum_text(np.array([0.5, 1.5]), T).splitlines()])
    from geoalign.geometry import pose_from_xyz_quat

    np.testing.assert_allclose(pose_from_xyz_quat(tum[:, 1:4], tum[:, 4:8]), T, atol=1e-8)
    kitti = np.array([[float(v) for v in line.split()] for line in kitti_text(T).splitlines()])
    np.testing.assert_allclose(kitti.reshape(2, 3, 4), T[:, :3, :], atol=1e-8)


def test_a_run_without_gnss_is_a_clear_error(tiny_store, tmp_path, copy_store):
    store = copy_store(tiny_store, tmp_path / "copy")
    path = store.root / "runs" / store.run_names[1] / "gnss.parquet"
    cols = read_table(path)
    write_table(path, {k: v[:3] for k, v in cols.items()})
    with pytest.raises(GeoalignError, match=f"run {store.run_names[1]}: only .* GNSS fix"):
        build_self_consistent_graph(DatasetStore.open(store.root), CFG)


def test_nan_odometry_is_a_clear_error(tiny_store, tmp_path, copy_store):
    store = copy_store(tiny_store, tmp_path / "copy")
    path = store.root / "runs" / store.run_names[0] / "odometry.parquet"
    cols = read_table(path)
    cols["x"][100] = np.nan
    write_table(path, cols)
    with pytest.raises(GeoalignError, match="odometry|NaN|non-finite"):
        build_self_consistent_graph(DatasetStore.open(store.root), CFG)


def test_empty_spins_give_rejected_loops_not_a_crash(tiny_store, tmp_path, copy_store):
    from geoalign.io.spins import SpinWriter

    store = copy_store(tiny_store, tmp_path / "copy")
    run = store.run_names[0]
    spins_dir = store.root / "runs" / run / "spins"
    ts = store.spins(run).timestamps
    (spins_dir / "points.bin").unlink()
    with SpinWriter(spins_dir) as w:  # every spin of run 0 is empty
        for t in ts:
            w.append(float(t), np.zeros((0, 3), dtype=np.float32))
    result = build_self_consistent_graph(DatasetStore.open(store.root), CFG)
    with_run0 = [lc for lc in result.loops if 0 in (lc.run_a, lc.run_b)]
    assert with_run0 and not any(lc.accepted for lc in with_run0)
    assert all(lc.reason for lc in with_run0)


def test_odometry_scale_is_recovered_from_a_track():
    from geoalign.graph.nodes import odometry_scale, rigid_2d_fit

    rng = np.random.default_rng(1)
    s = np.linspace(0, 800, 400)
    track = np.column_stack([s, 40 * np.sin(s / 90.0), np.zeros_like(s)])  # a wiggly 800 m drive
    c, si = np.cos(0.7), np.sin(0.7)
    odo_shrink = 1.006  # the odometry measures every distance 1/1.006 of the true one ...
    odo = (track @ np.array([[c, si, 0], [-si, c, 0], [0, 0, 1]])) / odo_shrink + [5.0, -3.0, 0.0]
    gnss_sigma = 0.3
    gnss = track + rng.normal(0, gnss_sigma, track.shape)
    scale = odometry_scale(odo, gnss)
    # ... so the factor that maps it onto GNSS is odo_shrink. The fit's noise is about
    # gnss_sigma / sqrt(sum |xy - mean|^2) = 0.3 m / (~230 m spread * sqrt(400)) ~ 7e-5: 3e-4 is ~4 sigma
    assert scale == pytest.approx(odo_shrink, abs=3e-4)
    odo[:, :2] *= scale
    T = rigid_2d_fit(odo, gnss)
    placed = odo @ T[:3, :3].T + T[:3, 3]
    assert np.sqrt(np.mean(np.sum((placed[:, :2] - track[:, :2]) ** 2, axis=1))) < 0.1


def test_a_constant_yaw_rate_bias_is_measured_and_taken_out_of_the_odometry():
    from geoalign.geometry import pose_from_xyz_rpy
    from geoalign.graph.nodes import RunNodes, fitted_yaw_rate_bias, yaw_rate_corrected

    # a true 90 s drive at 10 m/s that turns left and right, and its odometry: every increment
    # measured exactly but the heading integrated with a gyro bias of 0.03 deg/s (2.7 deg by the end)
    t = np.linspace(0.0, 90.0, 901)
    true_yaw = 0.6 * np.sin(t / 15.0)
    xy = np.cumsum(10.0 * 0.1 * np.column_stack([np.cos(true_yaw), np.sin(true_yaw)]), axis=0)
    T_true = pose_from_xyz_rpy(np.column_stack([xy, np.zeros(len(t))]), np.column_stack([0 * t, 0 * t, true_yaw]))
    bias = np.deg2rad(0.03)
    steps = np.linalg.inv(T_true[:-1]) @ T_true[1:]
    T_odom = [np.eye(4)]
    c, s_ = np.cos(bias * 0.1), np.sin(bias * 0.1)
    turn = np.eye(4)
    turn[:2, :2] = [[c, -s_], [s_, c]]
    for step in steps:
        T_odom.append(T_odom[-1] @ step @ turn)
    T_odom = np.array(T_odom)  # in the odometry's frame: starts at the identity
    # the solved trajectory it is fitted to is off by a constant heading and noisy (0.05 deg)
    rng = np.random.default_rng(3)
    noisy = pose_from_xyz_rpy(
        T_true[:, :3, 3],
        np.column_stack([0 * t, 0 * t, true_yaw + 0.01 + np.deg2rad(0.05) * rng.standard_normal(len(t))]),
    )
    fitted = fitted_yaw_rate_bias(t, T_odom, noisy)
    # noise / sqrt(n) / time spread: 8.7e-4 rad / sqrt(901) / 26 s ~ 1.1e-6 rad/s; 1e-5 is ~9 sigma, the bias 5e-4
    assert fitted == pytest.approx(bias, abs=1e-5)
    run = RunNodes(
        "r", np.arange(len(t)), t, T_odom, np.full((len(t), 3), np.nan), np.full((len(t), 3), np.nan), T_odom
    )
    fixed = yaw_rate_corrected(run, fitted)
    assert fixed.yaw_rate_bias_rps == fitted and fixed.scale == 1.0
    # the corrected odometry is the true drive again, placed at its start: positions 90 s later within
    # a few cm (the raw odometry ends metres off) and the heading within the fit's error times 90 s
    placed = T_true[0] @ fixed.T_odom
    raw = T_true[0] @ T_odom
    end_error = np.linalg.norm(placed[-1, :2, 3] - T_true[-1, :2, 3])
    assert end_error < 0.05 < 1.0 < np.linalg.norm(raw[-1, :2, 3] - T_true[-1, :2, 3])
    heading = np.arctan2(placed[:, 1, 0], placed[:, 0, 0]) - true_yaw
    assert np.max(np.abs(heading)) < 2e-4
    assert fitted_yaw_rate_bias(t, fixed.T_odom, noisy) == pytest.approx(0.0, abs=1e-5)  # nothing left to take out


@pytest.fixture(scope="module")
def drawn_odometry_scales(tiny_store, tmp_path_factory) -> dict[str, float]:
    """The per-run scale factor 1 + N(0, scale_error_sigma) the simulator drew for each run of the
    tiny world (simulate_odometry's first draw from the runs' shared RNG). truth/ does not store it,
    and the draw comes after each earlier run's GNSS and LiDAR draws from that RNG, so the tiny world
    is simulated again (same preset, same seed: the same draws, ~10 s) with simulate_odometry
    wrapped to record what it drew. The replay must have written the very odometry tiny_store holds."""
    import geoalign.sim.world as world
    from geoalign.config import load_sim_preset

    cfg = load_sim_preset("tiny")
    assert cfg.seed == tiny_store.meta.provenance["seed"]
    drawn = []
    simulate_odometry = world.simulate_odometry

    def recording(*args, **kwargs):
        odo = simulate_odometry(*args, **kwargs)
        drawn.append(odo.scale)
        return odo

    replay = tmp_path_factory.mktemp("replay") / "world"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(world, "simulate_odometry", recording)
        world.simulate(cfg, replay)
    again = DatasetStore.open(replay)
    assert again.run_names == tiny_store.run_names and len(drawn) == len(tiny_store.run_names)
    for run in tiny_store.run_names:
        np.testing.assert_array_equal(
            again.read_odometry(run).T_odom_vehicle, tiny_store.read_odometry(run).T_odom_vehicle
        )
    return dict(zip(tiny_store.run_names, drawn))


def test_each_runs_odometry_scale_is_fitted_to_the_truth(clean, drawn_odometry_scales):
    """The refined scales against the scale the simulator drew for each run. The simulator
    multiplies every true increment by its draw s (odometry = s * truth), and the graph's scale
    multiplies the odometry to fit the world, so it should be 1 / s.

    Tolerances: GNSS alone sets the runs' common scale. Its bias (stationary sigma 0.5 m per axis,
    300 s time constant) drifts by 0.5 * sqrt(2 * (1 - exp(-60 / 300))) ~ 0.3 m per axis over a
    ~60 s run, i.e. 0.3 m / ~0.5 km ~ 0.06 % per axis, ~0.1 % in the plane (what the tiny world
    shows: 0.13 % and 0.10 %); 0.002 allows that with margin while the draws (sigma 0.5 %) are far
    wider. The odometry's random walk (0.002 m/sqrt(m)) moves the best-fitting scale away from the
    drawn one by only ~0.002 / sqrt(500 m) ~ 1e-4. Loops tie the runs' scales to each other, which
    cancels most of the common GNSS part: their ratio is held to 0.0005 (the tiny world: ~0.0003),
    less than the drawn ratio's distance from 1, so a graph that fitted no scale fails."""
    result, _ = clean
    true = [1.0 / drawn_odometry_scales[run.run] for run in result.runs]
    fitted = [run.scale for run in result.runs]
    assert len(fitted) >= 2 and all(abs(f - t) < 0.002 for f, t in zip(fitted, true))
    relative_true, relative_fitted = true[0] / true[1], fitted[0] / fitted[1]
    assert abs(relative_fitted - relative_true) < 0.0005 < abs(relative_true - 1.0)


def test_a_large_odometry_scale_error_is_fitted_out_not_kept(tiny_store, drawn_odometry_scales, tmp_path):
    """The tiny world's odometry stretched by a further 1.5 % (3 sigma of the simulator's draw),
    loops off (GNSS alone decides each run's length): the three scale fits must take the runs'
    scale to what GNSS says, i.e. to 1 / (drawn · 1.015) within the 0.2 % GNSS bias allows (as in
    the test above). The default solves the scales with the poses (graph/scale_fit.py). Fitting
    them to each solve instead (``scale_joint=False``) stalls more than 0.2 % off: a solve at
    `odometry_scaled` trusts the odometry's length and moves the scale only a little towards
    GNSS. Without loops every refinement must still be solved (it once returned the solve before
    the refit, and both scales were then the first fit's)."""
    from conftest import copy_of_store

    from geoalign.io.store import StoreWriter

    stretch = 1.015
    store = copy_of_store(tiny_store, tmp_path / "world")
    writer = StoreWriter(store.root)
    for run in store.run_names:
        odo = store.read_odometry(run)
        T = odo.T_odom_vehicle.copy()
        T[:, :3, 3] *= stretch  # every increment's translation, as a scale error does
        writer.write_odometry(run, odo.t, T)
    no_loops = dataclasses.replace(CFG, loops=dataclasses.replace(CFG.loops, enabled=False))
    true = [1.0 / (drawn_odometry_scales[run] * stretch) for run in store.run_names]

    def scale_error(cfg: GraphConfig) -> np.ndarray:
        result = build_self_consistent_graph(store, cfg)
        return np.abs(np.array([run.scale for run in result.runs]) - true)

    fitted = scale_error(no_loops)  # the default: the scales solved with the poses
    stalled = scale_error(dataclasses.replace(no_loops, scale_joint=False))
    assert fitted.max() < 0.002 < stalled.min()
