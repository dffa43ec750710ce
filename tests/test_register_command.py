"""``geoalign register`` on real data with known offsets: AHN4 tile points against a DSM made from
the tile's other points, and the real scan pair (a spinning-LiDAR scan against the other scan as
points and as a DSM); CRS errors; the --json object."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest
from typer.testing import CliRunner

from geoalign.cli import app
from geoalign.io.pointcloud import read_las_data, read_ply_xyz, write_laz
from geoalign.io.raster import write_raster
from geoalign.registration.coarse import correction_matrix
from geoalign.registration.cross_modal import rasterize_highest, register_cloud

runner = CliRunner()
RD = "EPSG:28992"  # the AHN4 tile's CRS by the data set's documentation (the file has no record)
KEYS = {"dx_m", "dy_m", "dz_m", "dyaw_deg", "sigma_x_m", "sigma_y_m", "sigma_yaw_deg", "accepted", "reason"}


def _write_las(path: Path, xyz: np.ndarray, crs: str | None, scales=(0.001, 0.001, 0.001)) -> Path:
    """LAS 1.4 with or without a CRS record (write_laz always writes one, with one scale)."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.asarray(scales, dtype=np.float64)
    header.offsets = np.floor(xyz.min(axis=0))
    if crs is not None:
        header.add_crs(pyproj.CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(str(path))
    return path


def _perturb(xyz: np.ndarray, dx: float, dy: float, dyaw_deg: float, dz: float = 0.0):
    """``xyz`` moved by a known (dx, dy, dyaw about its centroid, dz); the correction that undoes it."""
    centre = np.r_[xyz[:, :2].mean(axis=0), 0.0]
    P = correction_matrix(dx, dy, np.radians(dyaw_deg), centre)
    P[2, 3] += dz
    return xyz @ P[:3, :3].T + P[:3, 3], np.linalg.inv(P)


def _error(out: dict, truth: np.ndarray, source: np.ndarray) -> tuple[float, float, float]:
    """Horizontal, vertical and yaw difference between the reported correction and ``truth``, at
    the source's centroid."""
    c = np.r_[source[:, :2].mean(axis=0), source[:, 2].mean()]
    want = truth[:3, :3] @ c + truth[:3, 3] - c
    want_yaw = np.degrees(np.arctan2(truth[1, 0], truth[0, 0]))
    got = np.array([out["dx_m"], out["dy_m"], out["dz_m"]])
    return float(np.hypot(*(got - want)[:2])), float(abs(got[2] - want[2])), float(abs(out["dyaw_deg"] - want_yaw))


def _json(args: list[str]) -> dict:
    result = runner.invoke(app, ["register", *args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


@pytest.fixture(scope="module")
def ahn(real_data, tmp_path_factory):
    """The AHN4 tile split at random in two: one half rasterized into a 0.5 m DSM (highest return
    per cell, as the aerial import does), the other cropped to 34 m × 34 m as the source."""
    tmp = tmp_path_factory.mktemp("ahn")
    las = read_las_data(real_data / "aerial" / "ahn4_amsterdam" / "ahn_2496_9727.laz")
    xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    half = np.random.default_rng(0).random(len(xyz)) < 0.5
    origin = np.floor(np.r_[xyz[:, :2].mean(axis=0), 0.0])
    dsm = rasterize_highest(xyz[half] - origin, origin, 0.5, RD)
    write_raster(tmp / "dsm.tif", dsm)
    centre = xyz[:, :2].mean(axis=0)
    source = xyz[~half & np.all(np.abs(xyz[:, :2] - centre) < 17.0, axis=1)]
    return tmp, source


@pytest.mark.parametrize(
    ("dx", "dy", "dyaw"),
    [(0.8, -0.6, 2.0), (-3.0, 1.2, -2.5)],  # ~1 m / 2°, and ~3 m: past GICP's reach, the coarse start
)
def test_ahn_tile_points_against_their_dsm(ahn, dx, dy, dyaw):
    tmp, source = ahn
    moved, truth = _perturb(source, dx, dy, dyaw, dz=0.7)
    path = _write_las(tmp / f"source_{dx}.las", moved, crs=None)  # no CRS record, like the tile
    out = _json([str(path), "--to", str(tmp / "dsm.tif"), "--source-crs", RD])
    err_xy, err_z, err_yaw = _error(out, truth, moved)
    # 0.07-0.16 m and 0.03-0.23° over 5 random offsets when written: the DSM is the highest
    # return per 0.5 m cell at the pixel centre, which shifts pitched roofs and canopy against the
    # raw points (against the other half as points: 0.015 m)
    assert out["accepted"], out["reason"]
    assert err_xy < 0.2 and err_z < 0.1 and err_yaw < 0.3, (err_xy, err_z, err_yaw)
    assert 0 < out["sigma_x_m"] < 1 and 0 < out["sigma_yaw_deg"] < 2


def test_the_far_offset_is_found_by_the_coarse_search(ahn):
    tmp, source = ahn
    moved, truth = _perturb(source, -3.0, 1.2, -2.5, dz=0.7)
    path = _write_las(tmp / "far.las", moved, crs=RD)
    res = register_cloud(path, tmp / "dsm.tif")
    assert res.coarse is not None and res.coarse.accepted, res.coarse
    # the coarse search alone lands within about a cell of the truth (3.2 m / 2.5° away)
    assert np.hypot(res.coarse.dx_m - 3.0, res.coarse.dy_m + 1.2) < 0.5
    assert abs(res.coarse.dyaw_deg - 2.5) < 0.5
    assert res.accepted and _error(res.as_json(), truth, moved)[0] < 0.2


def test_a_source_in_another_crs_is_reprojected(ahn):
    tmp, source = ahn
    moved, truth = _perturb(source, 1.0, 0.5, 1.0)
    lon, lat = pyproj.Transformer.from_crs(RD, "EPSG:4326", always_xy=True).transform(moved[:, 0], moved[:, 1])
    path = _write_las(tmp / "lonlat.las", np.column_stack([lon, lat, moved[:, 2]]), "EPSG:4326", (1e-9, 1e-9, 1e-3))
    res = register_cloud(path, tmp / "dsm.tif")
    assert any("reprojected" in n for n in res.notes)
    # the correction is in the DSM's CRS; the projection's scale and convergence over 34 m are ~1e-4
    assert res.accepted and _error(res.as_json(), truth, moved)[0] < 0.2


@pytest.fixture(scope="module")
def scan_pair(real_data, tmp_path_factory):
    """The real scan pair placed in RD coordinates (a fixed shift); the reference aligns them."""
    tmp = tmp_path_factory.mktemp("pair")
    shift = np.array([125000.0, 486000.0, 0.0])
    source = read_ply_xyz(real_data / "small_gicp_source.ply") + shift
    target = read_ply_xyz(real_data / "small_gicp_target.ply") + shift
    T_ref = np.loadtxt(real_data / "small_gicp_T_target_source.txt")
    S = np.eye(4)
    S[:3, 3] = shift
    T_ref = S @ T_ref @ np.linalg.inv(S)  # the reference in the shifted frame
    write_laz(tmp / "target.laz", target, RD)
    write_raster(tmp / "target_dsm.tif", rasterize_highest(target - shift, shift, 0.5, RD))
    return tmp, source, T_ref


@pytest.mark.parametrize(("target", "tol_m"), [("target.laz", 0.1), ("target_dsm.tif", 0.35)])
def test_real_scan_pair_with_known_offsets(scan_pair, target, tol_m):
    tmp, source, T_ref = scan_pair
    for i, (dx, dy, dyaw) in enumerate([(1.0, -0.5, 2.0), (-2.5, 2.0, -2.0)]):
        moved, undo = _perturb(source, dx, dy, dyaw)
        path = _write_las(tmp / f"scan_{target}_{i}.las", moved, RD)
        out = _json([str(path), "--to", str(tmp / target)])
        err_xy, _, err_yaw = _error(out, T_ref @ undo, moved)
        # written: points 0.01 m / 0.2° (0.5 m voxels), the scan's own DSM 0.17-0.22 m / 0.2°
        assert out["accepted"], out["reason"]
        assert err_xy < tol_m and err_yaw < 0.5, (target, dx, err_xy, err_yaw)


def _one_error_line(result) -> str:
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2, result.output
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    return errors[0]


def test_missing_and_wrong_crs_are_one_clear_error(ahn):
    tmp, source = ahn
    path = _write_las(tmp / "nocrs.las", source, crs=None)
    dsm = str(tmp / "dsm.tif")
    line = _one_error_line(runner.invoke(app, ["register", str(path), "--to", dsm]))
    assert "has no CRS record" in line and "--source-crs" in line
    line = _one_error_line(runner.invoke(app, ["register", str(path), "--to", dsm, "--source-crs", "EPSG:999999"]))
    assert "invalid CRS" in line
    # RD metres read as degrees: pyproj cannot move them
    line = _one_error_line(runner.invoke(app, ["register", str(path), "--to", dsm, "--source-crs", "EPSG:4326"]))
    assert "cannot be converted" in line
    # a CRS that moves the source far off the DSM
    line = _one_error_line(runner.invoke(app, ["register", str(path), "--to", dsm, "--source-crs", "EPSG:32631"]))
    assert "does not cover the source" in line


def test_json_has_exactly_the_keys_and_the_table_prints(ahn):
    tmp, source = ahn
    path = _write_las(tmp / "plain.las", source, RD)
    out = _json([str(path), "--to", str(tmp / "dsm.tif"), "--init", "0.2", "-0.1", "0.5"])
    assert set(out) == KEYS
    assert isinstance(out["accepted"], bool) and isinstance(out["reason"], str)
    assert np.hypot(out["dx_m"], out["dy_m"]) < 0.2 and abs(out["dyaw_deg"]) < 0.3  # the init's guess was undone
    table = runner.invoke(app, ["register", str(path), "--to", str(tmp / "dsm.tif")])
    assert table.exit_code == 0 and "correction" in table.output and "accepted" in table.output


def _write_pcd(path: Path, xyz: np.ndarray) -> Path:
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n"
    )
    path.write_bytes(header.encode("ascii") + xyz.astype("<f4").tobytes())
    return path


def test_ply_and_pcd_without_crs_take_source_crs_for_source_and_target(real_data, tmp_path):
    """The unmodified PLY scans carry no CRS: --source-crs names it for both; the correction is the
    pair's reference transform (0.49 m, 0.7°), at the source's centroid."""
    source = read_ply_xyz(real_data / "small_gicp_source.ply")
    T_ref = np.loadtxt(real_data / "small_gicp_T_target_source.txt")
    target = str(real_data / "small_gicp_target.ply")
    line = _one_error_line(runner.invoke(app, ["register", str(real_data / "small_gicp_source.ply"), "--to", target]))
    assert "has no CRS record" in line
    pcd = _write_pcd(tmp_path / "source.pcd", source)
    for path in (real_data / "small_gicp_source.ply", pcd):
        out = _json([str(path), "--to", target, "--source-crs", RD])
        err_xy, _, err_yaw = _error(out, T_ref, source)
        assert out["accepted"], out["reason"]
        assert err_xy < 0.1 and err_yaw < 0.5, (path.suffix, err_xy, err_yaw)


def test_us_survey_feet_points_are_registered_in_utm_metres(real_data, tmp_path):
    """4_6_crop.las (New Mexico Central, x, y and z in US survey feet, hilly): one random half
    moved by a known offset in its own feet against the other half. The working CRS is the UTM
    zone; the truth there is the rigid fit from the moved points back to the originals."""
    las = read_las_data(real_data / "aerial" / "pdal" / "4_6_crop.las")
    xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    half = np.random.default_rng(0).random(len(xyz)) < 0.5
    target = _write_las(tmp_path / "target.las", xyz[half], "EPSG:2903", (0.01, 0.01, 0.01))
    moved, _ = _perturb(xyz[~half], 3.0, -2.0, 2.0)  # feet
    source = _write_las(tmp_path / "source.las", moved, "EPSG:2903", (0.01, 0.01, 0.01))
    res = register_cloud(source, target)
    assert res.work_crs == "EPSG:32613" and res.target_form == "points"
    to_utm = pyproj.Transformer.from_crs("EPSG:2903", "EPSG:32613", always_xy=True)
    a = np.column_stack(to_utm.transform(moved[:, 0], moved[:, 1]))
    b = np.column_stack(to_utm.transform(xyz[~half, 0], xyz[~half, 1]))
    U, _, Vt = np.linalg.svd((a - a.mean(0)).T @ (b - b.mean(0)))
    R = (U @ Vt).T
    want = b.mean(0) - a.mean(0)  # the centroid's move (about 1.1 m), rotation about it
    assert res.accepted, res.reason
    # 0.04 m, 0.03° when written; heights in feet on both sides: no vertical offset invented
    assert np.hypot(res.dx_m - want[0], res.dy_m - want[1]) < 0.15
    assert abs(res.dyaw_deg - np.degrees(np.arctan2(R[1, 0], R[0, 0]))) < 0.2
    assert abs(res.dz_m) < 0.1
