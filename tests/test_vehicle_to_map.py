"""Vehicle-to-map alignment on the tiny world, against the truth in the map frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import STAGED_GRAPH

import geoalign.align.vehicle_to_map as v2m
from geoalign.align.vehicle_to_map import VehicleToMapConfig
from geoalign.align.vehicle_to_map_stage import read_first_pass, run_vehicle_to_map_stage
from geoalign.errors import GeoalignError
from geoalign.evaluate.truth import truth_judge
from geoalign.evaluate.truth.vehicle_to_map import near_flagged, v2m_truth_report
from geoalign.graph.stage import load_self_consistent, read_trajectories
from geoalign.io.tables import read_table
from geoalign.progress import NullProgress
from geoalign.registration import prepare

GRAPH = STAGED_GRAPH
CFG = VehicleToMapConfig()  # the staged store's


@pytest.fixture(scope="module")
def aligned(tiny_staged, tmp_path_factory, copy_store):
    """The stage as the shared staged store ran it (found current here: its report as written)."""
    store = copy_store(tiny_staged, tmp_path_factory.mktemp("v2m") / "world", stages=True)
    return store, run_vehicle_to_map_stage(
        store, GRAPH, CFG, NullProgress(), judge=truth_judge("vehicle-to-map", store)
    ).report


def test_map_consistent_poses_agree_with_the_map(aligned):
    store, report = aligned
    assert report["self_consistent_rms_m"] > 0.4  # the misregistration the alignment must remove
    assert report["map_consistent_rms_m"] < 0.06  # 0.028 with the correction field (pose priors 0.081)
    assert report["map_consistent_rms_m"] < report["self_consistent_rms_m"] / 4
    assert report["map_consistent_rms_deg"] < 0.06
    assert report["accepted"] > 0.8 * report["registered"]
    # the marginal sigmas are optimistic (correlated unary errors), but within a factor of 3
    assert 1 / 3 < report["map_consistent_error_over_sigma"] < 3


def test_degenerate_and_rejected_places_are_flagged_and_held_by_the_graph(aligned):
    store, report = aligned
    nodes = read_table(store.stage_dir("aligned", "vehicle_to_map") / "nodes.parquet")
    assert report["degenerate"] >= 3 and nodes["degenerate"].sum() == report["degenerate"]
    assert any("tx" in w for w in nodes["weak_axes"][nodes["degenerate"]])  # along-track on the arterial
    assert nodes["registered_again"].any()  # from the map-consistent pose (step 5)
    rejected = nodes["status"] == "rejected"
    assert rejected.any() and all(nodes["reason"][rejected])  # e.g. under the overpass: the DSM shows the deck
    # held by their neighbours: not far worse than the well-constrained places
    assert report["map_consistent_rms_m_at_degenerate"] < 3 * report["map_consistent_rms_m_elsewhere"]
    # their neighbours (100 m of driving either side) are reported beside them
    assert 0 < report["map_consistent_rms_m_near_degenerate"] < report["self_consistent_rms_m"] / 4
    # the three kinds split the graph's nodes, and say how many each holds
    kinds = ("nodes_at_degenerate", "nodes_near_degenerate", "nodes_elsewhere")
    assert all(report[k] > 0 for k in kinds)
    poses = read_table(store.stage_dir("aligned", "vehicle_to_map") / "poses.parquet", ["node"])
    assert sum(report[k] for k in kinds) == len(poses["node"])  # one row per graph node


def test_a_submap_degenerate_at_the_short_range_is_registered_again_at_the_long_one(aligned):
    store, _ = aligned
    nodes = read_table(store.stage_dir("aligned", "vehicle_to_map") / "nodes.parquet")
    short, long_ = min(CFG.submap_ranges_m), max(CFG.submap_ranges_m)
    used = nodes["submap_range_m"]
    assert set(np.unique(used)) == {short, long_}  # both happen on tiny
    at_short = used == short
    assert np.all(nodes["status"][at_short] != "rejected") and not nodes["degenerate"][at_short].any()
    assert nodes["degenerate"][~at_short].any()  # the arterial stays degenerate at 60 m too


def test_outputs_and_sigmas(aligned):
    store, report = aligned
    out = store.stage_dir("aligned", "vehicle_to_map")
    for name in (
        "poses.parquet",
        "nodes.parquet",
        "first_pass.parquet",
        "coarse_start.parquet",
        "report.json",
        "meta.json",
        "config.yaml",
        "overlay.png",
        "corrections.png",
        "error_vs_truth.png",
    ):
        assert (out / name).is_file(), name
    mc = read_trajectories(store, "vehicle-to-map")
    sc = read_trajectories(store)
    for run in store.run_names:
        assert len(mc[run]) == len(sc[run])
        # the DSM unaries make the poses far more certain than GNSS alone
        assert np.median(mc[run].sigma[:, 3:5]) < np.median(sc[run].sigma[:, 3:5])


def test_an_interrupted_run_resumes_where_it_stopped(aligned, monkeypatch):
    store, report = aligned
    # ~36 registrations: one chunk of 25 is flushed before the stop; no step 5 (it is not resumed)
    cfg = dataclasses.replace(CFG, every=18, reregister_degenerate=False)
    calls = {"n": 0}
    real = v2m.register_node

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 27:
            raise KeyboardInterrupt  # the user pressed Ctrl-C
        return real(*args, **kwargs)

    monkeypatch.setattr(v2m, "register_node", flaky)
    with pytest.raises(KeyboardInterrupt, match=r"^$"):  # flaky's bare Ctrl-C, passed through unwrapped
        run_vehicle_to_map_stage(store, GRAPH, cfg, NullProgress())  # another config: not current
    # the finished stage from before is untouched, and 25 results were kept for resuming
    assert (store.stage_dir("aligned", "vehicle_to_map") / "poses.parquet").is_file()
    calls["n"] = 0
    monkeypatch.setattr(
        v2m, "register_node", lambda *a, **k: (calls.__setitem__("n", calls["n"] + 1), real(*a, **k))[1]
    )
    resumed = run_vehicle_to_map_stage(store, GRAPH, cfg, NullProgress()).report
    total = resumed["registered"]
    assert calls["n"] == total - 25
    assert not (store.root / "aligned" / ".vehicle_to_map.work").exists()


def test_force_starts_clean_without_an_interrupted_runs_registrations(aligned, monkeypatch):
    from geoalign.io.checkpoint import Checkpoint

    store, _ = aligned
    work = store.root / "aligned" / ".vehicle_to_map.work"
    work.mkdir(parents=True, exist_ok=True)
    (work / "chunk_00000.parquet").write_bytes(b"registrations of an interrupted run")
    seen = []

    def stop(checkpoint):  # the stage is about to look for earlier registrations: stop it there
        seen.append(checkpoint.work.exists())
        raise KeyboardInterrupt

    monkeypatch.setattr(Checkpoint, "load", stop)
    with pytest.raises(KeyboardInterrupt, match=r"^$"):
        run_vehicle_to_map_stage(store, GRAPH, CFG, NullProgress(), force=True)
    assert seen == [False]


def test_missing_graph_is_a_clear_error(tiny_store, tmp_path, copy_store):
    store = copy_store(tiny_store, tmp_path / "copy")
    with pytest.raises(GeoalignError, match="geoalign graph"):
        run_vehicle_to_map_stage(store, GRAPH, CFG, NullProgress())


def test_neighbours_of_a_degenerate_stretch_are_the_nodes_driven_just_before_and_after():
    xyz = np.zeros((50, 3))
    xyz[:, 0] = np.arange(50) * 10.0  # a node every 10 m
    flagged = np.zeros(50, dtype=bool)
    flagged[20:23] = True
    assert np.flatnonzero(near_flagged(xyz, flagged, 25.0)).tolist() == [18, 19, 23, 24]
    assert not near_flagged(xyz, np.zeros(50, dtype=bool), 25.0).any()


@pytest.fixture(scope="module")
def first_pass(tiny_staged, tmp_path_factory, copy_store):
    """The stage's inputs and its registrations before the degenerate nodes are run again, as
    the stage wrote them (a copy of its own: tests above rerun the stage in ``aligned``'s)."""
    store = copy_store(tiny_staged, tmp_path_factory.mktemp("v2m-first-pass") / "world", stages=True)
    report = run_vehicle_to_map_stage(store, GRAPH, CFG, NullProgress(), judge=truth_judge("vehicle-to-map", store))
    assert report.reused
    sc, results = read_first_pass(store, GRAPH)
    return store, report.report, sc, results


def test_the_first_pass_as_written_is_where_the_stage_started_and_what_it_registered(first_pass):
    """Two registrations redone from the written start give the written results (to the last
    bits the table's pose columns keep)."""
    store, report, sc, results = first_pass
    assert [(u.run, u.node) for u in results] == v2m.registration_nodes(sc, CFG)
    fresh = load_self_consistent(store, GRAPH)
    moved = np.concatenate([np.hypot(*(a[:, :2, 3] - b[:, :2, 3]).T) for a, b in zip(sc.T, fresh.T)])
    assert report["coarse_offset_median_m"] == pytest.approx(np.median(moved), abs=1e-9)
    points, dsm = v2m.dsm_target(store, sc.T, CFG)
    tasks = v2m.node_tasks(store, sc, CFG, (points, dsm))
    target = prepare(points, tasks.cfg.registration, role="target")
    for u in (results[0], next(u for u in results if u.degenerate and u.accepted)):
        again = v2m.register_node(store, sc, u.run, u.node, target, tasks.cfg)
        np.testing.assert_allclose(again.T_map_vehicle, u.T_map_vehicle, rtol=0, atol=1e-12)
        np.testing.assert_allclose(again.covariance, u.covariance, rtol=1e-9, atol=1e-18)
        assert (again.accepted, again.range_m, again.weak_axes) == (u.accepted, u.range_m, u.weak_axes)


def test_a_stage_written_without_its_first_pass_says_how_to_get_one(tiny_staged, tmp_path, copy_store):
    store = copy_store(tiny_staged, tmp_path / "world", stages=True)
    (store.stage_dir("aligned", "vehicle_to_map") / "first_pass.parquet").unlink()
    with pytest.raises(GeoalignError, match="holds no first pass.*--force"):
        read_first_pass(store, GRAPH)


def test_the_correction_field_beats_pose_priors_on_the_same_registrations(first_pass):
    store, report, sc, results = first_pass
    truth = {}
    for unaries in ("pose", "field"):
        cfg = dataclasses.replace(CFG, unaries=unaries)
        poses, sigmas, _ = v2m.map_consistent_graph(sc, results, GRAPH, cfg)
        truth[unaries] = v2m_truth_report(store, sc.runs, sc.T, poses, results, cfg.tau_s, sigmas)
    # the arterial's trees 20-40 m off the road report the map there, not at the car
    assert truth["field"]["map_consistent_rms_m"] < 0.7 * truth["pose"]["map_consistent_rms_m"]
    assert (
        truth["field"]["map_consistent_rms_m_at_degenerate"] < 0.7 * truth["pose"]["map_consistent_rms_m_at_degenerate"]
    )
    assert truth["field"]["map_consistent_rms_deg"] < truth["pose"]["map_consistent_rms_deg"]


def test_each_runs_gyro_bias_is_measured_by_the_registrations_and_taken_out(first_pass):
    from geoalign.graph.nodes import fitted_yaw_rate_bias
    from geoalign.sim.truth import SimTruth

    store, report, sc, results = first_pass
    truth = SimTruth.of(store)
    use = [u for u in results if u.accepted]
    fitted = v2m.registration_fitted_runs(sc, use, GRAPH, CFG)
    for before, after in zip(v2m.solved_scale_runs(sc), fitted):
        # the truth: the slope of the odometry's heading against the true world heading (the
        # simulator's drawn bias, N(0, 0.02 deg/s), plus what its 0.005 deg/sqrt(s) noise adds)
        true = fitted_yaw_rate_bias(before.t, before.T_odom, truth.world_poses_at(before.run, before.t))
        # (here -0.0038 and -0.0067 deg/s, fitted within 0.001: a fit that measured nothing fails)
        assert after.yaw_rate_bias_rps == pytest.approx(true, abs=np.deg2rad(0.003))
    # and the map-consistent heading is nearer the map's than with the bias left in (0.0196 -> 0.0169 deg)
    rms_deg = {}
    for yaw in (None, CFG.scale_pass_yaw_deg_per_s):
        cfg = dataclasses.replace(CFG, scale_pass_yaw_deg_per_s=yaw)
        poses, _, _ = v2m.map_consistent_graph(sc, results, GRAPH, cfg, with_sigmas=False)
        rms_deg[yaw] = v2m_truth_report(store, sc.runs, sc.T, poses, results, cfg.tau_s)["map_consistent_rms_deg"]
    assert rms_deg[CFG.scale_pass_yaw_deg_per_s] < rms_deg[None]


def test_a_degenerate_stretchs_sigmas_widen_for_its_correlated_errors_and_its_poses_stay(first_pass):
    store, report, sc, results = first_pass
    out = {}
    for rho in (0.0, CFG.degenerate_error_correlation):
        cfg = dataclasses.replace(CFG, degenerate_error_correlation=rho)
        out[rho] = v2m.map_consistent_graph(sc, results, GRAPH, cfg)
    (poses_0, sigmas_0, pruned_0), (poses, sigmas, pruned) = out[0.0], out[CFG.degenerate_error_correlation]
    assert pruned == pruned_0
    for a, b in zip(poses, poses_0):
        np.testing.assert_array_equal(a, b)  # the estimate is the registrations' as they are
    flagged = v2m.degenerate_nodes(sc.runs, results, CFG.tau_s)
    assert np.concatenate(flagged).sum() > 10
    ratio = np.concatenate([s[:, 3] / s0[:, 3] for s, s0 in zip(sigmas, sigmas_0)])  # along the car
    deg = np.concatenate(flagged)
    # the stretches' members (6 to 16 of them here) carry less along-track weight, by their
    # overlapping neighbours; the field, the odometry and the other run still hold those places,
    # so their marginal sigmas widen by less (here median 13 %, at most 23 %)...
    assert np.median(ratio[deg]) > 1.05 and ratio[deg].max() > 1.12
    # ... and far from them the sigmas stay
    far = ~np.concatenate([near_flagged(T[:, :3, 3], f, 100.0) | f for T, f in zip(sc.T, flagged)])
    assert far.sum() > 100 and np.median(ratio[far]) < 1.02
    # less information does not narrow a marginal (but for the Cauchy kernel's weights, which a
    # wider covariance moves: here 0.14 % at most)
    assert np.all(ratio > 0.995)


def test_degenerate_nodes_registered_again_from_the_map_consistent_poses_keep_less_of_their_start(first_pass):
    from geoalign.sim.truth import SimTruth

    store, report, sc, results = first_pass
    runs = sc.runs
    off = dataclasses.replace(CFG, reregister_degenerate=False)
    assert v2m.with_degenerate_reregistered(store, sc, results, GRAPH, off) == (results, [])
    poses, _, _ = v2m.map_consistent_graph(sc, results, GRAPH, CFG, with_sigmas=False)
    again, redone = v2m.reregister_degenerate(store, sc, results, poses, CFG)
    candidates = [i for i, u in enumerate(results) if u.degenerate and u.accepted]
    assert set(redone) <= set(candidates) and len(redone) > 0.8 * len(candidates)  # most reruns are kept
    assert all(again[i] is results[i] for i in range(len(results)) if i not in redone)
    truth = SimTruth.of(store)

    def centre_rms(rs: list, which: list[int]) -> float:  # where each registration measures the map
        e = [
            truth.point_error(
                runs[rs[i].run].run, runs[rs[i].run].t[rs[i].node], rs[i].T_map_vehicle, rs[i].feature_centre
            )
            for i in which
        ]
        return float(np.sqrt(np.mean(np.sum(np.square(e), axis=1))))

    # along weak directions GICP keeps part of its start, so the same registrations started 0.5 m
    # off along their weak direction from the map-consistent poses end farther off where they
    # measure the map (here 0.102 against 0.106 m over the 9 reruns both keep; the 1 % is room for
    # small_gicp's sums over 2 threads, which are not bit-identical run to run). Against the first pass,
    # started from the coarse-corrected self-consistent pose, the gain was 0.145 -> 0.137 m here
    # until the graph solved its odometry scale with the poses; that start is now as good on this
    # world (0.133 against 0.135 m), and step 5 gains on some seeds only (docs/notes/vehicle-to-map.md, step 5).
    shifted_poses = [T.copy() for T in poses]
    for i in candidates:
        u = results[i]
        axis = 0 if "tx" in u.weak_axes else 1 if "ty" in u.weak_axes else None
        if axis is not None:
            step = np.eye(4)
            step[axis, 3] = 0.5
            shifted_poses[u.run][u.node] = poses[u.run][u.node] @ step
    shifted, redone_shifted = v2m.reregister_degenerate(store, sc, results, shifted_poses, CFG)
    common = sorted(set(redone) & set(redone_shifted))
    assert len(common) > 0.5 * len(redone)
    assert centre_rms(again, common) < 0.99 * centre_rms(shifted, common)
    final, sigmas, _ = v2m.map_consistent_graph(sc, again, GRAPH, CFG)
    after = v2m_truth_report(store, runs, sc.T, final, results, CFG.tau_s, sigmas)  # the first pass's degenerate places
    # what the stage did (small_gicp sums over 2 threads: not bit-identical run to run)
    assert after["map_consistent_rms_m"] == pytest.approx(report["map_consistent_rms_m"], rel=0.05)
    before = v2m_truth_report(store, runs, sc.T, poses, results, CFG.tau_s)
    # better registrations there do not always make a better graph there: on this world the
    # degenerate places end 0.062 -> 0.066 m (since the gyro-bias fit; before it the rerun helped),
    # and on tiny seeds 3 and 6 the rerun costs 4-5 mm overall (docs/notes/vehicle-to-map.md)
    assert after["map_consistent_rms_m_at_degenerate"] < 1.15 * before["map_consistent_rms_m_at_degenerate"]


def test_a_graph_three_metres_off_the_map_still_aligns_from_the_coarse_start(aligned, tmp_path, copy_store):
    """The saved self-consistent graph moved 3 m and 1° off (past GICP's 1.5 m basin and its 3 m
    jump gate with the misregistration added): the coarse search finds the offset, and the
    alignment ends as close to the map as from the true graph."""
    from geoalign.align.coarse_start import apply_offsets
    from geoalign.types import TrajectorySet

    store, report = aligned
    moved = copy_store(store, tmp_path / "moved")
    sc = read_trajectories(store)
    shift = np.array([2.4, -1.8, np.radians(1.0)])
    poses = [apply_offsets(tr.T, np.tile(shift, (len(tr), 1))) for tr in sc]
    out = moved.root / "graphs" / "self_consistent"
    out.mkdir(parents=True, exist_ok=True)
    for f in (store.root / "graphs" / "self_consistent").iterdir():
        if f.is_file() and f.name != "poses.parquet":
            (out / f.name).write_bytes(f.read_bytes())
    TrajectorySet.of(sc.runs, [tr.t for tr in sc], poses, [tr.sigma for tr in sc], [tr.spin for tr in sc]).write(
        out / "poses.parquet"
    )
    cfg = dataclasses.replace(CFG, every=20)  # fewer registrations: this test is about the start
    shifted = run_vehicle_to_map_stage(
        moved, GRAPH, cfg, NullProgress(), judge=truth_judge("vehicle-to-map", moved)
    ).report
    assert shifted["self_consistent_rms_m"] > 2.0
    assert shifted["coarse_accepted"] > shifted["coarse_searched"] / 2
    assert abs(shifted["coarse_offset_median_m"] - 3.0) < 1.0  # the shift plus the map's own offset
    assert shifted["map_consistent_rms_m"] < 0.08 and shifted["accepted"] > 0.8 * shifted["registered"]


def test_a_dsm_coarser_than_the_voxel_is_replaced_by_its_points_gridded_at_the_voxel(aligned, tmp_path, copy_store):
    from affine import Affine

    from geoalign.io.raster import Raster, write_raster
    from geoalign.registration.dsm_target import points_covariance_factor

    store, report = aligned
    assert report["target"] == "DSM" and report["target_covariance_factor"] == 1.0  # 0.5 m: as it is
    poses = load_self_consistent(store, GRAPH).T
    points, dsm = v2m.dsm_target(store, poses, CFG)
    assert not dsm.from_points and dsm.raster.resolution == (0.5, 0.5)
    # the same world with its DSM max-pooled to 1 m: the points (4 per m²) are gridded instead
    coarse = copy_store(store, tmp_path / "coarse")
    fine = store.read_dsm()
    h, w = (s // 2 * 2 for s in fine.shape)
    pooled = fine.data[0, :h, :w].reshape(h // 2, 2, w // 2, 2).max(axis=(1, 3))
    t = fine.transform
    write_raster(
        coarse.root / "aerial" / "dsm.tif",
        Raster(pooled[None], Affine(1.0, 0, t.c, 0, -1.0, t.f), fine.crs, float("nan")),
    )
    gridded_points, gridded = v2m.dsm_target(coarse, poses, CFG)
    assert gridded.from_points and gridded.raster.resolution == (0.5, 0.5)
    assert gridded.point_spacing_m == pytest.approx(0.5, rel=0.1)
    assert gridded.covariance_factor == points_covariance_factor(gridded.point_spacing_m) >= 1.0
    # the same surface as the exact 0.5 m DSM wherever both have it (a point 0.1 m noisy in height)
    x, y = gridded.raster.rowcol_to_xy(*np.nonzero(np.isfinite(gridded.raster.data[0])))
    diff = np.abs(fine.sample(x, y, order=0) - gridded.raster.sample(x, y, order=0))
    assert np.nanmedian(diff) < 0.2
    tasks = v2m.node_tasks(coarse, load_self_consistent(store, GRAPH), CFG, (gridded_points, gridded))
    assert tasks.cfg.registration.covariance_scale == CFG.registration.covariance_scale * gridded.covariance_factor
