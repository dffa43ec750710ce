"""The command line: bad input gives one clear error line, exit code 2, and no partial store."""

from __future__ import annotations

import numpy as np
import yaml
from typer.testing import CliRunner

import geoalign.sim.world as world
from geoalign.cli import app
from geoalign.errors import GeoalignError

runner = CliRunner()


def _one_error_line(result) -> str:
    """The single ``error:`` line (progress bars may stand above it); no traceback."""
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2, result.output
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    return errors[0]


def _leftovers(parent) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if "partial" in p.name)


def test_unknown_preset(tmp_path):
    line = _one_error_line(runner.invoke(app, ["simulate", "--preset", "huge", "--out", str(tmp_path / "w")]))
    assert "unknown preset 'huge'" in line and "tiny" in line
    assert list(tmp_path.iterdir()) == []


def test_unwritable_output(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    line = _one_error_line(runner.invoke(app, ["simulate", "--preset", "tiny", "--out", str(blocker / "w")]))
    assert "cannot write" in line


def test_existing_store_is_not_overwritten_without_force(tmp_path):
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "keep.txt").write_text("mine")
    line = _one_error_line(runner.invoke(app, ["simulate", "--preset", "tiny", "--out", str(tmp_path / "w")]))
    assert "exists" in line
    assert (tmp_path / "w" / "keep.txt").read_text() == "mine"


def test_failure_midway_leaves_no_partial_store(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise GeoalignError("simulated failure while writing the runs")

    monkeypatch.setattr(world, "_write_run", broken)
    line = _one_error_line(runner.invoke(app, ["simulate", "--preset", "tiny", "--out", str(tmp_path / "w")]))
    assert "simulated failure" in line
    assert not (tmp_path / "w").exists() and _leftovers(tmp_path) == []


def test_missing_store(tmp_path):
    for cmd in (["info", str(tmp_path / "nope")], ["show", str(tmp_path / "nope"), "--out", str(tmp_path / "x.png")]):
        line = _one_error_line(runner.invoke(app, cmd))
        assert "nope" in line


def test_wrong_schema_version(tmp_path, tiny_store, copy_store):
    copy = copy_store(tiny_store, tmp_path / "copy").root
    meta = yaml.safe_load((copy / "dataset.yaml").read_text())
    meta["schema_version"] = 99
    (copy / "dataset.yaml").write_text(yaml.safe_dump(meta))
    line = _one_error_line(runner.invoke(app, ["info", str(copy)]))
    assert "schema version 99" in line
    meta["schema_version"] = 1
    (copy / "dataset.yaml").write_text(yaml.safe_dump(meta))
    (copy / "runs" / tiny_store.run_names[0] / "gnss.parquet").unlink()
    line = _one_error_line(runner.invoke(app, ["info", str(copy)]))
    assert "gnss.parquet" in line


def test_info_and_show_on_tiny(tmp_path, tiny_store):
    result = runner.invoke(app, ["info", str(tiny_store.root)])
    assert result.exit_code == 0, result.output
    assert "EPSG:32632" in result.output and "run_00" in result.output and "spins" in result.output
    png = tmp_path / "world.png"
    result = runner.invoke(app, ["show", str(tiny_store.root), "--out", str(png)])
    assert result.exit_code == 0, result.output
    from PIL import Image

    img = np.asarray(Image.open(png))
    assert img.shape[0] > 800 and img.shape[1] > 800 and img.std() > 20  # a real picture, not blank


def test_train_evaluate_localize_from_the_command_line(tmp_path, tiny_store, copy_store):
    store = copy_store(tiny_store, tmp_path / "copy")
    model = tmp_path / "model"
    config = tmp_path / "stages.yaml"
    config.write_text("localizer:\n  steps: 3\n")  # over the tiny preset's 20
    result = runner.invoke(
        app,
        [
            "train",
            str(store.root),
            "--labels",
            "truth",
            "--modality",
            "dsm",
            "--preset",
            "tiny",
            "--config",
            str(config),
            "--out",
            str(model),
        ],
    )
    assert result.exit_code == 0, result.output
    assert (model / "model.pt").is_file() and "(3 steps" in result.output
    result = runner.invoke(
        app,
        [
            "evaluate",
            str(store.root),
            "--model",
            str(model),
            "--labels",
            "truth",
            "--preset",
            "tiny",
            "--max-samples",
            "6",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "RMS lat" in result.output and "| 6 |" in result.output
    png = tmp_path / "loc.png"
    result = runner.invoke(
        app,
        [
            "localize",
            str(store.root),
            "--model",
            str(model),
            "--run",
            store.run_names[0],
            "--spin",
            "200",
            "--labels",
            "truth",
            "--figure",
            str(png),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "estimate in the prior frame" in result.output and png.stat().st_size > 10_000
    line = _one_error_line(
        runner.invoke(app, ["train", str(store.root), "--labels", "vehicle-to-map", "--preset", "tiny"])
    )
    assert "vehicle_to_map" in line or "unknown labels" in line  # no alignment stage in this copy yet


def test_bad_benchmark_and_align_arguments(tmp_path, tiny_store):
    line = _one_error_line(
        runner.invoke(app, ["benchmark", "--preset", "tiny", "--out", str(tmp_path / "b"), "--methods", "none,best"])
    )
    assert "unknown method/modality best" in line
    line = _one_error_line(runner.invoke(app, ["align", str(tiny_store.root), "--method", "sideways"]))
    assert "unknown method 'sideways'" in line
    assert not (tmp_path / "b").exists()


def test_a_bad_config_file_is_one_error_line(tmp_path, tiny_store):
    bad = tmp_path / "bad.yaml"
    bad.write_text("graph:\n  node_evry: 2\n")
    line = _one_error_line(runner.invoke(app, ["graph", str(tiny_store.root), "--config", str(bad)]))
    assert "node_evry" in line and "bad.yaml" in line
    bad.write_text("grahp: {}\n")
    line = _one_error_line(runner.invoke(app, ["align", str(tiny_store.root), "--config", str(bad)]))
    assert "unknown section" in line and "grahp" in line
    bad.write_text("graph: [1, 2\n")
    line = _one_error_line(runner.invoke(app, ["graph", str(tiny_store.root), "--config", str(bad)]))
    assert "invalid YAML at line" in line
    line = _one_error_line(runner.invoke(app, ["graph", str(tiny_store.root), "--config", str(tmp_path / "none.yaml")]))
    assert "config file not found" in line


def test_an_option_of_the_other_alignment_method_is_refused(tiny_store):
    line = _one_error_line(
        runner.invoke(app, ["align", str(tiny_store.root), "--method", "map-to-vehicle", "--every", "5"])
    )
    assert "--every" in line and "map-to-vehicle" in line
    line = _one_error_line(runner.invoke(app, ["align", str(tiny_store.root), "--tile", "40"]))
    assert "--tile" in line and "vehicle-to-map" in line
