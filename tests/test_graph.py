"""The self-consistent graph on the tiny world, against simulator truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geoalign.errors import GeoalignError
from geoalign.graph.build import build_self_consistent_graph
from geoalign.graph.config import GraphConfig
from geoalign.graph.export import kitti_text, tum_text
from geoalign.graph.stage import graph_report, read_graph_poses, run_graph_stage
from geoalign.io.store import DatasetStore
from geoalign.io.tables import read_table, write_table
from geoalign.progress import NullProgress

CFG = GraphConfig(node_every=2)


@pytest.fixture(scope="module")
def clean(tiny_store):
    result = build_self_consistent_graph(tiny_store, CFG)
    return result, graph_report(tiny_store, result)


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
    without = graph_report(tiny_store, build_self_consistent_graph(tiny_store, cfg))
    assert without["consistency_rms_m"] > 3 * with_loops["consistency_rms_m"]


def test_false_loops_and_a_gnss_outage_do_not_wreck_the_graph(tiny_store, clean):
    result, clean_report = clean
    run = tiny_store.run_names[0]
    cfg = dataclasses.replace(CFG, gnss_outage=(run, 10.0, 30.0),
                              loops=dataclasses.replace(CFG.loops, inject_false_fraction=0.10))
    result2 = build_self_consistent_graph(tiny_store, cfg)
    report = graph_report(tiny_store, result2)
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
    report = run_graph_stage(store, cfg, NullProgress())
    out = store.stage_dir("graphs", "self_consistent")
    for name in ("poses.parquet", "loop_closures.parquet", "report.json", "meta.json", "graph.png"):
        assert (out / name).is_file(), name
    for key in ("consistency_rms_m", "consistency_rms_deg", "abs_error_rms_m", "abs_error_map_rms_m", "nodes",
                "loop_closures_accepted", "loop_closures_rejected"):
        assert key in report
    poses = read_graph_poses(store)
    assert sum(len(p["t"]) for p in poses.values()) == report["nodes"]
    tum = np.loadtxt(out / "tum" / f"{store.run_names[0]}.txt")
    np.testing.assert_allclose(tum[:, 1:4], poses[store.run_names[0]]["T"][:, :3, 3], atol=1e-5)
    kitti = np.loadtxt(out / "kitti" / f"{store.run_names[0]}.txt")
    assert kitti.shape == (len(tum), 12)
    # a second run with the same inputs does nothing
    mtime = (out / "poses.parquet").stat().st_mtime_ns
    run_graph_stage(store, cfg, NullProgress())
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
    odo = (track @ np.array([[c, si, 0], [-si, c, 0], [0, 0, 1]])) / 1.006 + [5.0, -3.0, 0.0]
    gnss = track + rng.normal(0, 0.3, track.shape)
    scale = odometry_scale(odo, gnss)
    assert scale == pytest.approx(1.006, abs=3e-4)
    odo[:, :2] *= scale
    T = rigid_2d_fit(odo, gnss)
    placed = odo @ T[:3, :3].T + T[:3, 3]
    assert np.sqrt(np.mean(np.sum((placed[:, :2] - track[:, :2]) ** 2, axis=1))) < 0.1


def test_each_runs_odometry_scale_is_fitted_to_the_truth(tiny_store, clean):
    """The refined scales against the scale each run's odometry truly has (its increments against
    the true poses'). Loops tie the runs' scales to each other tightly; GNSS alone sets their
    common scale (bias ~0.5 m over a 0.5 km run: ~0.1 %)."""
    from geoalign.graph.nodes import fitted_scale, run_nodes
    from geoalign.sim.truth import SimTruth

    result, _ = clean
    truth = SimTruth.of(tiny_store)
    true = []
    for run in result.runs:
        raw = run_nodes(tiny_store, run.run, CFG)
        true.append(fitted_scale(raw.T_odom, truth.world_poses_at(run.run, raw.t)))
    fitted = [run.scale for run in result.runs]
    assert len(fitted) >= 2 and all(abs(f - t) < 0.002 for f, t in zip(fitted, true))
    relative_true, relative_fitted = true[0] / true[1], fitted[0] / fitted[1]
    assert abs(relative_fitted - relative_true) < 0.0005 < abs(relative_true - 1.0)
