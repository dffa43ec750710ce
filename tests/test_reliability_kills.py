"""kill -9 at a random point of a writing stage or import, then the same command again: it sweeps
what the killed run left, resumes what it finished, and ends where an uninterrupted run ends.
Also a killed ``simulate``'s temporary store, and two writers racing for one store."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_dir
from geoalign.io.store import DatasetStore

CLI = [sys.executable, "-m", "geoalign.cli"]
QUICK_GRAPH = ["--node-every", "4"]


def kill_when(proc: subprocess.Popen, ready, extra_s: float, timeout_s: float = 300.0) -> None:
    """SIGKILL ``proc`` ``extra_s`` after ``ready()`` first holds; fail if it finished first."""
    deadline = time.time() + timeout_s
    while not ready() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(extra_s)
    assert proc.poll() is None, "the command finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def run_ok(args: list[str]) -> None:
    done = subprocess.run(args, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.fixture(scope="module")
def graphed(tiny_store, tmp_path_factory, copy_store) -> DatasetStore:
    """The tiny world with a coarse graph (``QUICK_GRAPH``) for the alignments' kill tests to copy."""
    store = copy_store(tiny_store, tmp_path_factory.mktemp("graphed") / "s")
    run_ok([*CLI, "graph", str(store.root), *QUICK_GRAPH])
    return store


def test_vehicle_to_map_killed_at_a_random_point_resumes_to_the_same_answer(graphed, tmp_path, copy_store):
    store = copy_store(graphed, tmp_path / "s", stages=True)
    quick = tmp_path / "quick.yaml"  # the coarse graph and few registrations: the test is about resuming
    quick.write_text(
        "graph: {node_every: 4}\nvehicle_to_map: {every: 8, submap_ranges_m: [30.0], reregister_degenerate: false,"
        " coarse: {every: 4}}\n"
    )
    align = [*CLI, "align", str(store.root), "--method", "vehicle-to-map", "--config", str(quick)]
    work = store.root / "aligned" / ".vehicle_to_map.work"
    extra = float(np.random.default_rng().uniform(0.0, 2.0))  # a different point of the stage each run
    proc = subprocess.Popen(align, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kill_when(proc, lambda: bool(list(work.glob("chunk_*.parquet"))), extra)
    assert not (store.root / "aligned" / "vehicle_to_map").exists()  # nothing half-written to read
    run_ok(align)
    assert not work.exists() and not list((store.root / "aligned").glob("*.partial-*"))
    from geoalign.graph.stage import read_trajectories

    resumed = read_trajectories(store, "vehicle-to-map")
    run_ok([*align, "--force"])  # uninterrupted, from scratch
    for a, b in zip(resumed, read_trajectories(store, "vehicle-to-map"), strict=True):
        assert a.run == b.run
        assert np.abs(a.T[:, :3, 3] - b.T[:, :3, 3]).max() < 2e-3


def test_an_aerial_import_killed_at_a_random_point_leaves_nothing_half_done(real_data, tmp_path):
    """An uninterrupted import first (its duration sets where the kill may fall), then one killed
    at a random point of that time: whatever it left is no store or the whole store, and the
    same command again gives the uninterrupted import's DSM."""
    src = real_data / "aerial/ahn4_amsterdam/ahn_2496_9727.laz"
    root, fresh = tmp_path / "s", tmp_path / "fresh"

    def args(folder: Path) -> list[str]:
        return [
            *CLI,
            "import",
            "aerial",
            str(folder),
            "--dsm",
            str(src),
            "--crs",
            "EPSG:28992",
            "--source-crs",
            "EPSG:28992",
        ]

    t0 = time.perf_counter()
    run_ok(args(fresh))
    took = time.perf_counter() - t0
    proc = subprocess.Popen(args(root), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(float(np.random.default_rng().uniform(0.2, 0.9)) * took)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    if (root / "dataset.yaml").is_file():  # killed after the store appeared: it is whole
        DatasetStore.open(root).read_dsm()
    else:  # before: there is no store to open
        with pytest.raises(GeoalignError):
            DatasetStore.open(root)
    run_ok(args(root) + (["--force"] if (root / "dataset.yaml").is_file() else []))
    assert not list(root.glob(".aerial-import-*")) and not list(root.glob("aerial.*-*"))
    np.testing.assert_array_equal(DatasetStore.open(root).read_dsm().data, DatasetStore.open(fresh).read_dsm().data)


HOLD = textwrap.dedent(
    """
    import sys, time
    from geoalign.io.atomic import atomic_dir
    with atomic_dir(sys.argv[1]) as tmp:
        (tmp / "half.bin").write_bytes(b"x" * 1000)
        print(tmp, flush=True)
        time.sleep(600)
    """
)


def test_a_killed_writers_temporary_store_is_swept_and_a_live_ones_kept(tmp_path):
    """What a kill -9 of ``simulate`` leaves (``<store>.partial-*``) goes on the next write of that
    store; the temporary folder of a writer still running is left alone."""
    out = tmp_path / "world"
    writers = [
        subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True) for _ in "ab"
    ]
    dead, live = (Path(w.stdout.readline().strip()) for w in writers)  # type: ignore[union-attr]
    os.kill(writers[0].pid, signal.SIGKILL)
    writers[0].wait()
    try:
        old = time.time() - 60
        for p in (dead, live):
            os.utime(p, (old, old))  # past the age a just-created folder is spared for
        with atomic_dir(out) as tmp:
            (tmp / "meta.json").write_text("{}")
        assert not dead.exists(), "the killed writer's folder was not swept"
        assert live.is_dir() and (live / "half.bin").is_file(), "a live writer's folder was swept"
        assert (out / "meta.json").is_file()
    finally:
        writers[1].kill()
        writers[1].wait()


def test_two_graph_runs_at_once_one_computes_the_other_is_told(tiny_store, tmp_path, copy_store):
    store = copy_store(tiny_store, tmp_path / "s")
    args = [*CLI, "graph", str(store.root), "--node-every", "25", "--no-loops"]  # a graph of seconds: it is the race
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(), *p.communicate()) for p in procs]
    codes = sorted(rc for rc, _, _ in results)
    # either both finished in turn (the second found the first's graph current) or one was refused
    refused = [err for rc, _, err in results if rc == 2]
    assert codes in ([0, 0], [0, 2]), results
    for err in refused:
        assert "is being written by geoalign graph" in err and len(err.strip().splitlines()) == 1
    assert (store.root / "graphs" / "self_consistent" / "poses.parquet").is_file()
    assert not list((store.root / "graphs").glob("*.partial-*")) and not list((store.root / "graphs").glob("*.old-*"))


def kill_at_random_point(args: list[str], took_s: float) -> None:
    """Start ``args`` and SIGKILL it at a random point of ``took_s`` (an uninterrupted run's time)."""
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(float(np.random.default_rng().uniform(0.2, 0.9)) * took_s)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def timed_run(args: list[str]) -> float:
    t0 = time.perf_counter()
    run_ok(args)
    return time.perf_counter() - t0


def test_a_drive_import_killed_at_a_random_point_then_repeated_gives_the_uninterrupted_run(real_data, tmp_path):
    drive = real_data / "kitti_raw_2011_09_26_drive_0009" / "2011_09_26"

    def args(folder: Path) -> list[str]:
        return [*CLI, "import", "drive", str(folder), "--format", "kitti", str(drive), "--run", "drive_0009"]

    took = timed_run(args(tmp_path / "fresh"))
    root = tmp_path / "s"
    kill_at_random_point(args(root), took)
    if not (root / "dataset.yaml").is_file():
        run_ok(args(root))  # a killed first import leaves no store; the same command again makes it
    store, fresh = DatasetStore.open(root), DatasetStore.open(tmp_path / "fresh")
    assert store.run_names == fresh.run_names == ["drive_0009"]
    assert not list((root / "runs").glob("*.partial-*"))
    np.testing.assert_array_equal(store.read_gnss("drive_0009").xyz_local, fresh.read_gnss("drive_0009").xyz_local)
    assert len(store.spins("drive_0009").timestamps) == len(fresh.spins("drive_0009").timestamps) == 20


def test_map_to_vehicle_killed_at_a_random_point_then_repeated_gives_the_uninterrupted_answer(
    graphed, tmp_path, copy_store
):
    store = copy_store(graphed, tmp_path / "s", stages=True)
    quick = tmp_path / "quick.yaml"  # each tile over itself, fewer coarse searches: the test is about the writes
    quick.write_text("map_to_vehicle: {window_tiles: 1.0, coarse: {every: 3}}\n")
    align = [*CLI, "align", str(store.root), "--method", "map-to-vehicle", "--config", str(quick)]
    took = timed_run(align)
    field = (store.root / "aligned" / "map_to_vehicle" / "warp_field.tif").read_bytes()
    kill_at_random_point([*align, "--force"], took)
    out = store.root / "aligned" / "map_to_vehicle"
    assert (out / "report.json").is_file()  # the old output stays whole until the new one replaces it
    run_ok([*align, "--force"])
    assert not list((store.root / "aligned").glob("*.partial-*")) and not list((store.root / "aligned").glob("*.old-*"))
    assert (out / "warp_field.tif").read_bytes() == field  # single-threaded registrations: bit-identical
