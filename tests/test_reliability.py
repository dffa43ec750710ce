"""Stages that cannot go stale, crash or race: freshness by content, one error line for each
failure, leftovers swept, one writer per store."""

from __future__ import annotations

import errno

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import geoalign.graph.stage as graph_stage
from geoalign.align.map_to_vehicle import MapToVehicleConfig
from geoalign.align.map_to_vehicle_stage import map_to_vehicle_inputs
from geoalign.align.vehicle_to_map import VehicleToMapConfig
from geoalign.align.vehicle_to_map_stage import vehicle_to_map_inputs
from geoalign.cli import app
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import graph_inputs
from geoalign.io.lock import store_lock
from geoalign.io.raster import Raster, read_raster, write_raster
from geoalign.io.tables import read_table, write_table

runner = CliRunner(env={"COLUMNS": "240"})  # wide: rich does not wrap the lines checked here
QUICK_GRAPH = ["--node-every", "25", "--no-loops"]  # a graph of ~50 nodes: seconds


def one_error(result) -> str:
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2 and len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


@pytest.fixture()
def store(tiny_store, tmp_path, copy_store):
    return copy_store(tiny_store, tmp_path / "copy")


def fake_graph_outputs(store) -> None:
    """poses.parquet and loop_closures.parquet stand-ins: the inputs digest reads only their bytes."""
    folder = store.root / "graphs" / "self_consistent"
    folder.mkdir(parents=True)
    for name in ("poses.parquet", "loop_closures.parquet"):
        write_table(folder / name, {"x": np.arange(3.0)})


def test_a_changed_dsm_makes_both_alignments_stale(store) -> None:
    fake_graph_outputs(store)
    v2m, m2v = (
        vehicle_to_map_inputs(store, VehicleToMapConfig(), GraphConfig()),
        map_to_vehicle_inputs(store, MapToVehicleConfig()),
    )
    dsm = read_raster(store.root / "aerial" / "dsm.tif")
    (store.root / "aerial" / "dsm.tif").unlink()
    write_raster(
        store.root / "aerial" / "dsm.tif", Raster(dsm.data + 0.5, dsm.transform, dsm.crs, dsm.nodata, ("height",))
    )
    assert vehicle_to_map_inputs(store, VehicleToMapConfig(), GraphConfig())["aerial"] != v2m["aerial"]
    assert map_to_vehicle_inputs(store, MapToVehicleConfig())["aerial"] != m2v["aerial"]
    assert vehicle_to_map_inputs(store, VehicleToMapConfig(every=5), GraphConfig())["config"] != v2m["config"]


def test_bytes_zeroed_in_the_middle_of_the_spins_make_the_graph_stale(tiny_store, tmp_path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny_store.root, copy, ignore=shutil.ignore_patterns("graphs", "aligned", "models", ".geoalign"))
    from geoalign.io.store import DatasetStore

    store = DatasetStore.open(copy)
    before = graph_inputs(store, GraphConfig())
    points = copy / "runs" / store.run_names[0] / "spins" / "points.bin"
    with open(points, "r+b") as fh:
        fh.seek(points.stat().st_size // 2)
        fh.write(bytes(1 << 20))  # a MiB of zeros in the middle: same size
    assert graph_inputs(store, GraphConfig()) != before


def test_graph_config_errors_are_one_line(store) -> None:
    line = one_error(runner.invoke(app, ["graph", str(store.root), "--node-every", "0"]))
    assert "node_every = 0" in line
    assert not (store.root / "graphs").exists()


def test_a_full_disk_is_one_error_line_and_leaves_nothing(store, monkeypatch) -> None:
    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(graph_stage, "write_table", full)
    line = one_error(runner.invoke(app, ["graph", str(store.root), *QUICK_GRAPH]))
    assert "No space left on device" in line and "loop_closures.parquet" in line
    assert not (store.root / "graphs").exists()  # no empty graphs/ and no partial folder


def test_leftovers_of_a_killed_run_are_listed_then_swept(store) -> None:
    partial = store.root / "graphs" / "self_consistent.partial-0badc0de"
    partial.mkdir(parents=True)
    (partial / "poses.parquet").write_bytes(b"half")
    spins = store.root / "runs" / store.run_names[0] / "spins" / "points.bin.partial-12345678"
    spins.write_bytes(b"half a spin")
    result = runner.invoke(app, ["info", str(store.root)])
    assert result.exit_code == 0 and "2 from interrupted writes" in result.output, result.output
    result = runner.invoke(app, ["graph", str(store.root), *QUICK_GRAPH])
    assert result.exit_code == 0, result.output
    assert not partial.exists() and not spins.exists()
    assert (store.root / "graphs" / "self_consistent" / "poses.parquet").is_file()


def test_a_second_writer_exits_saying_who_holds_the_store(store) -> None:
    with store_lock(store.root, "geoalign align (the test's)"):
        line = one_error(runner.invoke(app, ["graph", str(store.root), *QUICK_GRAPH]))
        assert "is being written by geoalign align (the test's)" in line
    assert runner.invoke(app, ["graph", str(store.root), *QUICK_GRAPH]).exit_code == 0  # free again


def test_run_tables_a_stage_would_refuse_are_refused_by_info(store) -> None:
    run = store.run_names[0]
    odo = store.root / "runs" / run / "odometry.parquet"
    cols = read_table(odo)
    cols["qw"] = cols["qw"] * 2.0
    write_table(odo, cols)
    gnss = store.root / "runs" / store.run_names[1] / "gnss.parquet"
    empty = {k: v[:0] for k, v in read_table(gnss).items()}
    write_table(gnss, empty)
    assert pq.read_metadata(gnss).num_rows == 0
    line = one_error(runner.invoke(app, ["info", str(store.root)]))
    assert "quaternion(s) are not of unit length" in line and "gnss.parquet: has no rows" in line


def test_invalid_yaml_is_one_line_with_its_place(store) -> None:
    (store.root / "dataset.yaml").write_text("name: [tiny\ncrs: EPSG:32632\n")
    line = one_error(runner.invoke(app, ["info", str(store.root)]))
    assert "invalid YAML" in line and "line 2" in line


def test_an_interrupted_graph_resumes_its_loop_closures(store, monkeypatch) -> None:
    import geoalign.graph.build as build
    from geoalign.graph.stage import run_graph_stage
    from geoalign.progress import NullProgress

    cfg = GraphConfig(node_every=4)
    real, calls = build.verify_candidate, {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 27:
            raise KeyboardInterrupt  # Ctrl-C after 26 verified candidates: 25 were flushed
        return real(*args, **kwargs)

    monkeypatch.setattr(build, "verify_candidate", flaky)
    with pytest.raises(KeyboardInterrupt, match=r"^$"):
        run_graph_stage(store, cfg, NullProgress())
    assert (store.root / "graphs" / ".self_consistent.work").is_dir()
    calls["n"] = 0
    monkeypatch.setattr(
        build, "verify_candidate", lambda *a, **k: (calls.__setitem__("n", calls["n"] + 1), real(*a, **k))[1]
    )
    report = run_graph_stage(store, cfg, NullProgress()).report
    total = report["loop_closures_accepted"] + report["loop_closures_rejected"]
    assert total > 27 and calls["n"] == total - 25
    assert not (store.root / "graphs" / ".self_consistent.work").exists()


def test_a_graph_killed_with_sigkill_resumes_to_the_same_answer(store, tmp_path) -> None:
    """kill -9 once the first loop closures are flushed; the next run sweeps nothing it should
    keep, resumes, and gives the poses of an uninterrupted run (to small_gicp's thread noise)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from geoalign.graph.stage import read_trajectories

    args = [sys.executable, "-m", "geoalign.cli", "graph", str(store.root), "--node-every", "4"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    work = store.root / "graphs" / ".self_consistent.work"
    deadline = time.time() + 300
    while not list(work.glob("chunk_*.parquet")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the graph finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (store.root / "graphs" / "self_consistent").exists()  # nothing half-written to read
    resumed = subprocess.run(args, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert not work.exists()
    after_kill = read_trajectories(store)
    fresh = subprocess.run([*args, "--force"], capture_output=True, text=True)  # uninterrupted, from scratch
    assert fresh.returncode == 0, fresh.stderr
    for a, b in zip(after_kill, read_trajectories(store), strict=True):
        assert np.abs(a.T[:, :3, 3] - b.T[:, :3, 3]).max() < 1e-3
