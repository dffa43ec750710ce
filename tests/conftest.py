"""Shared fixtures: the tiny simulated store (built once per test process) and the real data."""

from __future__ import annotations

from pathlib import Path

import pytest

from geoalign.config import load_sim_preset
from geoalign.io.store import DatasetStore
from geoalign.sim.world import simulate

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory) -> DatasetStore:
    path = tmp_path_factory.mktemp("tiny") / "world"
    simulate(load_sim_preset("tiny"), path)
    return DatasetStore.open(path)


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.fail(f"the real test data is missing: {REAL_DATA} (../shared/data/real beside the checkout)")
    return REAL_DATA
