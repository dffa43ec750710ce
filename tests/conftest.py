"""Shared fixtures: the tiny simulated store and the tiny store with its default stages (each built
once per test run, whichever test process asks first, and copied for each process), and the real
data."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock

from geoalign.config import load_sim_preset
from geoalign.graph.config import GraphConfig
from geoalign.io.store import DatasetStore
from geoalign.sim.world import simulate

# the graph of the tests that align: every 2nd spin a node, the stages' other settings their defaults
STAGED_GRAPH = GraphConfig(node_every=2)

# The slowest test files, slowest first (from about 250 s down to 20 s). `make test` hands files
# to its two workers in collection order (--no-loadscope-reorder): the long ones start first and
# the many quick ones fill in behind, so that neither worker waits long on the other's last file.
SLOW_FILES_FIRST = [
    "test_vehicle_to_map.py",  # the first to ask builds the staged store (tiny_staged)
    "test_parallel.py",
    "test_reliability_kills.py",
    "test_graph.py",
    "test_map_to_vehicle.py",
    "test_reliability.py",
    "test_benchmark.py",
    "test_benchmark_seed.py",
    "test_localize_train.py",
    "test_track.py",
]


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """One torch thread per test process: the suite runs two processes on two cores, and two torch
    threads each would stall one another (docs/localizer.md)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def run_tmp(tmp_path_factory, request) -> Path:
    """A folder every test process of this run sees: xdist's workers each have their own base
    folder, side by side in one parent."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if hasattr(request.config, "workerinput") else base  # an xdist worker, or not


def built_once(folder: Path, build: Callable[[Path], None]) -> Path:
    """``folder``, made by ``build`` in the first test process that asks; the others wait for it."""
    with FileLock(str(folder) + ".lock"):
        done = folder / ".built"
        if not done.is_file():
            shutil.rmtree(folder, ignore_errors=True)  # a test process that died while building
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def tiny_world(run_tmp) -> DatasetStore:
    """The tiny preset's world, simulated once per test run. Read it only: tests take copies."""
    folder = built_once(run_tmp / "tiny", lambda f: simulate(load_sim_preset("tiny"), f / "world"))
    return DatasetStore.open(folder / "world")


@pytest.fixture(scope="session")
def tiny_store(tiny_world, tmp_path_factory) -> DatasetStore:
    """This test process's copy of the tiny world."""
    return copy_of_store(tiny_world, tmp_path_factory.mktemp("tiny") / "world")


@pytest.fixture(scope="session")
def tiny_staged(tiny_world, run_tmp) -> DatasetStore:
    """The tiny world with the graph (``STAGED_GRAPH``) and both alignments at their defaults, as
    the public API runs them, built once per test run for the stage and benchmark tests. Read it
    only: tests take copies (``copy_store(tiny_staged, dest, stages=True)``)."""
    import geoalign.api as api

    def build(folder: Path) -> None:
        store = copy_of_store(tiny_world, folder / "world")
        api.build_graph(store=store, config=STAGED_GRAPH)
        for method in ("vehicle-to-map", "map-to-vehicle"):
            api.align(store=store, method=method, graph_config=STAGED_GRAPH)

    return DatasetStore.open(built_once(run_tmp / "tiny-staged", build) / "world")


def copy_of_store(store: DatasetStore, dest: Path, stages: bool = False) -> DatasetStore:
    """A private copy of ``store`` (small files copied, the big spin files linked) that a test may
    modify or write stages into without touching the shared one; with ``stages`` its graph and
    alignments come along (current in the copy: their inputs are the same)."""
    skip = ["points.bin", "models"] + ([] if stages else ["graphs", "aligned"])
    shutil.copytree(store.root, dest, ignore=shutil.ignore_patterns(*skip))
    for run in store.run_names:
        (dest / "runs" / run / "spins" / "points.bin").symlink_to(store.root / "runs" / run / "spins" / "points.bin")
    return DatasetStore.open(dest)


@pytest.fixture(scope="session")
def copy_store():
    return copy_of_store


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.fail(f"the real test data is missing: {REAL_DATA} (../shared/data/real beside the checkout)")
    return REAL_DATA


@pytest.fixture
def count_calls(monkeypatch):
    """``count_calls(module, name)``: ``module.name`` replaced, for this test, by a wrapper that
    calls it and appends to the returned list (a test then asserts how often a path was taken)."""

    def patch(module, name: str) -> list[int]:
        calls: list[int] = []
        original = getattr(module, name)

        def counting(*args, **kwargs):
            calls.append(1)
            return original(*args, **kwargs)

        monkeypatch.setattr(module, name, counting)
        return calls

    return patch
