"""Shared fixtures: the tiny simulated store (built once per test process) and the real data."""

from __future__ import annotations

from pathlib import Path

import pytest

from geoalign.config import load_sim_preset
from geoalign.io.store import DatasetStore
from geoalign.sim.world import simulate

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
def tiny_store(tmp_path_factory) -> DatasetStore:
    path = tmp_path_factory.mktemp("tiny") / "world"
    simulate(load_sim_preset("tiny"), path)
    return DatasetStore.open(path)


def copy_of_store(store: DatasetStore, dest: Path) -> DatasetStore:
    """A private copy of ``store`` (small files copied, the big spin files linked) that a test may
    modify or write stages into without touching the shared one."""
    import shutil

    shutil.copytree(store.root, dest, ignore=shutil.ignore_patterns("points.bin", "graphs", "aligned", "models"))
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
