"""The KITTI raw and Argoverse 2 adapters on the real fixtures (../shared/data/real), and the de-skew math."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pyproj
import pytest

from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses, invert, pose_from_xyz_rpy, transform_points, yaw_of
from geoalign.ingest.av2 import CITY_ORIGINS, Av2Sweeps, city_of, read_av2
from geoalign.ingest.deskew import azimuth_times, deskew, se3_exp, se3_log, sensor_twist
from geoalign.ingest.drive import DriveLog, Odometry
from geoalign.ingest.drive_store import write_drive
from geoalign.ingest.kitti import KittiSweeps, parse_stamp, read_kitti, read_stamps, read_velodyne_bin
from geoalign.io.store import DatasetStore
from geoalign.io.tables import read_table

KITTI = "kitti_raw_2011_09_26_drive_0009/2011_09_26"
DRIVE = "2011_09_26_drive_0009_sync"
AV2 = "av2_sensor_log_7fab2350_PIT/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@pytest.fixture(scope="module")
def kitti_dir(real_data: Path) -> Path:
    return real_data / KITTI


@pytest.fixture(scope="module")
def kitti_log(kitti_dir: Path) -> DriveLog:
    return read_kitti(kitti_dir)


@pytest.fixture(scope="module")
def kitti_store(kitti_log, tmp_path_factory) -> DatasetStore:
    root = tmp_path_factory.mktemp("kitti") / "store"
    write_drive(root, kitti_log)
    return DatasetStore.open(root)


def kitti_sweeps(log: DriveLog) -> KittiSweeps:
    assert isinstance(log.sweeps, KittiSweeps)
    return log.sweeps


def oxts_row(kitti_dir: Path, frame: int) -> np.ndarray:
    return np.array((kitti_dir / DRIVE / "oxts" / "data" / f"{frame:010d}.txt").read_text().split(), dtype=float)


def stored_gnss(store: DatasetStore) -> dict[str, np.ndarray]:
    """The run's gnss.parquet as written: map easting/northing, sigma."""
    return read_table(store.root / "runs" / store.run_names[0] / "gnss.parquet")


def local_tm(lat: float, lon: float) -> pyproj.Transformer:
    """A transverse Mercator at the start: east/north in metres with no grid convergence there."""
    return pyproj.Transformer.from_crs(
        "EPSG:4326", f"+proj=tmerc +lat_0={lat} +lon_0={lon} +k=1 +ellps=WGS84", always_xy=True
    )


# --- KITTI ---------------------------------------------------------------------------------------


def test_kitti_reads_the_20_spins_with_their_frame_numbers(kitti_log, kitti_dir):
    stamps = read_stamps(kitti_dir / DRIVE / "velodyne_points" / "timestamps.txt")
    assert len(stamps) == 447 and [i for i, s in enumerate(stamps) if s is None] == [177, 178, 179, 180]
    assert len(kitti_log.sweeps) == 20 and kitti_sweeps(kitti_log).indices == list(range(20))
    assert kitti_log.provenance["velodyne"] == {
        "stamps": 447,
        "blank_stamps": 4,
        "stamps_without_bin": 423,
        "spins": 20,
    }
    assert [f.t for f in kitti_sweeps(kitti_log).frames] == stamps[:20]


def test_kitti_blank_stamp_drops_its_spin_and_keeps_the_others_on_their_files(kitti_dir, tmp_path):
    date = tmp_path / "2011_09_26"
    velo = date / DRIVE / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    os.symlink(kitti_dir / "calib_imu_to_velo.txt", date / "calib_imu_to_velo.txt")
    os.symlink(kitti_dir / DRIVE / "oxts", date / DRIVE / "oxts")
    src = kitti_dir / DRIVE / "velodyne_points"
    for name in ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt"):
        lines = (src / name).read_text().splitlines()[:4]
        lines[2] = ""  # frame 2 dropped: its .bin is still there and must not be read
        (velo / name).write_text("\n".join(lines) + "\n")
    for i in range(4):
        os.symlink(src / "data" / f"{i:010d}.bin", velo / "data" / f"{i:010d}.bin")
    log = read_kitti(date / DRIVE)
    assert kitti_sweeps(log).indices == [0, 1, 3]
    full = read_stamps(src / "timestamps.txt")
    sweeps = list(log.sweeps)
    assert [s.t for s in sweeps] == [full[0], full[1], full[3]]
    assert len(sweeps[2].xyz) == len(read_velodyne_bin(src / "data" / "0000000003.bin"))


def test_kitti_gnss_drops_the_no_solution_fixes_and_lands_on_utm_to_the_mm(kitti_log, kitti_store, kitti_dir):
    oxts_t = read_stamps(kitti_dir / DRIVE / "oxts" / "timestamps.txt")
    assert all(oxts_row(kitti_dir, i)[27] == -1 for i in range(178, 182))  # posmode -1: no fix
    assert len(kitti_log.gnss.t) == 447 - 4
    assert not set(kitti_log.gnss.t) & {oxts_t[i] for i in range(178, 182)}
    first = oxts_row(kitti_dir, 0)
    assert first[0] == pytest.approx(49.00935, abs=1e-5) and first[1] == pytest.approx(8.43713, abs=1e-5)
    e, n = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(first[1], first[0])
    gnss = stored_gnss(kitti_store)
    assert kitti_store.meta.crs == "EPSG:32632"
    assert abs(gnss["easting"][0] - e) < 1e-3 and abs(gnss["northing"][0] - n) < 1e-3
    assert gnss["sigma_e"][0] == first[23] and gnss["sigma_u"][0] == 2 * first[23]


def test_kitti_drive_length_from_gnss(kitti_store):
    assert kitti_store.meta.runs[0].length_m == pytest.approx(332.5, abs=2.0)


def test_kitti_odometry_ends_within_metres_of_the_gnss_track(kitti_log, kitti_dir):
    gnss, odo = kitti_log.gnss, kitti_log.odometry
    assert odo is not None
    assert odo.source == "oxts velocities and rates"
    e, n = local_tm(gnss.lat_deg[0], gnss.lon_deg[0]).transform(gnss.lon_deg, gnss.lat_deg)
    track = np.column_stack([e, n])
    rpy0 = oxts_row(kitti_dir, 0)[3:6]  # align the start: the first fix's position and OXTS attitude
    T_odo = interpolate_poses(gnss.t, odo.t, odo.T_odom_vehicle)
    T_local = pose_from_xyz_rpy(np.zeros(3), rpy0)[0] @ invert(T_odo[0]) @ T_odo
    err = np.linalg.norm(T_local[-1, :2, 3] - track[-1])
    # The error is heading: the OXTS yaw is 0.55 deg off its own velocity direction (vn, ve) and
    # integrating 10 Hz snapshots of the rates walks the heading by up to ~0.45 deg; ~1 deg over
    # the 255 m from start to end is ~4.5 m. 6 m leaves room for the fixes' 0.2-0.5 m sigma.
    assert err < 6.0, f"odometry ends {err:.2f} m from the GNSS track"
    yaw_end = oxts_row(kitti_dir, 446)[5]
    assert abs(np.rad2deg(np.angle(np.exp(1j * (yaw_of(T_local[-1]) - yaw_end))))) < 0.5
    step = np.linalg.norm(np.diff(T_local[:, :2, 3], axis=0), axis=1).sum()
    assert step == pytest.approx(np.linalg.norm(np.diff(track, axis=0), axis=1).sum(), rel=0.005)


def test_kitti_timestamps_parse_exactly(kitti_log, kitti_dir):
    # 2011-09-26 is day 15243 of the epoch: 15243 * 86400 + 13 h 08 min 24 s = 1317042504 s
    assert parse_stamp("2011-09-26 13:08:24.969505176") == 1317042504.969505176
    assert parse_stamp("2011-09-26 13:08:24.5") == 1317042504.5
    assert parse_stamp("   ") is None
    with pytest.raises(GeoalignError, match="not a valid date"):
        parse_stamp("2011-02-30 13:08:24.0")
    with pytest.raises(GeoalignError, match="x.txt"):
        parse_stamp("13:08:24", where="x.txt")
    assert kitti_sweeps(kitti_log).frames[0].t == 1317042504.957314930
    assert kitti_log.gnss.t[0] == 1317042504.969505176


def test_kitti_extrinsic_is_the_inverse_of_calib_imu_to_velo(kitti_log, kitti_dir):
    lines = dict(line.split(":", 1) for line in (kitti_dir / "calib_imu_to_velo.txt").read_text().splitlines())
    R = np.array(lines["R"].split(), dtype=float).reshape(3, 3)
    t = np.array(lines["T"].split(), dtype=float)
    T = kitti_log.T_vehicle_lidar
    assert T[0, 1] == R[1, 0] == -7.854027e-04  # the inverse's rotation is R transposed
    np.testing.assert_allclose(T[:3, 3], -R.T @ t, atol=1e-12)
    # the Velodyne sits 0.80 m above the IMU, which sits ~0.93 m above the road
    sweep = next(iter(kitti_log.sweeps))
    p = transform_points(T, sweep.xyz)
    near = (np.hypot(p[:, 0], p[:, 1]) > 5) & (np.hypot(p[:, 0], p[:, 1]) < 15)
    hist, edges = np.histogram(p[near, 2], bins=np.arange(-3.0, 1.0, 0.05))
    assert -1.1 < edges[np.argmax(hist)] < -0.8


def test_kitti_deskew_moves_points_by_up_to_speed_times_half_a_revolution(kitti_log, kitti_dir):
    frame = kitti_sweeps(kitti_log).frames[0]
    sweep = kitti_sweeps(kitti_log).read(frame)
    raw = read_velodyne_bin(frame.path)
    moved = np.linalg.norm(sweep.xyz - raw[:, :3], axis=1)
    row = oxts_row(kitti_dir, 0)
    expected = np.hypot(row[8], row[9]) * frame.period_s / 2  # the stamp is mid-revolution: +-T/2
    assert 0.95 * expected < moved.max() < 1.1 * expected  # 0.55 m at 10.7 m/s
    az = np.degrees(np.arctan2(raw[:, 1], raw[:, 0]))
    assert moved[np.abs(az) < 2].max() < 0.05 * expected  # facing forward at the stamp: unmoved
    assert sweep.intensity is not None
    assert np.array_equal(sweep.intensity, np.rint(raw[:, 3] * 255).astype(np.uint8))
    assert sweep.ring is not None and sweep.ring.max() == 63 and np.all(np.diff(sweep.ring.astype(int)) >= 0)


def test_kitti_store_opens(kitti_store):
    meta = kitti_store.meta
    assert meta.runs[0].name == "2011_09_26_drive_0009" and meta.runs[0].spins == 20
    assert meta.lidar is not None and meta.lidar.channels == 64 and meta.aerial == ()


# --- Argoverse 2 ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def av2_dir(real_data: Path) -> Path:
    return real_data / AV2


@pytest.fixture(scope="module")
def av2_log(av2_dir: Path) -> DriveLog:
    return read_av2(av2_dir)


def test_av2_fixes_are_city_plus_origin_in_utm_17n(av2_log, av2_dir, tmp_path):
    write_drive(tmp_path / "store", av2_log)
    store = DatasetStore.open(tmp_path / "store")
    assert store.meta.crs == "EPSG:32617"
    poses = feather.read_table(av2_dir / "city_SE3_egovehicle.feather").to_pydict()
    t_ns = np.array(poses["timestamp_ns"])
    at = np.searchsorted(t_ns * 1e-9, av2_log.gnss.t)
    lat0, lon0, _ = CITY_ORIGINS["PIT"]
    e0, n0 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32617", always_xy=True).transform(lon0, lat0)
    gnss = stored_gnss(store)
    np.testing.assert_allclose(gnss["easting"], np.array(poses["tx_m"])[at] + e0, atol=1e-3)
    np.testing.assert_allclose(gnss["northing"], np.array(poses["ty_m"])[at] + n0, atol=1e-3)
    assert av2_log.gnss.lat_deg[0] == pytest.approx(40.46303, abs=1e-5)
    assert av2_log.gnss.lon_deg[0] == pytest.approx(-79.95162, abs=1e-5)
    dt = np.diff(av2_log.gnss.t)  # 10 Hz over 15.95 s, from poses up to 10 ms apart
    assert len(av2_log.gnss.t) == 160 and dt.min() > 0.085 and dt.mean() == pytest.approx(0.1, abs=0.001)


def test_av2_two_sweeps_in_the_ego_frame(av2_log, av2_dir):
    sweeps = list(av2_log.sweeps)
    assert len(sweeps) == 2 and [len(s.xyz) for s in sweeps] == [99229, 99466]
    assert [s.t for s in sweeps] == [315966265.259836, 315966265.360032]  # the file names, ns
    raw = feather.read_table(av2_dir / "sensors" / "lidar" / "315966265259836000.feather")
    assert np.array_equal(sweeps[0].xyz[:, 0], raw["x"].to_numpy().astype(np.float64))
    np.testing.assert_array_equal(av2_log.T_vehicle_lidar, np.eye(4))
    for s in sweeps:
        r = np.hypot(s.xyz[:, 0], s.xyz[:, 1])
        assert r.min() > 2.0 and r.max() < 250 and 10 < np.median(r) < 30
        hist, edges = np.histogram(s.xyz[(r > 5) & (r < 15), 2], bins=np.arange(-2.0, 2.0, 0.05))
        assert -0.7 < edges[np.argmax(hist)] < -0.2  # the road, below the rear axle (the ego origin)
        assert s.ring is not None and s.ring.min() == 0 and s.ring.max() == 63


def test_av2_odometry_is_the_city_poses(av2_log, av2_dir):
    odo = av2_log.odometry
    assert odo is not None and isinstance(av2_log.sweeps, Av2Sweeps)
    av2_times = av2_log.sweeps.times
    assert odo.source == "av2 city poses" and len(odo.t) == 2706 - 314  # ns-apart duplicates merged
    poses = feather.read_table(av2_dir / "city_SE3_egovehicle.feather").to_pydict()
    i, j = 0, len(poses["tx_m"]) - 1
    d_city = np.array([poses[k][j] - poses[k][i] for k in ("tx_m", "ty_m", "tz_m")])
    np.testing.assert_allclose(odo.T_odom_vehicle[0], np.eye(4), atol=1e-12)
    assert np.linalg.norm(odo.T_odom_vehicle[-1, :3, 3]) == pytest.approx(np.linalg.norm(d_city), abs=1e-9)
    assert odo.t[0] <= av2_times[0] and av2_times[-1] <= odo.t[-1]


def test_av2_city_from_map_files_and_unknown_city_is_refused(av2_dir):
    assert city_of(av2_dir) == "PIT"
    with pytest.raises(GeoalignError, match="unknown AV2 city 'XYZ'"):
        read_av2(av2_dir, city="XYZ")


# --- de-skew -------------------------------------------------------------------------------------


def test_deskew_straightens_a_static_wall_seen_from_a_moving_turning_sensor():
    rng = np.random.default_rng(1)
    twist = np.array([0.01, -0.02, 0.5, 12.0, 0.3, 0.1])  # turning at 0.5 rad/s, 12 m/s
    wall = np.column_stack([rng.uniform(-30, 30, 4000), np.full(4000, 8.0), rng.uniform(-1, 3, 4000)])  # y = 8
    t_ref, period = 100.0, 0.1
    t = azimuth_times(wall, t_ref=t_ref, period_s=period, clockwise=True)  # approximate: from the true points
    T_ref_sensor = se3_exp((t - t_ref)[:, None] * twist[None, :])  # where the sensor was at each point's time
    measured = np.einsum("nji,nj->ni", T_ref_sensor[:, :3, :3], wall - T_ref_sensor[:, :3, 3])
    assert np.abs(measured[:, 1] - 8.0).max() > 0.5  # raw: the wall is bent
    fixed = deskew(measured, t, t_ref, twist)
    np.testing.assert_allclose(fixed[:, 1], 8.0, atol=1e-9)  # straight again: y = 8 everywhere
    np.testing.assert_allclose(fixed, wall, atol=1e-9)  # and every point back where it was


def test_sensor_twist_from_odometry_and_se3_round_trip():
    xi = np.array([0.02, -0.01, 0.3, 8.0, -0.2, 0.05])
    t = np.linspace(0.0, 1.0, 21)
    odo = Odometry(t=t, T_odom_vehicle=se3_exp(t[:, None] * xi[None, :]), source="test")
    T_vs = pose_from_xyz_rpy(np.array([1.2, -0.3, 1.7]), np.array([0.01, 0.02, 0.3]))[0]
    twist = sensor_twist(odo, 0.5, T_vs, span_s=0.1)
    # the sensor's twist is the vehicle's seen from the sensor: exp(s * twist) = T_sv exp(s xi) T_vs
    np.testing.assert_allclose(se3_exp(0.1 * twist), invert(T_vs) @ se3_exp(0.1 * xi) @ T_vs, atol=1e-6)
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-12)
    np.testing.assert_allclose(se3_exp(np.zeros(6)), np.eye(4))


def test_azimuth_times_turn_clockwise_from_the_reference_direction():
    pts = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0], [-10.0, 1e-9, 0]])
    t = azimuth_times(pts, t_ref=5.0, period_s=0.1, clockwise=True)
    np.testing.assert_allclose(t, [5.0, 4.975, 5.025, 4.95], atol=1e-5)  # left before, right after, seam behind
