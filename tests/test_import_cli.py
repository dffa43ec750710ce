"""Real data through the command line: a KITTI drive and an airborne LiDAR tile imported into one
store pass `info`, and `graph` runs on the drive, reporting what it can measure without truth."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from geoalign.cli import app
from geoalign.io.store import DatasetStore

runner = CliRunner(env={"COLUMNS": "240"})  # wide: rich does not wrap the lines checked here


@pytest.fixture(scope="module")
def kitti_store(real_data, tmp_path_factory):
    store = tmp_path_factory.mktemp("kitti") / "store"
    drive = real_data / "kitti_raw_2011_09_26_drive_0009" / "2011_09_26"
    result = runner.invoke(app, ["import", "drive", str(store), "--format", "kitti", str(drive), "--run", "drive_0009"])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())  # rich wraps long lines at the terminal width
    assert "created" in said and "20 spins" in said and "odometry from oxts" in said
    return store


def test_an_imported_kitti_drive_passes_info_and_builds_a_graph(kitti_store):
    result = runner.invoke(app, ["info", str(kitti_store)])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())
    assert "EPSG:32632" in said and "drive_0009" in said and "none yet" in said
    result = runner.invoke(app, ["graph", str(kitti_store)])
    assert result.exit_code == 0, result.output
    report = json.loads((kitti_store / "graphs" / "self_consistent" / "report.json").read_text())
    assert report["nodes"] == 20 and report["runs"] == 1
    # no truth: the report says how far the graph sits from its own (RTK-grade) fixes, and nothing else
    assert "abs_error_rms_m" not in report and "consistency_rms_m" not in report
    assert 0 < report["gnss_residual_rms_m"] < 0.5
    assert (kitti_store / "graphs" / "self_consistent" / "graph.png").is_file()


def test_the_same_drive_again_needs_force_or_another_name(kitti_store, real_data):
    drive = real_data / "kitti_raw_2011_09_26_drive_0009" / "2011_09_26"
    result = runner.invoke(
        app, ["import", "drive", str(kitti_store), "--format", "kitti", str(drive), "--run", "drive_0009"]
    )
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2 and len(errors) == 1 and "--force" in errors[0], result.output
    result = runner.invoke(
        app, ["import", "drive", str(kitti_store), "--format", "kitti", str(drive), "--lidar-topic", "/points"]
    )
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2 and "--lidar-topic" in errors[0] and "kitti" in errors[0], result.output
    assert DatasetStore.open(kitti_store).run_names == ["drive_0009"]


def test_aerial_data_joins_a_store_of_drives(kitti_store, real_data, tmp_path):
    # a DSM GeoTIFF in another CRS (RD New + NAP): reprojected into the store's UTM 32N
    result = runner.invoke(app, ["import", "aerial", str(kitti_store), "--dsm", str(real_data / "ahn_dsm_0p5m.tif")])
    assert result.exit_code == 0, result.output
    store = DatasetStore.open(kitti_store)
    assert store.has_aerial and store.read_dsm().crs == store.meta.crs
    result = runner.invoke(app, ["info", str(kitti_store)])
    said = " ".join(result.output.split())
    assert result.exit_code == 0 and "the DSM covers only 0.0%" in said  # Amsterdam is not Karlsruhe
