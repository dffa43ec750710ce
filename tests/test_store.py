"""File formats and the dataset store: round trips, determinism, clear errors, atomicity."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import laspy
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import rasterio
import yaml
from affine import Affine

from geoalign.errors import GeoalignError
from geoalign.geometry import pose_from_xyz_rpy
from geoalign.io import (
    SCHEMA_VERSION,
    SPIN_POINT_DTYPE,
    DatasetMeta,
    DatasetStore,
    LidarInfo,
    Raster,
    RunInfo,
    SpinReader,
    SpinWriter,
    Split,
    StoreWriter,
    atomic_dir,
    atomic_write,
    atomic_write_text,
    check_writable,
    columns_to_poses,
    points_in_polygon,
    poses_to_columns,
    read_laz,
    read_ply,
    read_ply_xyz,
    read_raster,
    read_table,
    read_table_metadata,
    write_laz,
    write_raster,
    write_table,
)
from geoalign.sim.mesh import MeshBuilder, SceneMesh, SurfaceClass

CRS = "EPSG:32632"
ORIGIN = (691000.0, 5334000.0, 520.0)


def _files(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


# ---------------------------------------------------------------- atomic writes


def test_atomic_write_replaces_on_success_and_cleans_up_on_error(tmp_path):
    target = tmp_path / "sub" / "a.txt"
    atomic_write_text(target, "one")
    assert target.read_text() == "one"
    with pytest.raises(RuntimeError, match="^boom$"):
        with atomic_write(target) as tmp:
            assert tmp.parent == target.parent and ".partial-" in tmp.name
            tmp.write_text("two")
            raise RuntimeError("boom")
    assert target.read_text() == "one"
    assert _files(tmp_path / "sub") == ["a.txt"]


def test_atomic_dir_leaves_nothing_on_exception(tmp_path):
    final = tmp_path / "store"
    with pytest.raises(ValueError, match="^simulated failure$"):
        with atomic_dir(final) as tmp:
            (tmp / "x").mkdir()
            (tmp / "x" / "f.bin").write_bytes(b"123")
            raise ValueError("simulated failure")
    assert not final.exists()
    assert _files(tmp_path) == []


def test_atomic_dir_refuses_or_replaces_existing(tmp_path):
    final = tmp_path / "store"
    with atomic_dir(final) as tmp:
        (tmp / "a").write_text("old")
    assert (final / "a").read_text() == "old"
    with pytest.raises(GeoalignError, match="already exists"):
        with atomic_dir(final):
            pass
    with atomic_dir(final, overwrite=True) as tmp:
        (tmp / "b").write_text("new")
    assert _files(final) == ["b"]
    assert _files(tmp_path) == ["store", "store/b"]


def test_check_writable_reports_reason(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(GeoalignError, match=r"cannot write to .*file/out: .*not a directory"):
        check_writable(blocker / "out")
    check_writable(tmp_path / "new" / "deeper")  # missing folders under a writable one are fine


# ---------------------------------------------------------------- rasters


def _grid_raster(nodata=None) -> Raster:
    data = (np.arange(6)[:, None] * 10 + np.arange(5)[None, :]).astype(np.float32)[None]  # value = 10*row + col
    return Raster(data, Affine(2.0, 0.0, 100.0, 0.0, -2.0, 200.0), CRS, nodata, ("v",))


def test_raster_geometry_on_known_affine():
    r = _grid_raster()
    assert r.shape == (6, 5) and r.n_bands == 1
    assert r.resolution == (2.0, 2.0)
    assert r.bounds() == (100.0, 188.0, 110.0, 200.0)
    row, col = r.xy_to_rowcol(np.array([101.0, 110.0]), np.array([199.0, 188.0]))
    np.testing.assert_allclose(row, [0.0, 5.5])
    np.testing.assert_allclose(col, [0.0, 4.5])
    x, y = r.rowcol_to_xy(np.array([0.0, 5.5]), np.array([0.0, 4.5]))
    np.testing.assert_allclose(x, [101.0, 110.0])
    np.testing.assert_allclose(y, [199.0, 188.0])


def test_raster_sample_bilinear_nearest_and_outside():
    r = _grid_raster()
    x = np.array([101.0, 102.0, 103.0, 102.0, 109.5, 99.0, 111.0])
    y = np.array([199.0, 199.0, 197.0, 198.0, 188.5, 199.0, 199.0])
    got = r.sample(x, y)
    # centre (0,0)=0; half way to col 1 = 0.5; centre (1,1)=11; centre of 4 = 5.5; edge clamp = 54
    np.testing.assert_allclose(got[:5], [0.0, 0.5, 11.0, 5.5, 54.0])
    assert np.isnan(got[5]) and np.isnan(got[6])
    assert r.sample(np.array([102.9]), np.array([197.1]), order=0)[0] == 11.0
    assert r.sample(102.0, 199.0).shape == ()


def test_raster_sample_nan_and_integer_nodata():
    data = _grid_raster().data.copy()
    data[0, 1, 1] = np.nan
    r = Raster(data, _grid_raster().transform, CRS, float("nan"))
    got = r.sample(np.array([102.0, 104.0, 105.0]), np.array([198.0, 198.0, 199.0]))
    assert np.isnan(got[0]) and np.isnan(got[1])  # both touch the NaN pixel with weight > 0
    assert got[2] == 2.0  # centre of (0, 2): the NaN neighbour has zero weight
    ri = Raster(np.where(np.isnan(data), 255, data).astype(np.uint8), r.transform, CRS, 255)
    assert np.isnan(ri.sample(103.0, 197.0))
    assert ri.sample(101.0, 199.0) == 0.0


def test_raster_crop_transform_and_values():
    r = _grid_raster()
    c = r.crop(104.0, 190.0, 108.0, 196.0)
    assert c.shape == (3, 2)
    assert c.transform == Affine(2.0, 0.0, 104.0, 0.0, -2.0, 196.0)
    np.testing.assert_array_equal(c.data[0], r.data[0, 2:5, 2:4])
    x, y = np.array([105.0, 106.5]), np.array([195.0, 191.2])
    np.testing.assert_allclose(c.sample(x, y), r.sample(x, y))
    # a box that cuts pixels keeps them whole; a box off the raster is an error
    assert r.crop(104.5, 190.5, 107.5, 195.5).shape == (3, 2)
    with pytest.raises(GeoalignError, match="does not overlap"):
        r.crop(0.0, 0.0, 10.0, 10.0)


def test_raster_round_trip_nodata_and_deterministic_bytes(tmp_path):
    data = np.random.default_rng(0).normal(size=(2, 40, 30)).astype(np.float32)
    data[0, 3, 4] = -9999.0
    data[1, 5, 6] = -9999.0
    r = Raster(data, Affine(0.5, 0.0, 691000.0, 0.0, -0.5, 5334000.0), CRS, -9999.0, ("a", "b"))
    a, b = tmp_path / "a.tif", tmp_path / "b.tif"
    write_raster(a, r)
    write_raster(b, r)
    assert a.read_bytes() == b.read_bytes()
    assert _files(tmp_path) == ["a.tif", "b.tif"]  # no partial files, no .aux.xml
    with rasterio.open(a) as ds:
        assert ds.profile["tiled"] and ds.compression.name.lower() == "deflate"
        assert "TIFFTAG_DATETIME" not in ds.tags()
    back = read_raster(a)
    assert back.crs == CRS and back.band_names == ("a", "b") and back.transform == r.transform
    assert math.isnan(back.nodata)
    assert np.isnan(back.data[0, 3, 4]) and np.isnan(back.data[1, 5, 6])
    assert np.isnan(back.data).sum() == 2
    keep = data != -9999.0
    np.testing.assert_array_equal(back.data[keep], data[keep])
    rgb = Raster(np.arange(3 * 20 * 20, dtype=np.uint8).reshape(3, 20, 20), r.transform, CRS)
    write_raster(tmp_path / "rgb.tif", rgb)
    got = read_raster(tmp_path / "rgb.tif")
    assert got.data.dtype == np.uint8 and got.nodata is None
    np.testing.assert_array_equal(got.data, rgb.data)


def test_read_raster_errors(tmp_path):
    with pytest.raises(GeoalignError, match="raster not found"):
        read_raster(tmp_path / "nope.tif")
    (tmp_path / "bad.tif").write_bytes(b"this is not a tiff at all")
    with pytest.raises(GeoalignError, match="not a readable GeoTIFF"):
        read_raster(tmp_path / "bad.tif")
    prof = dict(driver="GTiff", width=4, height=4, count=1, dtype="float32", transform=Affine(1, 0, 5, 0, -1, 9))
    with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(tmp_path / "nocrs.tif", "w", **prof) as ds:
        ds.write(np.zeros((1, 4, 4), np.float32))
    with pytest.raises(GeoalignError, match="has no CRS"):
        read_raster(tmp_path / "nocrs.tif")


def test_read_real_ahn_dsm(real_data):
    r = read_raster(real_data / "ahn_dsm_0p5m.tif")
    assert r.crs == "EPSG:7415"
    assert r.data.shape == (1, 840, 963)  # 840 rows (H), 963 columns (W)
    assert r.shape == (840, 963)
    assert r.resolution == (0.5, 0.5)
    frac = np.isnan(r.data).mean()
    assert 0.01 < frac < 0.2
    assert 40.0 < np.nanmax(r.data) < 50.0
    x0, y0, x1, y1 = r.bounds()
    c = r.crop(x0 + 100, y0 + 100, x0 + 150, y0 + 120)
    assert c.shape == (40, 100)
    xs, ys = x0 + 100.25 + np.arange(5), np.full(5, y0 + 119.75)
    np.testing.assert_array_equal(c.sample(xs, ys), r.sample(xs, ys))


# ---------------------------------------------------------------- point clouds


def test_laz_round_trip_crs_and_deterministic_bytes(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 200, (500, 3)) + np.array(ORIGIN)
    cls = rng.integers(0, 20, 500)
    inten = rng.integers(0, 65535, 500)
    a, b = tmp_path / "a.laz", tmp_path / "b.laz"
    write_laz(a, xyz, CRS, classification=cls, intensity=inten)
    write_laz(b, xyz, CRS, classification=cls, intensity=inten)
    assert a.read_bytes() == b.read_bytes()
    back, crs, extra = read_laz(a)
    assert crs == CRS
    assert np.max(np.abs(back - xyz)) <= 0.0005 + 1e-9
    np.testing.assert_array_equal(extra["classification"], cls)
    np.testing.assert_array_equal(extra["intensity"], inten)
    with laspy.open(a) as f:
        assert f.header.version == laspy.header.Version(1, 4)
        assert f.header.point_format.id == 6 and f.header.are_points_compressed
        assert str(f.header.creation_date) == "2026-01-01"
    write_laz(tmp_path / "rd.laz", xyz - np.array(ORIGIN) + [80000.0, 450000.0, 0.0], "EPSG:7415")
    assert read_laz(tmp_path / "rd.laz")[1] == "EPSG:7415"


def test_laz_errors(tmp_path):
    with pytest.raises(GeoalignError, match="point cloud not found"):
        read_laz(tmp_path / "none.laz")
    (tmp_path / "bad.laz").write_bytes(b"LASF" + b"\0" * 50)
    with pytest.raises(GeoalignError, match="not a readable LAS/LAZ"):
        read_laz(tmp_path / "bad.laz")
    with pytest.raises(GeoalignError, match="non-finite"):
        write_laz(tmp_path / "x.laz", np.array([[0.0, np.nan, 0.0]]), CRS)
    assert not (tmp_path / "x.laz").exists()


def test_read_real_ply(real_data):
    xyz = read_ply_xyz(real_data / "small_gicp_source.ply")
    assert xyz.shape == (69792, 3) and xyz.dtype == np.float64
    assert np.isfinite(xyz).all() and np.ptp(xyz[:, 0]) > 10.0
    props = read_ply(real_data / "small_gicp_source.ply")
    assert list(props) == ["x", "y", "z", "scalar_intensity"]


def test_ply_synthetic_and_errors(tmp_path):
    rec = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("w", "<f8")])
    rec["x"], rec["y"], rec["z"], rec["w"] = [1, 2, 3], [4, 5, 6], [7, 8, 9], [0.5, 1.5, 2.5]
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    head += b"property float z\nproperty double w\nend_header\n"
    (tmp_path / "ok.ply").write_bytes(head + rec.tobytes())
    np.testing.assert_array_equal(read_ply_xyz(tmp_path / "ok.ply"), [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    np.testing.assert_array_equal(read_ply(tmp_path / "ok.ply")["w"], [0.5, 1.5, 2.5])
    (tmp_path / "short.ply").write_bytes(head + rec.tobytes()[:-3])
    with pytest.raises(GeoalignError, match="truncated"):
        read_ply_xyz(tmp_path / "short.ply")
    (tmp_path / "ascii.ply").write_bytes(head.replace(b"binary_little_endian", b"ascii"))
    with pytest.raises(GeoalignError, match="not supported"):
        read_ply_xyz(tmp_path / "ascii.ply")


# ---------------------------------------------------------------- tables


def test_table_round_trip_metadata_and_deterministic_bytes(tmp_path):
    cols = {"t": np.arange(5, dtype=np.float64), "k": np.arange(5, dtype=np.int64) * 3, "f": np.ones(5, np.float32)}
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    write_table(a, cols, {"unit": "m", "n": 5})
    write_table(b, cols, {"unit": "m", "n": 5})
    assert a.read_bytes() == b.read_bytes()
    back = read_table(a, ["t", "k"])
    assert list(back) == ["t", "k", "f"]
    for k in cols:
        assert back[k].dtype == cols[k].dtype
        np.testing.assert_array_equal(back[k], cols[k])
    assert read_table_metadata(a) == {"unit": "m", "n": 5}


def test_table_errors(tmp_path):
    with pytest.raises(GeoalignError, match="table not found"):
        read_table(tmp_path / "none.parquet")
    write_table(tmp_path / "a.parquet", {"t": np.zeros(3)})
    with pytest.raises(GeoalignError, match=r"missing column\(s\) x, y"):
        read_table(tmp_path / "a.parquet", ["t", "x", "y"])
    (tmp_path / "bad.parquet").write_bytes(b"PAR1 garbage garbage PAR1")
    with pytest.raises(GeoalignError, match="not a readable Parquet file"):
        read_table(tmp_path / "bad.parquet")
    with pytest.raises(GeoalignError, match="has 2 rows, expected 3"):
        write_table(tmp_path / "c.parquet", {"a": np.zeros(3), "b": np.zeros(2)})
    assert not (tmp_path / "c.parquet").exists()


def test_pose_columns_round_trip():
    rng = np.random.default_rng(2)
    T = pose_from_xyz_rpy(rng.normal(size=(20, 3)) * 100, rng.uniform(-3, 3, (20, 3)))
    t = np.linspace(0, 2, 20)
    cols = poses_to_columns(t, T)
    assert list(cols) == ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    assert np.all(cols["qw"] >= 0)
    t2, T2 = columns_to_poses(cols)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_allclose(T2, T, atol=1e-12)
    cols["qw"] = cols["qw"] * 1.5
    with pytest.raises(GeoalignError, match="not unit length"):
        columns_to_poses(cols)


# ---------------------------------------------------------------- spins


def _spin(rng, n):
    return (
        rng.normal(size=(n, 3)).astype(np.float32) * 20,
        rng.integers(0, 256, n).astype(np.uint8),
        rng.integers(0, 40, n).astype(np.uint8),
        np.sort(rng.uniform(0, 0.1, n)).astype(np.float32),
    )


def test_spins_round_trip_random_access(tmp_path):
    rng = np.random.default_rng(3)
    spins = [_spin(rng, n) for n in (100, 0, 57, 300)]
    times = [10.0, 10.1, 10.2, 10.3]
    with SpinWriter(tmp_path / "spins") as w:
        for t, s in zip(times, spins):
            w.append(t, *s)
        assert _files(tmp_path / "spins")[0].startswith("points.bin.partial-")
    assert _files(tmp_path / "spins") == ["index.parquet", "points.bin"]
    r = SpinReader(tmp_path / "spins")
    assert len(r) == 4
    np.testing.assert_array_equal(r.timestamps, times)
    for k in (3, 0, 2, 1, -1):
        sp = r[k]
        xyz, inten, ring, dt = spins[k]
        assert sp.t == times[k] and len(sp) == len(xyz)
        assert sp.xyz.dtype == np.float32 and sp.intensity.dtype == np.uint8
        # stored quantised: 1 cm for xyz (error <= 5 mm), 2 us for the per-point time
        np.testing.assert_allclose(sp.xyz, xyz, atol=0.00501)
        np.testing.assert_array_equal(sp.intensity, inten)
        np.testing.assert_array_equal(sp.ring, ring)
        np.testing.assert_allclose(sp.t_offset, dt, atol=1.01e-6)
    idx = read_table(tmp_path / "spins" / "index.parquet", ["spin", "t", "offset", "count"])
    np.testing.assert_array_equal(idx["offset"], [0, 100, 100, 157])
    assert r.index_at_time(10.14) == 1 and r.index_at_time(10.16) == 2 and r.index_at_time(99.0) == 3
    with pytest.raises(GeoalignError, match="no spin within"):
        r.index_at_time(11.0, tolerance=0.05)
    with pytest.raises(GeoalignError, match="out of range"):
        r[4]
    r.close()


def test_spin_writer_validation_and_abort(tmp_path):
    rng = np.random.default_rng(4)
    xyz, inten, ring, dt = _spin(rng, 10)
    with pytest.raises(GeoalignError, match="before the previous"):
        with SpinWriter(tmp_path / "s") as w:
            w.append(5.0, xyz, inten, ring, dt)
            w.append(4.0, xyz, inten, ring, dt)
    assert _files(tmp_path / "s") == []
    w = SpinWriter(tmp_path / "s")
    bad = xyz.copy()
    bad[2, 1] = np.nan
    with pytest.raises(GeoalignError, match="non-finite"):
        w.append(0.0, bad, inten, ring, dt)
    with pytest.raises(GeoalignError, match=r"intensity must have shape \(10,\)"):
        w.append(0.0, xyz, inten[:9], ring, dt)
    with pytest.raises(GeoalignError, match="t_offset"):
        w.append(0.0, xyz, inten, ring, dt[:3])
    w.abort()
    assert _files(tmp_path / "s") == []


def test_spin_reader_detects_truncated_points(tmp_path):
    rng = np.random.default_rng(5)
    with SpinWriter(tmp_path / "s") as w:
        w.append(0.0, *_spin(rng, 50))
        w.append(0.1, *_spin(rng, 50))
    pts = tmp_path / "s" / "points.bin"
    pts.write_bytes(pts.read_bytes()[: 60 * SPIN_POINT_DTYPE.itemsize])
    with pytest.raises(GeoalignError, match="truncated"):
        SpinReader(tmp_path / "s")


# ---------------------------------------------------------------- dataset.yaml


def _meta(runs=("r0", "r1"), aerial=("dsm", "rgb", "dsm_points")) -> DatasetMeta:
    T = pose_from_xyz_rpy([[1.2, 0.0, 1.9]], [[0.01, -0.02, 0.03]])[0]
    lidar = LidarInfo("Pandar40P-like", 3, (-25.0, 0.0, 15.0), 10.0, 0.2, 200.0, 0.02, 0.3)
    return DatasetMeta(
        name="unit",
        crs=CRS,
        origin=ORIGIN,
        T_vehicle_lidar=T,
        lidar=lidar,
        runs=tuple(RunInfo(r, 0.0, 0.9, 2, 9.0) for r in runs),
        aerial=aerial,
        split=Split(((0.0, 0.0), (20.0, 0.0), (20.0, 10.0), (0.0, 10.0)), 5.0),
        provenance={
            "generator": "test",
            "version": "0.1.0",
            "preset": "tiny",
            "seed": np.int64(7),
            "config": {"a": (1, 2)},
        },
    )


def test_meta_yaml_round_trip():
    m = _meta()
    text = m.to_yaml()
    back = DatasetMeta.from_yaml(text)
    assert back == m
    assert back.T_vehicle_lidar.tobytes() == m.T_vehicle_lidar.tobytes()  # floats survive exactly
    assert back.runs[1] == RunInfo("r1", 0.0, 0.9, 2, 9.0)
    assert back.provenance["seed"] == 7 and back.provenance["config"] == {"a": [1, 2]}
    assert back != dataclasses.replace(m, name="other")
    assert list(yaml.safe_load(text))[:3] == ["schema_version", "name", "crs"]


def _yaml_with(**changes) -> str:
    d = _meta().to_dict()
    for k, v in changes.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    return yaml.safe_dump(d, sort_keys=False)


def test_meta_validation_messages():
    with pytest.raises(GeoalignError, match="missing key 'crs'") as e:
        DatasetMeta.from_yaml(_yaml_with(crs=None))
    assert str(e.value) == "dataset.yaml: missing key 'crs'"
    with pytest.raises(GeoalignError, match="schema version 0 is not supported") as e:
        DatasetMeta.from_yaml(_yaml_with(schema_version=0))
    assert str(e.value) == f"schema version 0 is not supported (this geoalign reads version {SCHEMA_VERSION})"
    with pytest.raises(GeoalignError, match="invalid crs 'EPSG:999999'"):
        DatasetMeta.from_yaml(_yaml_with(crs="EPSG:999999"))
    with pytest.raises(GeoalignError, match="not a projected CRS"):
        DatasetMeta.from_yaml(_yaml_with(crs="EPSG:4326"))
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    with pytest.raises(GeoalignError, match="T_vehicle_lidar is not a rigid 4x4 transform"):
        DatasetMeta.from_yaml(_yaml_with(T_vehicle_lidar=sheared.tolist()))
    with pytest.raises(GeoalignError, match="T_vehicle_lidar is not a rigid 4x4"):
        DatasetMeta.from_yaml(_yaml_with(T_vehicle_lidar=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(GeoalignError, match="unknown key 'bogus'") as e:  # several problems, one error
        DatasetMeta.from_yaml(_yaml_with(crs=None, origin=[1, 2], bogus=1))
    assert str(e.value).splitlines() == [
        "dataset.yaml: unknown key 'bogus'",
        "dataset.yaml: missing key 'crs'",
        "dataset.yaml: origin must be [E, N, H] (3 finite numbers), got [1, 2]",
    ]


# ---------------------------------------------------------------- the store


def _tiny_mesh() -> SceneMesh:
    b = MeshBuilder()
    b.box((0.0, 0.0), (4.0, 2.0), 0.3, 0.0, 3.0, SurfaceClass.WALL, SurfaceClass.ROOF, 1, (90, 90, 90), 0.5)
    return b.build()


def _write_store(root: Path, runs=("r0", "r1")) -> dict:
    """A complete little store; returns what was written for comparison."""
    rng = np.random.default_rng(6)
    meta = _meta(runs)
    tf = Affine(0.5, 0.0, ORIGIN[0] - 10.0, 0.0, -0.5, ORIGIN[1] + 10.0)
    dsm = rng.normal(ORIGIN[2], 1.0, (1, 40, 40)).astype(np.float32)
    dsm[0, :3, :3] = np.nan
    rgb = rng.integers(0, 256, (3, 40, 40)).astype(np.uint8)
    pts = rng.uniform(-10, 10, (300, 3)) + np.array(ORIGIN)
    written = {"meta": meta, "dsm": dsm, "rgb": rgb, "pts": pts, "runs": {}}
    with atomic_dir(root) as tmp:
        w = StoreWriter(tmp)
        w.write_meta(meta)
        w.write_dsm(Raster(dsm, tf, CRS, float("nan")))
        w.write_rgb(Raster(rgb, tf, CRS))
        w.write_dsm_points(pts, CRS)
        for run in runs:
            t = np.arange(10) * 0.1
            enh = rng.normal(size=(10, 3)) + np.array(ORIGIN)
            sigma = rng.uniform(0.02, 0.5, (10, 3))
            T = pose_from_xyz_rpy(rng.normal(size=(10, 3)), rng.normal(size=(10, 3)) * 0.1)
            w.write_gnss(run, t, enh[:, 0], enh[:, 1], enh[:, 2], sigma)
            w.write_odometry(run, t, T)
            w.write_truth_poses(run, t, T[::-1].copy())
            spins = [_spin(rng, 20), _spin(rng, 30)]
            with w.spin_writer(run) as sw:
                for k, s in enumerate(spins):
                    sw.append(0.1 + 0.5 * k, *s)
            written["runs"][run] = (t, enh, sigma, T, spins)
        field = rng.normal(size=(3, 5, 5)).astype(np.float32)
        w.write_truth_raster(
            "misregistration_dsm",
            Raster(field, Affine(8, 0, ORIGIN[0], 0, -8, ORIGIN[1]), CRS, None, ("dx", "dy", "dz")),
        )
        w.write_truth_table("objects", {"id": np.arange(3), "moved": np.array([True, False, True])})
        _tiny_mesh().save_npz(w.truth_file("scene_drive.npz"))
        written["field"] = field
    return written


def test_store_round_trip(tmp_path):
    root = tmp_path / "ds"
    want = _write_store(root)
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    store = DatasetStore.open(root)
    assert store.meta == want["meta"] and store.root == root
    assert store.run_names == ["r0", "r1"]
    dsm = store.read_dsm()
    assert dsm.data.dtype == np.float32 and dsm.band_names == ("height",) and math.isnan(dsm.nodata)
    np.testing.assert_array_equal(dsm.data, want["dsm"])
    np.testing.assert_array_equal(store.read_rgb().data, want["rgb"])
    assert store.read_rgb().band_names == ("red", "green", "blue")
    np.testing.assert_allclose(store.read_dsm_points_local(), want["pts"] - np.array(ORIGIN), atol=5e-4 + 1e-9)
    for run, (t, enh, sigma, T, spins) in want["runs"].items():
        g = store.read_gnss(run)
        np.testing.assert_array_equal(g.t, t)
        np.testing.assert_allclose(g.xyz_local, enh - np.array(ORIGIN), atol=1e-9)
        np.testing.assert_array_equal(g.sigma, sigma)
        o = store.read_odometry(run)
        np.testing.assert_allclose(o.T_odom_vehicle, T, atol=1e-12)
        tt, Tw = store.read_truth_poses(run)
        np.testing.assert_allclose(Tw, T[::-1], atol=1e-12)
        reader = store.spins(run)
        assert len(reader) == 2
        np.testing.assert_allclose(reader[1].xyz, spins[1][0], atol=0.00501)  # 1 cm quantisation
        np.testing.assert_array_equal(reader.timestamps, [0.1, 0.6])
    f = read_raster(store.truth_path("misregistration_dsm.tif"))
    np.testing.assert_array_equal(f.data, want["field"])
    assert f.band_names == ("dx", "dy", "dz")
    np.testing.assert_array_equal(read_table(store.truth_path("objects.parquet"))["moved"], [True, False, True])
    mesh = SceneMesh.load_npz(store.truth_path("scene_drive.npz"))
    np.testing.assert_array_equal(mesh.triangles, _tiny_mesh().triangles)
    assert store.stage_dir("graphs", "gnss_odom") == root / "graphs" / "gnss_odom"
    with pytest.raises(GeoalignError, match="unknown stage kind"):
        store.stage_dir("junk", "x")
    with pytest.raises(GeoalignError, match="unknown run 'r9'; this store has: r0, r1"):
        store.read_gnss("r9")


def test_write_meta_lists_written_aerial_products_and_accepts_dicts(tmp_path):
    m = _meta(aerial=("dsm",))
    lidar = dataclasses.asdict(m.lidar)
    m = dataclasses.replace(m, lidar=lidar, split={"eval_region": [[0, 0], [1, 0], [0, 1]], "buffer_m": 2})
    assert isinstance(m.lidar, LidarInfo) and m.lidar.elevations_deg == (-25.0, 0.0, 15.0)
    assert m.split == Split(((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)), 2.0)
    w = StoreWriter(tmp_path)
    tf = Affine(1, 0, ORIGIN[0], 0, -1, ORIGIN[1])
    w.write_rgb(Raster(np.zeros((3, 4, 4), np.uint8), tf, CRS))
    w.write_meta(m)
    assert yaml.safe_load((tmp_path / "dataset.yaml").read_text())["aerial"] == ["dsm", "rgb"]
    bad = dataclasses.replace(m, crs="EPSG:4326")
    with pytest.raises(GeoalignError, match="not a projected CRS"):
        w.write_meta(bad)


def test_store_writes_are_deterministic(tmp_path):
    _write_store(tmp_path / "a")
    _write_store(tmp_path / "b")
    files = _files(tmp_path / "a")
    assert files == _files(tmp_path / "b")
    for rel in files:
        pa_, pb = tmp_path / "a" / rel, tmp_path / "b" / rel
        if pa_.is_file() and not rel.endswith(".npz"):  # npz zip entries carry timestamps
            assert pa_.read_bytes() == pb.read_bytes(), rel


def test_store_with_real_ahn_dsm(tmp_path, real_data):
    real = read_raster(real_data / "ahn_dsm_0p5m.tif")
    x0, y0, _, _ = real.bounds()
    meta = dataclasses.replace(_meta(runs=(), aerial=("dsm",)), crs="EPSG:7415", origin=(x0, y0, 0.0))
    with atomic_dir(tmp_path / "real") as tmp:
        w = StoreWriter(tmp)
        w.write_dsm(real)
        w.write_meta(meta)
    store = DatasetStore.open(tmp_path / "real")
    dsm = store.read_dsm()
    assert dsm.crs == "EPSG:7415" and dsm.band_names == ("height",)
    np.testing.assert_array_equal(dsm.data, real.data)


def test_in_eval_region():
    poly = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 10.0], [0.0, 10.0]])
    xy = np.array([[5.0, 5.0], [25.0, 5.0], [-1.0, 5.0], [19.9, 9.9], [23.0, 5.0]])
    np.testing.assert_array_equal(points_in_polygon(xy, poly), [True, False, False, True, False])
    np.testing.assert_array_equal(points_in_polygon(xy, poly, margin=3.0), [True, False, True, True, True])
    concave = np.array([[0, 0], [10, 0], [10, 10], [5, 2], [0, 10]], dtype=float)
    np.testing.assert_array_equal(points_in_polygon(np.array([[5.0, 5.0], [2.0, 3.0]]), concave), [False, True])


def test_store_eval_region_and_no_truth(tmp_path):
    _write_store(tmp_path / "ds")
    store = DatasetStore.open(tmp_path / "ds")
    xy = np.array([[5.0, 5.0], [22.0, 5.0], [40.0, 5.0]])
    np.testing.assert_array_equal(store.in_eval_region(xy), [True, False, False])
    np.testing.assert_array_equal(store.in_train_region(xy), [False, False, True])  # 22 m is in the 5 m buffer
    import shutil

    shutil.rmtree(tmp_path / "ds" / "truth")
    store = DatasetStore.open(tmp_path / "ds")  # the pipeline never needs truth
    with pytest.raises(GeoalignError, match="no truth in this store"):
        store.read_truth_poses("r0")


def test_open_missing_store_or_yaml(tmp_path):
    with pytest.raises(GeoalignError, match="dataset store not found"):
        DatasetStore.open(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(GeoalignError, match=r"not a dataset store \(missing dataset.yaml\)"):
        DatasetStore.open(tmp_path / "empty")


def test_open_wrong_schema_version(tmp_path):
    _write_store(tmp_path / "ds")
    yml = tmp_path / "ds" / "dataset.yaml"
    d = yaml.safe_load(yml.read_text())
    d["schema_version"] = 0
    yml.write_text(yaml.safe_dump(d))
    with pytest.raises(GeoalignError, match=r"schema version 0 is not supported \(this geoalign reads version 1\)"):
        DatasetStore.open(tmp_path / "ds")


def test_open_lists_every_missing_file(tmp_path):
    _write_store(tmp_path / "ds")
    (tmp_path / "ds" / "runs" / "r1" / "odometry.parquet").unlink()
    (tmp_path / "ds" / "runs" / "r0" / "spins" / "points.bin").unlink()
    (tmp_path / "ds" / "aerial" / "rgb.tif").unlink()
    with pytest.raises(GeoalignError, match="^invalid dataset store .*missing") as e:
        DatasetStore.open(tmp_path / "ds")
    head, _, rest = str(e.value).partition(": ")
    assert head == f"invalid dataset store {tmp_path / 'ds'}" and "\n" not in str(e.value)
    assert sorted(rest.split("; ")) == [
        "missing aerial/rgb.tif",
        "missing runs/r0/spins/points.bin",
        "missing runs/r1/odometry.parquet",
    ]


def test_open_rgb_optional_when_not_listed(tmp_path):
    _write_store(tmp_path / "ds")
    yml = tmp_path / "ds" / "dataset.yaml"
    d = yaml.safe_load(yml.read_text())
    d["aerial"] = ["dsm"]
    yml.write_text(yaml.safe_dump(d))
    (tmp_path / "ds" / "aerial" / "rgb.tif").unlink()
    store = DatasetStore.open(tmp_path / "ds")
    with pytest.raises(GeoalignError, match="no orthophoto"):
        store.read_rgb()


def test_open_corrupt_parquet_and_truncated_spins(tmp_path):
    _write_store(tmp_path / "ds")
    (tmp_path / "ds" / "runs" / "r0" / "gnss.parquet").write_bytes(b"PAR1 definitely not parquet PAR1")
    pts = tmp_path / "ds" / "runs" / "r1" / "spins" / "points.bin"
    pts.write_bytes(pts.read_bytes()[:-18])
    with pytest.raises(GeoalignError, match="not a readable Parquet file") as e:
        DatasetStore.open(tmp_path / "ds")
    msg = str(e.value)
    assert "runs/r0/gnss.parquet: not a readable Parquet file" in msg
    assert "runs/r1/spins:" in msg and "truncated" in msg


def test_open_wrong_columns_and_dsm_crs(tmp_path):
    _write_store(tmp_path / "ds")
    write_table(tmp_path / "ds" / "runs" / "r0" / "gnss.parquet", {"t": np.zeros(2), "easting": np.zeros(2)})
    r = read_raster(tmp_path / "ds" / "aerial" / "dsm.tif")
    write_raster(tmp_path / "ds" / "aerial" / "dsm.tif", dataclasses.replace(r, crs="EPSG:32633"))
    with pytest.raises(GeoalignError, match=r"missing column\(s\) northing") as e:
        DatasetStore.open(tmp_path / "ds")
    msg = str(e.value)
    assert "runs/r0/gnss.parquet: missing column(s) northing, height, sigma_e, sigma_n, sigma_u" in msg
    assert "aerial/dsm.tif: CRS EPSG:32633 differs from dataset.yaml's EPSG:32632" in msg


def test_gnss_nan_rows_rejected(tmp_path):
    _write_store(tmp_path / "ds")
    path = tmp_path / "ds" / "runs" / "r1" / "gnss.parquet"
    cols = read_table(path)
    cols["northing"][[2, 5]] = np.nan
    pq.write_table(pa.table(cols), path)  # bypass the writer, which refuses NaN
    # refused on open (what the graph would refuse, `geoalign info` says first), and on read
    with pytest.raises(GeoalignError, match=r"invalid dataset store .*run r1: gnss.parquet has 2 row\(s\) with NaN"):
        DatasetStore.open(tmp_path / "ds")
    store = DatasetStore(tmp_path / "ds", DatasetMeta.from_yaml((tmp_path / "ds" / "dataset.yaml").read_text()))
    with pytest.raises(GeoalignError, match=r"run r1: gnss.parquet has 2 row\(s\) with NaN"):
        store.read_gnss("r1")
    store.read_gnss("r0")
    with pytest.raises(GeoalignError, match="finite with positive sigma"):
        StoreWriter(tmp_path / "w").write_gnss("r0", [0.0], [np.nan], [0.0], [0.0], np.ones((1, 3)))
    assert not (tmp_path / "w" / "runs").exists()


def test_covariance_columns_round_trip(tmp_path):
    from geoalign.io.tables import columns_to_covariances, covariances_to_columns

    rng = np.random.default_rng(7)
    A = rng.normal(size=(5, 6, 6))
    cov = A @ np.swapaxes(A, 1, 2)
    write_table(tmp_path / "c.parquet", covariances_to_columns(cov))
    cols = read_table(tmp_path / "c.parquet")
    assert len(cols) == 21  # the upper triangle only
    np.testing.assert_array_equal(columns_to_covariances(cols), cov)
