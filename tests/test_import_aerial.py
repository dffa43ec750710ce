"""``import_aerial`` on the real aerial files (../shared/data/real/aerial) and on small rasters made
here. Every expected value is computed in the test from the raw file with laspy / rasterio and
pyproj and a known unit factor, not with the importer's code."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest
import rasterio
from affine import Affine

from geoalign.errors import GeoalignError
from geoalign.ingest.aerial import import_aerial
from geoalign.io.store import DatasetStore

US_FT = 1200.0 / 3937.0


def _raw(path: Path) -> tuple[np.ndarray, np.ndarray]:
    las = laspy.read(path)
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    return xyz, np.asarray(las.classification)


def _opened(root: Path, crs: str, products: tuple[str, ...]) -> DatasetStore:
    """The store opens, lists ``products`` and its DSM is in ``crs``."""
    store = DatasetStore.open(root)
    assert store.meta.aerial == products
    assert pyproj.CRS.from_user_input(store.meta.crs) == pyproj.CRS.from_user_input(crs)
    dsm = store.read_dsm()
    assert pyproj.CRS.from_user_input(dsm.crs).equals(crs)
    assert dsm.transform.e < 0 and dsm.transform.b == 0 and dsm.transform.d == 0  # north-up
    assert not list(root.glob(".aerial-import-*")) and not list(root.glob("aerial.old-*"))
    return store


def _store_points(root: Path) -> tuple[np.ndarray, np.ndarray]:
    return _raw(root / "aerial" / "dsm.laz")


def _check_points_and_dsm(root: Path, expected: np.ndarray, crs: str) -> None:
    """dsm.laz holds ``expected`` (store CRS, metres) to a cm; DSM cells hold the highest of them."""
    got, _ = _store_points(root)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=0.01)
    dsm = DatasetStore.open(root).read_dsm()
    xmin, ymin, xmax, ymax = dsm.bounds()
    assert xmin <= expected[:, 0].min() and expected[:, 0].max() <= xmax
    assert ymin <= expected[:, 1].min() and expected[:, 1].max() <= ymax
    res = dsm.resolution[0]
    assert expected[:, 0].min() - xmin < res and ymax - expected[:, 1].max() <= res
    rng = np.random.default_rng(0)
    for i in rng.choice(len(expected), 15, replace=False):
        col = int(np.floor((expected[i, 0] - xmin) / res))
        row = int(np.floor((ymax - expected[i, 1]) / res))
        x0, y1 = xmin + col * res, ymax - row * res
        inside = (
            (expected[:, 0] >= x0) & (expected[:, 0] < x0 + res) & (expected[:, 1] > y1 - res) & (expected[:, 1] <= y1)
        )
        if inside.any():  # a point exactly on a cell edge belongs to the neighbour; skip it
            assert abs(float(dsm.data[0, row, col]) - expected[inside, 2].max()) < 0.01


def test_autzen_bmx_compound_crs_with_us_feet_heights(real_data, tmp_path):
    """EPSG:2991+6360: x, y in metres already, z in US survey feet -> metres."""
    assert pyproj.CRS("EPSG:2991").axis_info[0].unit_name == "metre"  # a valid store CRS
    src = real_data / "aerial/pdal/autzen-bmx-2010.las"
    raw, _ = _raw(src)
    done = import_aerial(tmp_path / "s", crs="EPSG:2991", dsm=[str(src)])
    assert done.created_store and done.points_kept == 829 and done.points_dropped == 0
    expected = np.column_stack([raw[:, :2], raw[:, 2] * US_FT])
    _check_points_and_dsm(tmp_path / "s", expected, "EPSG:2991")
    store = _opened(tmp_path / "s", "EPSG:2991", ("dsm", "dsm_points"))
    assert 125 < store.meta.origin[2] < 135  # 422..434 ftUS, Eugene's Autzen stadium
    assert store.meta.lidar is None and store.meta.runs == ()


def test_autzen_dd_geographic_degrees(real_data, tmp_path):
    """EPSG:4326 (x = lon, y = lat) into UTM 10N; z has no vertical CRS -> metres, with a note."""
    src = real_data / "aerial/pdal/autzen-dd.las"
    raw, _ = _raw(src)
    done = import_aerial(tmp_path / "s", crs="EPSG:32610", dsm=[str(src)], resolution=10.0)
    e, n = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32610", always_xy=True).transform(raw[:, 0], raw[:, 1])
    _check_points_and_dsm(tmp_path / "s", np.column_stack([e, n, raw[:, 2]]), "EPSG:32610")
    assert any("autzen-dd.las" in s and "metres" in s and "geographic" in s for s in done.notes)
    _opened(tmp_path / "s", "EPSG:32610", ("dsm", "dsm_points"))


def test_new_mexico_us_feet_xyz(real_data, tmp_path):
    """EPSG:2903 (ftUS x, y and z) into UTM 13N: a 200 ft tile becomes about 61 m, z in metres."""
    src = real_data / "aerial/pdal/4_6_crop.las"
    raw, _ = _raw(src)
    done = import_aerial(tmp_path / "s", crs="EPSG:32613", dsm=[str(src)])
    e, n = pyproj.Transformer.from_crs("EPSG:2903", "EPSG:32613", always_xy=True).transform(raw[:, 0], raw[:, 1])
    _check_points_and_dsm(tmp_path / "s", np.column_stack([e, n, raw[:, 2] * US_FT]), "EPSG:32613")
    got, _ = _store_points(tmp_path / "s")
    ratio = np.hypot(*(got[-1, :2] - got[0, :2])) / (np.hypot(*(raw[-1, :2] - raw[0, :2])) * US_FT)
    assert abs(ratio - 1) < 1e-3  # metres (up to the two projections' scale factors), not feet
    assert 60 < done.extent[2] - done.extent[0] < 64  # a 200 ft tile, turned by the grid convergence
    assert any("4_6_crop.las" in s and "US survey feet" in s for s in done.notes)
    _opened(tmp_path / "s", "EPSG:32613", ("dsm", "dsm_points"))


def test_both_wkt_and_geotiff_records_and_noise_dropped(real_data, tmp_path):
    """EPSG:6880 Nebraska ftUS (its WKT; the GeoTIFF keys say 32104) with class 7 dropped."""
    src = real_data / "aerial/laspy/file_with_both_wkt_and_geotiff_vlrs.las"
    raw, cls = _raw(src)
    done = import_aerial(tmp_path / "s", crs="EPSG:32614", dsm=[str(src)])
    keep = cls != 7
    e, n = pyproj.Transformer.from_crs("EPSG:6880", "EPSG:32614", always_xy=True).transform(raw[keep, 0], raw[keep, 1])
    _check_points_and_dsm(tmp_path / "s", np.column_stack([e, n, raw[keep, 2] * US_FT]), "EPSG:32614")
    _, got_cls = _store_points(tmp_path / "s")
    assert 7 not in got_cls and set(np.unique(got_cls)) == {2, 3, 4, 5, 6}
    assert done.points_dropped == int((~keep).sum()) == 25
    _opened(tmp_path / "s", "EPSG:32614", ("dsm", "dsm_points"))


def test_laz_without_crs_needs_source_crs(real_data, tmp_path):
    """AHN4 LAZ without a CRS record: refused naming the file, accepted with --source-crs."""
    src = real_data / "aerial/ahn4_amsterdam/ahn_2496_9727.laz"
    with pytest.raises(GeoalignError, match=r"ahn_2496_9727\.laz.*has no CRS record; pass --source-crs"):
        import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(src)])
    assert not (tmp_path / "s").exists()
    import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(src)], source_crs="EPSG:28992")
    raw, _ = _raw(src)
    _check_points_and_dsm(tmp_path / "s", raw, "EPSG:28992")
    _opened(tmp_path / "s", "EPSG:28992", ("dsm", "dsm_points"))


def test_south_up_raster_becomes_north_up(real_data, tmp_path):
    """AHN raster with a positive y pixel size and nodata 0: same heights at the same map points."""
    src = real_data / "aerial/ahn4_amsterdam/raster_2496_9727.tif"
    done = import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(src)])
    dsm = _opened(tmp_path / "s", "EPSG:28992", ("dsm",)).read_dsm()
    with rasterio.open(src) as ds:
        assert ds.transform.e > 0 and ds.nodata == 0.0
        band = ds.read(1)
        assert done.extent == pytest.approx((ds.bounds.left, ds.bounds.top, ds.bounds.right, ds.bounds.bottom))
        rows, cols = np.nonzero(band)
        pick = np.linspace(0, len(rows) - 1, 12).astype(int)
        xs, ys = ds.xy(rows[pick], cols[pick])
        expected = np.array([v[0] for v in ds.sample(zip(xs, ys), indexes=1)])
        zr, zc = np.nonzero(band == 0)
        x0, y0 = ds.xy(zr[:5], zc[:5])
    np.testing.assert_allclose(dsm.sample(np.array(xs), np.array(ys), order=0), expected, atol=1e-4)
    assert np.isnan(dsm.sample(np.array(x0), np.array(y0), order=0)).all()
    assert np.nanmin(dsm.data) > 0  # no nodata 0 left as a height
    assert done.valid_fraction == pytest.approx(np.count_nonzero(band) / band.size)


def test_compound_rd_nap_dsm(real_data, tmp_path):
    """EPSG:7415 (RD New + NAP metres) with NaN nodata into EPSG:28992: unchanged heights."""
    src = real_data / "ahn_dsm_0p5m.tif"
    import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(src)])
    dsm = _opened(tmp_path / "s", "EPSG:28992", ("dsm",)).read_dsm()
    with rasterio.open(src) as ds:
        assert pyproj.CRS.from_wkt(ds.crs.to_wkt()).is_compound
        band, transform = ds.read(1), ds.transform
    assert dsm.transform.almost_equals(transform) and dsm.shape == band.shape
    np.testing.assert_array_equal(np.isnan(dsm.data[0]), np.isnan(band))
    np.testing.assert_allclose(dsm.data[0], band, atol=1e-4)


def _write_tif(path: Path, data: np.ndarray, transform: Affine, crs: str, nodata: float | None = None) -> Path:
    data = data if data.ndim == 3 else data[None]
    profile = {"driver": "GTiff", "width": data.shape[2], "height": data.shape[1], "count": data.shape[0]}
    with rasterio.open(path, "w", **profile, dtype=data.dtype, crs=crs, transform=transform, nodata=nodata) as ds:
        ds.write(data)
    return path


def _flat_dsm(tmp_path: Path, bounds: tuple[float, float, float, float], crs: str) -> Path:
    """A 1 m DSM GeoTIFF at 10 m height covering ``bounds`` with a 2 m margin."""
    x0, y0 = np.floor(bounds[0]) - 2, np.ceil(bounds[3]) + 2
    w, h = int(np.ceil(bounds[2] - x0)) + 2, int(np.ceil(y0 - bounds[1])) + 2
    return _write_tif(tmp_path / "flat.tif", np.full((h, w), 10.0, np.float32), Affine(1, 0, x0, 0, -1, y0), crs)


def test_geotiff_orthophoto(real_data, tmp_path):
    """USGS HRO chip (EPSG:26913, 0.15 m): rgb.tif is 3-band uint8 in the store CRS, same extent."""
    src = real_data / "aerial/usgs_hro_colorado/201404_13SED190110_201404_0x1500m_CL_1.tif"
    with rasterio.open(src) as ds:
        bounds, shape, pixels = tuple(ds.bounds), ds.shape, ds.read()
    dsm = _flat_dsm(tmp_path, bounds, "EPSG:26913")
    done = import_aerial(tmp_path / "s", crs="EPSG:26913", dsm=[str(dsm)], rgb=[str(src)])
    store = _opened(tmp_path / "s", "EPSG:26913", ("dsm", "rgb"))
    rgb = store.read_rgb()
    assert rgb.data.dtype == np.uint8 and rgb.n_bands == 3 and pyproj.CRS.from_user_input(rgb.crs).equals("EPSG:26913")
    assert rgb.resolution == pytest.approx((0.15, 0.15))
    assert np.allclose(rgb.bounds(), bounds, atol=0.15)
    assert abs(rgb.shape[0] - shape[0]) <= 1 and abs(rgb.shape[1] - shape[1]) <= 1 and done.rgb_shape == rgb.shape
    # resampled by a fraction of a pixel: close to the source, band by band
    inner = rgb.data[:, 2:-2, 2:-2].astype(float).mean(axis=(1, 2))
    assert np.allclose(inner, pixels[:, 2:-2, 2:-2].astype(float).mean(axis=(1, 2)), atol=3)


def test_png_with_world_file(tmp_path):
    """A PNG placed by its .pgw (pixel centres) plus --source-crs; refused without the CRS."""
    from PIL import Image

    rng = np.random.default_rng(1)
    pixels = rng.integers(1, 256, size=(30, 40, 3), dtype=np.uint8)
    png = tmp_path / "ortho.png"
    Image.fromarray(pixels).save(png)
    x0, y0, gsd = 120000.0, 480030.0, 0.25  # top-left corner; the world file names the pixel centre
    png.with_suffix(".pgw").write_text(f"{gsd}\n0\n0\n{-gsd}\n{x0 + gsd / 2}\n{y0 - gsd / 2}\n")
    dsm = _flat_dsm(tmp_path, (x0, y0 - 30 * gsd, x0 + 40 * gsd, y0), "EPSG:28992")
    with pytest.raises(GeoalignError, match=r"ortho\.png.*--source-crs"):
        import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(dsm)], rgb=[str(png)])
    import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(dsm)], rgb=[str(png)], source_crs="EPSG:28992")
    rgb = _opened(tmp_path / "s", "EPSG:28992", ("dsm", "rgb")).read_rgb()
    assert rgb.bounds() == pytest.approx((x0, y0 - 30 * gsd, x0 + 40 * gsd, y0))
    np.testing.assert_array_equal(rgb.data, pixels.transpose(2, 0, 1))


def test_integer_nodata_becomes_nan(tmp_path):
    """An int16 DSM with nodata -9999: those cells are NaN, never -9999 m heights."""
    data = np.arange(20 * 30, dtype=np.int16).reshape(20, 30) % 50
    data[5:8, 10:20] = -9999
    src = _write_tif(tmp_path / "int.tif", data, Affine(1, 0, 100000, 0, -1, 400020), "EPSG:28992", nodata=-9999)
    import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(src)], resolution=1.0)
    dsm = _opened(tmp_path / "s", "EPSG:28992", ("dsm",)).read_dsm()
    assert np.isnan(dsm.data[0, 5:8, 10:20]).all() and np.nanmin(dsm.data) >= 0
    np.testing.assert_array_equal(dsm.data[0, :5], data[:5].astype(np.float32))


def test_bad_inputs_are_one_clear_error(real_data, tmp_path):
    """Truncated GeoTIFF, a glob matching nothing, mixed kinds, an all-NaN DSM: each refused, no store."""
    cut = tmp_path / "cut.tif"
    cut.write_bytes((real_data / "ahn_dsm_0p5m.tif").read_bytes()[:1000])
    las = str(real_data / "aerial/pdal/autzen-bmx-2010.las")
    nan = _write_tif(tmp_path / "nan.tif", np.full((8, 8), np.nan, np.float32), Affine(1, 0, 0, 0, -1, 8), "EPSG:28992")
    cases = [
        ([str(cut)], r"cut\.tif.*truncated or corrupt"),
        ([str(tmp_path / "none*.las")], r"none\*\.las: no file matches"),
        ([las, str(cut)], r"mixes LAS/LAZ point tiles and GeoTIFF"),
        ([str(nan)], r"nan\.tif: DSM has no valid heights in the store's area"),
    ]
    for dsm, message in cases:
        with pytest.raises(GeoalignError, match=message) as err:
            import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=dsm)
        assert "\n" not in str(err.value)
        assert not (tmp_path / "s").exists()


def test_second_import_needs_force_and_failures_keep_the_store(real_data, tmp_path):
    """A store with aerial products: refused without --force, a wrong --crs refused, a failing
    forced import leaves every file as it was, a good forced one replaces the products."""
    root = tmp_path / "s"
    las = str(real_data / "aerial/pdal/autzen-bmx-2010.las")
    import_aerial(root, crs="EPSG:2991", dsm=[las])
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    with pytest.raises(GeoalignError, match="use --force to replace"):
        import_aerial(root, crs=None, dsm=[las])
    with pytest.raises(GeoalignError, match="differs from the store's"):
        import_aerial(root, crs="EPSG:32610", dsm=[las], force=True)
    cut = tmp_path / "cut.las"
    cut.write_bytes(Path(las).read_bytes()[:5000])
    with pytest.raises(GeoalignError, match=r"cut\.las"):
        import_aerial(root, crs=None, dsm=[str(cut)], force=True)
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before
    tif = _flat_dsm(tmp_path, (194470.0, 259220.0, 194510.0, 259270.0), "EPSG:2991")
    done = import_aerial(root, crs="EPSG:2991", dsm=[str(tif)], force=True)
    assert not done.created_store
    store = _opened(root, "EPSG:2991", ("dsm",))
    assert not (root / "aerial/dsm.laz").exists() and np.nanmax(store.read_dsm().data) == 10.0


def test_rotated_dsm_in_feet_with_z_unit(tmp_path):
    """A DSM with a rotated transform, heights a plane in feet (--z-unit ft): north-up, metres."""
    x0, y0, step, angle = 100000.0, 400100.0, 1.0, np.radians(30)
    rot = Affine(step * np.cos(angle), -step * np.sin(angle), x0, -step * np.sin(angle), -step * np.cos(angle), y0)
    rows, cols = np.mgrid[0:60, 0:60] + 0.5
    xs, ys = rot @ (cols, rows)
    feet = (0.1 * (xs - x0) + 0.2 * (y0 - ys) + 100).astype(np.float32)
    src = _write_tif(tmp_path / "rot.tif", feet, rot, "EPSG:28992")
    done = import_aerial(tmp_path / "s", crs="EPSG:28992", dsm=[str(src)], z_unit="ft", resolution=1.0)
    assert any("rot.tif" in s and "international feet" in s and "--z-unit ft" in s for s in done.notes)
    dsm = _opened(tmp_path / "s", "EPSG:28992", ("dsm",)).read_dsm()
    r, c = np.nonzero(np.isfinite(dsm.data[0]))
    x, y = dsm.rowcol_to_xy(r, c)
    assert len(r) > 0.9 * 60 * 60  # the rotated footprint is covered
    # bilinear is exact on a plane, except within half a source pixel of its edge (clamped there)
    sc, sr = ~rot @ (x, y)
    inner = np.minimum.reduce([sc, sr, 60 - sc, 60 - sr]) >= 0.5
    plane_m = (0.1 * (x - x0) + 0.2 * (y0 - y) + 100) * 0.3048
    np.testing.assert_allclose(dsm.data[0, r, c][inner], plane_m[inner], atol=0.001)


def test_fill_gaps_closes_small_holes_only(real_data, tmp_path):
    """--fill-gaps on a sparse ground-point DSM: more cells filled, each from its lowest neighbour."""
    src = str(real_data / "aerial/pdal/autzen-bmx-2010.las")
    plain = import_aerial(tmp_path / "a", crs="EPSG:2991", dsm=[src], resolution=1.0)
    filled = import_aerial(tmp_path / "b", crs="EPSG:2991", dsm=[src], resolution=1.0, fill_gaps=True)
    assert filled.valid_fraction > plain.valid_fraction and filled.valid_fraction < 1
    a = DatasetStore.open(tmp_path / "a").read_dsm().data[0]
    b = DatasetStore.open(tmp_path / "b").read_dsm().data[0]
    known = np.isfinite(a)
    np.testing.assert_array_equal(a[known], b[known])  # measured cells are untouched
    new = np.argwhere(np.isfinite(b) & ~known)
    r, c = new[0]
    window = b[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
    assert b[r, c] >= np.nanmin(window)


def test_a_mosaic_of_tiles_in_mixed_crss(real_data, tmp_path):
    """Two Eugene tiles, one in Oregon state plane (m, heights US feet), one geographic, mosaicked
    into UTM 10N: every point of both, each converted from its own CRS."""
    bmx, dd = real_data / "aerial/pdal/autzen-bmx-2010.las", real_data / "aerial/pdal/autzen-dd.las"
    done = import_aerial(tmp_path / "s", crs="EPSG:32610", dsm=[str(bmx), str(dd)], resolution=10.0)
    raw_bmx, _ = _raw(bmx)
    raw_dd, _ = _raw(dd)
    e1, n1 = pyproj.Transformer.from_crs("EPSG:2991", "EPSG:32610", always_xy=True).transform(
        raw_bmx[:, 0], raw_bmx[:, 1]
    )
    e2, n2 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32610", always_xy=True).transform(
        raw_dd[:, 0], raw_dd[:, 1]
    )
    expected = np.vstack([np.column_stack([e1, n1, raw_bmx[:, 2] * US_FT]), np.column_stack([e2, n2, raw_dd[:, 2]])])
    assert done.points_kept == len(expected) == 829 + 1065
    got, _ = _store_points(tmp_path / "s")
    # the same points in some order: match each expected point to its nearest stored one
    from scipy.spatial import cKDTree

    d, _ = cKDTree(got).query(expected)
    assert d.max() < 0.01
    _opened(tmp_path / "s", "EPSG:32610", ("dsm", "dsm_points"))
