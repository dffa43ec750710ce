"""The store refuses aerial products that open but are silently wrong, and holds drives before
it holds aerial data: every case one clear error naming the file and the cause."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from geoalign.cli import app
from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster, read_raster, write_raster
from geoalign.io.store import DatasetStore

runner = CliRunner(env={"COLUMNS": "240"})  # wide: rich does not wrap the lines checked here


@pytest.fixture()
def store(tiny_store, tmp_path, copy_store) -> DatasetStore:
    return copy_store(tiny_store, tmp_path / "copy")


def replace_dsm(store: DatasetStore, data: np.ndarray, *, nodata: float | None, crs: str | None = None) -> None:
    dsm = read_raster(store.root / "aerial" / "dsm.tif")
    path = store.root / "aerial" / "dsm.tif"
    path.unlink()
    write_raster(path, Raster(data, dsm.transform, crs or dsm.crs, nodata, ("height",)))


def refusal(store: DatasetStore) -> str:
    with pytest.raises(GeoalignError, match="invalid dataset store") as e:
        DatasetStore.open(store.root)
    return str(e.value)


def test_a_numeric_nodata_is_refused(store) -> None:
    dsm = read_raster(store.root / "aerial" / "dsm.tif").data.copy()
    dsm[np.isnan(dsm)] = -9999.0
    replace_dsm(store, dsm, nodata=-9999.0)
    assert "aerial/dsm.tif: nodata is -9999, need NaN" in refusal(store)


def test_untagged_nodata_heights_are_refused(store) -> None:
    dsm = read_raster(store.root / "aerial" / "dsm.tif").data.copy()
    dsm[:, :40, :] = -32768.0  # a stripe of "no data" that nobody tagged
    replace_dsm(store, dsm, nodata=float("nan"))
    assert "heights of -32768 m look like an untagged nodata value" in refusal(store)


def test_integer_heights_and_feet_are_refused(store) -> None:
    dsm = read_raster(store.root / "aerial" / "dsm.tif").data
    replace_dsm(store, np.nan_to_num(dsm, nan=0).astype(np.int16), nodata=None)
    assert "heights are int16, need float32 with NaN nodata" in refusal(store)


def test_heights_in_feet_under_a_compound_crs_are_refused(store) -> None:
    # UTM 32N horizontally, heights in US survey feet (NAVD88 height (ftUS), EPSG:6360)
    dsm = read_raster(store.root / "aerial" / "dsm.tif").data
    replace_dsm(store, dsm, nodata=float("nan"), crs="EPSG:32632+6360")
    text = yaml.safe_load((store.root / "dataset.yaml").read_text())
    text["crs"] = "EPSG:32632+6360"
    text["aerial"] = ["dsm"]  # the other products keep their 2-D CRS: only the DSM is judged here
    (store.root / "dataset.yaml").write_text(yaml.safe_dump(text))
    assert "aerial/dsm.tif: heights are in US survey foot" in refusal(store)


def test_a_truncated_geotiff_and_a_corrupt_laz_are_refused(store) -> None:
    path = store.root / "aerial" / "dsm.tif"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    laz = store.root / "aerial" / "dsm.laz"
    laz.write_bytes(laz.read_bytes()[:2000])
    message = refusal(store)
    assert "aerial/dsm.tif:" in message and "aerial/dsm.laz: not a readable LAS/LAZ file" in message


def test_a_store_of_drives_without_aerial_data_opens_and_says_what_it_lacks(store) -> None:
    text = yaml.safe_load((store.root / "dataset.yaml").read_text())
    text["aerial"] = []
    text.pop("split")
    (store.root / "dataset.yaml").write_text(yaml.safe_dump(text))
    shutil.rmtree(store.root / "aerial")
    opened = DatasetStore.open(store.root)
    assert not opened.has_aerial
    with pytest.raises(GeoalignError, match="has none yet: add one with `geoalign import aerial"):
        opened.read_dsm()
    result = runner.invoke(app, ["info", str(store.root)])
    assert result.exit_code == 0, result.output
    assert "none yet" in result.output and "no held-out region" in result.output
    result = runner.invoke(app, ["align", str(store.root), "--method", "map-to-vehicle"])
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert "needs an aerial DSM" in lines[0] or "geoalign graph" in lines[0]


def test_info_reports_a_dsm_that_does_not_cover_the_drives(store) -> None:
    dsm = read_raster(store.root / "aerial" / "dsm.tif")
    cut = dsm.data.copy()
    cut[:, :, : cut.shape[2] // 2] = np.nan  # the western half of the map is missing
    replace_dsm(store, cut, nodata=float("nan"))
    result = runner.invoke(app, ["info", str(store.root)])
    assert result.exit_code == 0, result.output
    assert "the DSM covers only" in result.output


def test_meta_without_a_sensor_rig_is_only_valid_without_runs(tiny_store) -> None:
    from geoalign.io.meta import DatasetMeta

    meta = dataclasses.replace(tiny_store.meta, lidar=None)
    with pytest.raises(GeoalignError, match="missing key 'lidar'"):
        DatasetMeta.from_yaml(meta.to_yaml())
    empty = dataclasses.replace(meta, runs=(), aerial=())
    assert DatasetMeta.from_yaml(empty.to_yaml()).lidar is None


def test_run_names_may_not_carry_the_marks_of_temporary_files(tiny_store) -> None:
    from geoalign.io.meta import DatasetMeta, check_run_name

    with pytest.raises(GeoalignError, match="'.partial-' and '.old-' are reserved"):
        check_run_name("run.old-town")
    runs = tuple(dataclasses.replace(r, name="drive.partial-1") for r in tiny_store.meta.runs[:1])
    with pytest.raises(GeoalignError, match="the marks of temporary files"):
        DatasetMeta.from_yaml(dataclasses.replace(tiny_store.meta, runs=runs).to_yaml())


def test_a_store_with_runs_needs_its_extrinsic(tiny_store) -> None:
    from geoalign.io.meta import DatasetMeta

    text = yaml.safe_load(tiny_store.meta.to_yaml())
    text.pop("T_vehicle_lidar")
    with pytest.raises(GeoalignError, match="missing key 'T_vehicle_lidar'"):
        DatasetMeta.from_yaml(yaml.safe_dump(text))


def test_a_failed_first_import_leaves_the_folder_free_for_the_next(real_data, tmp_path, monkeypatch) -> None:
    import geoalign.ingest.drive_store as drive_store
    from geoalign.ingest.kitti import read_kitti

    folder = tmp_path / "mine"
    folder.mkdir()  # the user made it, empty
    log = read_kitti(real_data / "kitti_raw_2011_09_26_drive_0009" / "2011_09_26")

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(drive_store, "_write_spins", broken)
    with pytest.raises(OSError, match="No space left"):
        drive_store.write_drive(folder, log, run="d9")
    monkeypatch.undo()
    done = drive_store.write_drive(folder, log, run="d9")
    assert done.created_store and DatasetStore.open(folder).run_names == ["d9"]
