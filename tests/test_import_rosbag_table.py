"""ROS bag and table drive adapters, spin files and the LiDAR-odometry fallback, round-tripped
through a simulated run: its first spins, GNSS and odometry are written as a ROS bag / a table
folder here, imported with ``write_drive`` and compared with the simulated store."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest
import yaml
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from geoalign.errors import GeoalignError
from geoalign.geometry import quat_of
from geoalign.ingest.drive_store import write_drive
from geoalign.ingest.rosbag import decode_pointcloud2, read_rosbag
from geoalign.ingest.spin_files import read_spin_file
from geoalign.ingest.table import read_table_drive
from geoalign.io.meta import LidarInfo
from geoalign.io.spins import Spin
from geoalign.io.store import DatasetStore
from geoalign.io.tables import poses_to_columns, write_table

RUN, N_SPINS = "run_00", 60
ROS2 = get_typestore(Stores.ROS2_HUMBLE)


@dataclass
class SimRun:
    """The first spins of a simulated run with its GNSS (WGS84) and odometry over their span."""

    spins: list[Spin]
    t_gnss: np.ndarray
    enh: np.ndarray  # map coordinates of the store's CRS
    lat_lon_h: np.ndarray
    sigma: np.ndarray
    t_odo: np.ndarray
    T_odo: np.ndarray
    T_vehicle_lidar: np.ndarray
    lidar: LidarInfo
    crs: str
    truth: tuple[np.ndarray, np.ndarray]


@pytest.fixture(scope="module")
def sim(tiny_store: DatasetStore) -> SimRun:
    spins = [tiny_store.spins(RUN)[k] for k in range(N_SPINS)]
    t0, t1 = spins[0].t, spins[-1].t
    g, o = tiny_store.read_gnss(RUN), tiny_store.read_odometry(RUN)
    gi, oi = (g.t >= t0) & (g.t <= t1), (o.t >= t0) & (o.t <= t1)
    enh = tiny_store.to_map(g.xyz_local[gi])
    crs = tiny_store.meta.crs
    to_wgs = pyproj.Transformer.from_crs(pyproj.CRS(crs).to_3d(), "EPSG:4979", always_xy=True)
    lon, lat, h = to_wgs.transform(enh[:, 0], enh[:, 1], enh[:, 2])
    assert tiny_store.meta.lidar is not None
    return SimRun(spins, g.t[gi], enh, np.column_stack([lat, lon, h]), g.sigma[gi], o.t[oi], o.T_odom_vehicle[oi],
                  np.array(tiny_store.meta.T_vehicle_lidar), tiny_store.meta.lidar, crs,
                  tiny_store.read_truth_poses(RUN))  # fmt: skip


# --- writing a ROS 2 bag -----------------------------------------------------------------------


def _header(t: float, frame: str, store=ROS2):
    sec = int(np.floor(t))
    nsec = min(int(round((t - sec) * 1e9)), 999_999_999)
    Time, Header = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    stamp = Time(sec=sec, nanosec=nsec)
    ros1 = any(name == "seq" for name, _ in store.fielddefs["std_msgs/msg/Header"][1])  # ROS 1 headers count
    return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)


# a Velodyne-like cloud: x, y, z, intensity float32, ring uint16, points padded to 24 bytes
CLOUD = np.dtype(
    {"names": list("xyzir"), "formats": ["<f4"] * 4 + ["<u2"], "offsets": [0, 4, 8, 16, 20], "itemsize": 24}
)
CLOUD_FIELDS = (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4))


def cloud_msg(spin: Spin, store=ROS2):
    rec = np.zeros(len(spin.xyz), dtype=CLOUD)
    rec["x"], rec["y"], rec["z"] = spin.xyz.T
    rec["i"], rec["r"] = spin.intensity, spin.ring
    fields = [
        store.types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in CLOUD_FIELDS
    ]
    data = np.frombuffer(rec.tobytes(), dtype=np.uint8)
    return store.types["sensor_msgs/msg/PointCloud2"](
        header=_header(spin.t, "lidar", store), height=1, width=len(rec), fields=fields, is_bigendian=False,
        point_step=24, row_step=24 * len(rec), data=data, is_dense=True,
    )  # fmt: skip


def fix_msg(t: float, lat_lon_h: np.ndarray, sigma: np.ndarray, status: int = 0, store=ROS2):
    cov = np.diag(np.asarray(sigma, dtype=np.float64) ** 2).reshape(-1)
    return store.types["sensor_msgs/msg/NavSatFix"](
        header=_header(t, "gnss", store), status=store.types["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=lat_lon_h[0], longitude=lat_lon_h[1], altitude=lat_lon_h[2], position_covariance=cov,
        position_covariance_type=2,
    )  # fmt: skip


def _ros(msgtype: str, /, **fields):
    return ROS2.types[msgtype](**fields)


def _xyz_quat(T: np.ndarray, point: str) -> tuple:
    q = quat_of(T[None])[0]
    return (_ros(point, x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            _ros("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))  # fmt: skip


def odometry_msg(t: float, T: np.ndarray):
    position, orientation = _xyz_quat(T, "geometry_msgs/msg/Point")
    pose = _ros("geometry_msgs/msg/PoseWithCovariance", covariance=np.zeros(36),
                pose=_ros("geometry_msgs/msg/Pose", position=position, orientation=orientation))  # fmt: skip
    zero = _ros("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
    twist = _ros("geometry_msgs/msg/TwistWithCovariance", covariance=np.zeros(36),
                 twist=_ros("geometry_msgs/msg/Twist", linear=zero, angular=zero))  # fmt: skip
    return _ros("nav_msgs/msg/Odometry", header=_header(t, "odom"), child_frame_id="base_link", pose=pose, twist=twist)


def tf_static_msg(t: float, T: np.ndarray):
    translation, rotation = _xyz_quat(T, "geometry_msgs/msg/Vector3")
    tf = _ros("geometry_msgs/msg/Transform", translation=translation, rotation=rotation)
    stamped = _ros("geometry_msgs/msg/TransformStamped", header=_header(t, "base_link"), child_frame_id="lidar",
                   transform=tf)  # fmt: skip
    return _ros("tf2_msgs/msg/TFMessage", transforms=[stamped])


def write_bag(path: Path, sim: SimRun, *, odometry: bool = True, clouds: tuple[str, ...] = ("/points",),
              no_fix: tuple[int, ...] = (), tf_static: bool = False, n_spins: int = N_SPINS,
              storage: StoragePlugin = StoragePlugin.SQLITE3) -> Path:  # fmt: skip
    """A ROS 2 bag of the simulated run; the fixes at indices ``no_fix`` have status -1."""
    msgs = [(s.t, topic, "sensor_msgs/msg/PointCloud2", cloud_msg(s)) for s in sim.spins[:n_spins] for topic in clouds]
    msgs += [
        (t, "/fix", "sensor_msgs/msg/NavSatFix", fix_msg(t, p, s, -1 if i in no_fix else 0))
        for i, (t, p, s) in enumerate(zip(sim.t_gnss, sim.lat_lon_h, sim.sigma))
    ]
    if odometry:
        msgs += [(t, "/odom", "nav_msgs/msg/Odometry", odometry_msg(t, T)) for t, T in zip(sim.t_odo, sim.T_odo)]
    if tf_static:
        t0 = sim.spins[0].t
        msgs.append((t0, "/tf_static", "tf2_msgs/msg/TFMessage", tf_static_msg(t0, sim.T_vehicle_lidar)))
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {}
        for _, topic, msgtype, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ROS2)
        for t, topic, msgtype, msg in sorted(msgs, key=lambda m: m[0]):
            writer.write(conns[topic], int(round(t * 1e9)), ROS2.serialize_cdr(msg, msgtype))
    return path


# --- checks ------------------------------------------------------------------------------------


def check_gnss(store: DatasetStore, sim: SimRun, run: str) -> None:
    g = store.read_gnss(run)
    np.testing.assert_allclose(g.t, sim.t_gnss, atol=1e-6)
    np.testing.assert_allclose(store.to_map(g.xyz_local), sim.enh, atol=1e-3, rtol=0)  # 1 mm
    np.testing.assert_allclose(g.sigma, sim.sigma, rtol=1e-9)


def check_spins(store: DatasetStore, sim: SimRun, run: str, *, ring: list[bool] | None = None) -> None:
    reader = store.spins(run)
    assert len(reader) == len(sim.spins)
    np.testing.assert_allclose(reader.timestamps, [s.t for s in sim.spins], atol=1e-6, rtol=0)
    for k, (got, want) in enumerate(zip(reader, sim.spins)):
        assert len(got) == len(want), k
        np.testing.assert_allclose(got.xyz, want.xyz, atol=0.0051, rtol=0)  # the store's 1 cm grid
        np.testing.assert_array_equal(got.intensity, want.intensity)
        if ring is None or ring[k]:
            np.testing.assert_array_equal(got.ring, want.ring)


# --- ROS 2 bag ---------------------------------------------------------------------------------


def test_rosbag_round_trip(tmp_path, sim):
    bag = write_bag(tmp_path / "drive", sim)
    log = read_rosbag(bag, T_vehicle_lidar=sim.T_vehicle_lidar)
    assert log.odometry is not None and len(log.sweeps) == N_SPINS
    imported = write_drive(tmp_path / "store", log, run="r", crs=sim.crs)
    assert (imported.spins, imported.gnss_fixes, imported.dropped_points) == (N_SPINS, len(sim.t_gnss), 0)
    store = DatasetStore.open(tmp_path / "store")
    check_gnss(store, sim, "r")
    odo = store.read_odometry("r")
    np.testing.assert_allclose(odo.t, sim.t_odo, atol=1e-6)
    np.testing.assert_allclose(odo.T_odom_vehicle, sim.T_odo, atol=1e-6, rtol=0)
    check_spins(store, sim, "r")
    np.testing.assert_allclose(store.meta.T_vehicle_lidar, sim.T_vehicle_lidar, atol=1e-12)


def test_rosbag_without_odometry_runs_kiss_icp(tmp_path, sim):
    bag = write_bag(tmp_path / "drive", sim, odometry=False, tf_static=True)
    log = read_rosbag(bag)  # the extrinsic from /tf_static
    np.testing.assert_allclose(log.T_vehicle_lidar, sim.T_vehicle_lidar, atol=1e-9)
    assert log.odometry is None
    imported = write_drive(tmp_path / "store", log, run="r", crs=sim.crs)
    assert imported.odometry_source == "lidar odometry (kiss-icp)"
    odo = DatasetStore.open(tmp_path / "store").read_odometry("r")
    np.testing.assert_allclose(odo.t, [s.t for s in sim.spins], atol=1e-6)
    # truth: the vehicle's motion since the first spin, at every spin
    t_true, T_world = sim.truth
    idx = [int(np.argmin(np.abs(t_true - t))) for t in odo.t]
    T_rel = np.linalg.inv(T_world[idx[0]]) @ T_world[idx]
    distance = np.linalg.norm(np.diff(T_world[idx, :3, 3], axis=0), axis=1).sum()
    err = np.linalg.norm(odo.T_odom_vehicle[:, :3, 3] - T_rel[:, :3, 3], axis=1)
    # kiss-icp drifts ~0.5-1.5 % of the distance on KITTI (its paper); on these spins (from rest, no
    # turn) it stays within 1 % (0.25 m of 26 m): 2 % leaves room for platform differences, and a
    # wrong frame conjugation (the mount's 1 deg yaw and 1.2 m lever arm) errs by ~1 m, ~4 %
    assert err.max() < 0.02 * distance, (err.max(), distance)
    yaw = np.arctan2(odo.T_odom_vehicle[-1, 1, 0], odo.T_odom_vehicle[-1, 0, 0])
    yaw_true = np.arctan2(T_rel[-1, 1, 0], T_rel[-1, 0, 0])
    assert abs(np.degrees(yaw - yaw_true)) < 0.5


def test_rosbag_drops_fixes_without_solution(tmp_path, sim):
    bad = (0, 5, 6)
    log = read_rosbag(write_bag(tmp_path / "drive", sim, no_fix=bad, n_spins=3, odometry=False))
    keep = np.ones(len(sim.t_gnss), dtype=bool)
    keep[list(bad)] = False
    assert log.provenance["gnss_without_fix"] == 3
    np.testing.assert_allclose(log.gnss.t, sim.t_gnss[keep], atol=1e-6)
    np.testing.assert_allclose(log.gnss.sigma, sim.sigma[keep], rtol=1e-9)
    np.testing.assert_allclose(log.gnss.lat_deg, sim.lat_lon_h[keep, 0], rtol=0, atol=1e-12)


def test_rosbag_several_cloud_topics_need_a_choice(tmp_path, sim):
    bag = write_bag(
        tmp_path / "drive", sim, clouds=("/front/points", "/rear/points"), n_spins=2, storage=StoragePlugin.MCAP
    )
    mcap = next(bag.glob("*.mcap"))  # a bare .mcap file reads too
    with pytest.raises(GeoalignError, match=r"/front/points, /rear/points.*--lidar-topic"):
        read_rosbag(mcap)
    log = read_rosbag(mcap, lidar_topic="/rear/points")
    assert log.provenance["topics"]["lidar"] == "/rear/points" and len(log.sweeps) == 2
    with pytest.raises(GeoalignError, match=r"--lidar-topic /side.*/front/points, /rear/points"):
        read_rosbag(mcap, lidar_topic="/side")


def test_ros1_bag(tmp_path, sim):
    store = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "drive.bag"
    with Writer1(path) as writer:
        cloud = writer.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=store)
        fix = writer.add_connection("/gps/fix", "sensor_msgs/msg/NavSatFix", typestore=store)
        msgs = [(s.t, cloud, "sensor_msgs/msg/PointCloud2", cloud_msg(s, store)) for s in sim.spins[:3]]
        msgs += [
            (t, fix, "sensor_msgs/msg/NavSatFix", fix_msg(t, p, s, store=store))
            for t, p, s in zip(sim.t_gnss, sim.lat_lon_h, sim.sigma)
        ]
        for t, conn, msgtype, msg in sorted(msgs, key=lambda m: m[0]):
            writer.write(conn, int(round(t * 1e9)), store.serialize_ros1(msg, msgtype))
    log = read_rosbag(path)
    sweeps = list(log.sweeps)
    assert [len(s.xyz) for s in sweeps] == [len(s.xyz) for s in sim.spins[:3]]
    np.testing.assert_allclose(sweeps[2].xyz, sim.spins[2].xyz, atol=1e-6)
    np.testing.assert_array_equal(sweeps[2].ring, sim.spins[2].ring)
    np.testing.assert_allclose(log.gnss.lon_deg, sim.lat_lon_h[:, 1], atol=1e-12, rtol=0)


def test_pointcloud2_big_endian_padded_rows_and_nan():
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    rec = np.zeros((2, 2), dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("intensity", "u1"), ("pad", "u1", 7)])
    rec["x"], rec["y"], rec["z"] = (xyz[:, i].reshape(2, 2) for i in range(3))
    rec["intensity"] = [[10, 20], [30, 40]]
    rows = b"".join([rec.tobytes()[:64], b"\0" * 8, rec.tobytes()[64:], b"\0" * 8])  # 8 padding bytes a row
    fields = [_ros("sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=1)
              for n, o, d in (("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("intensity", 24, 2))]  # fmt: skip
    msg = _ros("sensor_msgs/msg/PointCloud2", header=_header(1.0, "lidar"), height=2, width=2, fields=fields,
               is_bigendian=True, point_step=32, row_step=72, data=np.frombuffer(rows, np.uint8), is_dense=False)  # fmt: skip
    got, intensity, ring = decode_pointcloud2(msg)
    np.testing.assert_array_equal(got, xyz[[0, 2, 3]])
    np.testing.assert_array_equal(intensity, [10, 30, 40])
    assert ring is None


# --- tables and spin files ---------------------------------------------------------------------


def _write_pcd(path: Path, spin: Spin, *, ascii: bool) -> None:
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\n"
        f"COUNT 1 1 1 1 1\nWIDTH {len(spin)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(spin)}\n"
        f"DATA {'ascii' if ascii else 'binary'}\n"
    )
    rec = np.zeros(len(spin), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("r", "<u2")])
    rec["x"], rec["y"], rec["z"] = spin.xyz.T
    rec["i"], rec["r"] = spin.intensity, spin.ring
    text = "".join(f"{a:.3f} {b:.3f} {c:.3f} {i:.0f} {r}\n" for a, b, c, i, r in rec.tolist())
    path.write_bytes(header.encode() + (text.encode() if ascii else rec.tobytes()))


def _write_ply(path: Path, spin: Spin) -> None:
    rec = np.zeros(len(spin), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"), ("ring", "u1")])
    rec["x"], rec["y"], rec["z"] = spin.xyz.T
    rec["intensity"], rec["ring"] = spin.intensity, spin.ring
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(spin)}\nproperty float x\n"
        "property float y\nproperty float z\nproperty uchar intensity\nproperty uchar ring\nend_header\n"
    )
    path.write_bytes(header.encode() + rec.tobytes())


def _write_las(path: Path, spin: Spin) -> None:
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    header.add_extra_dim(laspy.ExtraBytesParams(name="ring", type=np.uint8))
    las = laspy.LasData(header)
    las.x, las.y, las.z = spin.xyz.astype(np.float64).T
    las.intensity, las.ring = spin.intensity.astype(np.uint16), spin.ring
    las.write(str(path))


def _write_bin(path: Path, spin: Spin) -> None:
    np.column_stack([spin.xyz, spin.intensity / 255.0]).astype("<f4").tofile(path)


WRITERS = {".pcd": lambda p, s: _write_pcd(p, s, ascii=False), ".txt.pcd": lambda p, s: _write_pcd(p, s, ascii=True),
           ".ply": _write_ply, ".las": _write_las, ".laz": _write_las, ".bin": _write_bin}  # fmt: skip
HAS_RING = {".pcd": True, ".txt.pcd": True, ".ply": True, ".las": True, ".laz": True, ".bin": False}


def write_table_folder(folder: Path, sim: SimRun, n_spins: int) -> list[str]:
    """A table drive of the simulated run; spin k in the format ``list(WRITERS)[k % 6]``."""
    (folder / "spins").mkdir(parents=True)
    lines = ["t,lat,lon,height,sigma_e,sigma_n,sigma_u"]
    lines += [",".join(repr(float(v)) for v in (t, *p, *s)) for t, p, s in zip(sim.t_gnss, sim.lat_lon_h, sim.sigma)]
    lines.append(f"{float(sim.t_gnss[-1]) + 0.05!r},,,,1,1,1")  # a fix without a solution
    (folder / "gnss.csv").write_text("\n".join(lines) + "\n")
    write_table(folder / "odometry.parquet", poses_to_columns(sim.t_odo, sim.T_odo))
    kinds = [list(WRITERS)[k % len(WRITERS)] for k in range(n_spins)]
    for spin, kind in zip(sim.spins, kinds):
        name = f"{spin.t:.9f}" + (".pcd" if kind == ".txt.pcd" else kind)
        WRITERS[kind](folder / "spins" / name, spin)
    lidar = {k: getattr(sim.lidar, k) for k in LidarInfo.__dataclass_fields__}
    lidar["elevations_deg"] = list(lidar["elevations_deg"])
    (folder / "rig.yaml").write_text(yaml.safe_dump({"T_vehicle_lidar": sim.T_vehicle_lidar.tolist(), "lidar": lidar}))
    return kinds


def test_table_round_trip(tmp_path, sim):
    kinds = write_table_folder(tmp_path / "drive", sim, n_spins=12)
    log = read_table_drive(tmp_path / "drive")
    assert log.name == "drive" and log.provenance["gnss_without_fix"] == 1 and log.lidar == sim.lidar
    imported = write_drive(tmp_path / "store", log, crs=sim.crs)
    store = DatasetStore.open(tmp_path / "store")
    check_gnss(store, sim, "drive")
    odo = store.read_odometry("drive")
    np.testing.assert_allclose(odo.T_odom_vehicle, sim.T_odo, atol=1e-6, rtol=0)
    short = SimRun(**{**sim.__dict__, "spins": sim.spins[:12]})
    check_spins(store, short, "drive", ring=[HAS_RING[k] for k in kinds])
    np.testing.assert_allclose(store.meta.T_vehicle_lidar, sim.T_vehicle_lidar, atol=1e-12)
    assert imported.odometry_source == "odometry table (odometry.parquet)"


def test_table_spins_listed_in_times_csv(tmp_path, sim):
    folder = tmp_path / "drive"
    write_table_folder(folder, sim, n_spins=3)
    (folder / "odometry.parquet").unlink()
    spins = folder / "spins"
    rows = ["file,t"]
    for k, path in enumerate(sorted(spins.iterdir())):
        path.rename(spins / f"scan{k}{path.suffix}")
        rows.append(f"scan{k}{path.suffix},{float(sim.spins[k].t)!r}")
    (spins / "times.csv").write_text("\n".join(rows) + "\n")
    log = read_table_drive(folder, name="listed")
    assert log.odometry is None and log.name == "listed"
    assert [s.t for s in log.sweeps] == [s.t for s in sim.spins[:3]]


def test_table_errors(tmp_path, sim):
    folder = tmp_path / "drive"
    write_table_folder(folder, sim, n_spins=2)
    (folder / "gnss.csv").unlink()
    with pytest.raises(GeoalignError, match=r"drive: missing gnss\.csv or gnss\.parquet$"):
        read_table_drive(folder)
    (folder / "gnss.csv").write_text("t,lat,lon,height\n1,48,11,500\n2,48,11,500\n")
    with pytest.raises(GeoalignError, match=r"gnss\.csv: needs sigma_e, sigma_n, sigma_u or one sigma"):
        read_table_drive(folder)
    (folder / "gnss.csv").write_text("t,lat,lon,height,sigma\n1,48,11,500,1\n2,48,11,500,1\n")
    (folder / "spins" / "not-a-time.bin").write_bytes(b"")
    with pytest.raises(GeoalignError, match=r"not-a-time\.bin are not timestamps"):
        read_table_drive(folder)


def test_spin_file_errors(tmp_path):
    (tmp_path / "a.pcd").write_bytes(
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\nDATA binary_compressed\n"
    )
    with pytest.raises(GeoalignError, match=r"a\.pcd: PCD 'DATA binary_compressed' is not supported"):
        read_spin_file(tmp_path / "a.pcd")
    (tmp_path / "b.bin").write_bytes(b"\0" * 10)
    with pytest.raises(GeoalignError, match=r"b\.bin: size is not a multiple of 16 bytes"):
        read_spin_file(tmp_path / "b.bin")
