"""ROS bags without ROS: ROS 1 ``.bag`` and ROS 2 (a bag folder with ``metadata.yaml``, or one
``.db3``/``.mcap`` file), read with ``rosbags.highlevel.AnyReader``.

What is read:

- ``sensor_msgs/msg/PointCloud2``: the spins. Fields x, y, z and, when present, intensity and
  ring are decoded by their offset and datatype (``fields``, ``point_step``, ``row_step``,
  ``is_bigendian``); points with a NaN coordinate are dropped. Clouds are taken as delivered, i.e.
  de-skewed to their stamp (or with negligible skew); per-point time fields are not used.
- ``sensor_msgs/msg/NavSatFix``: the GNSS. ``status.status < 0`` (no fix) is dropped; ``altitude``
  is ellipsoidal (as the message defines it). With ``position_covariance_type > 0`` the sigmas are
  the square roots of the ENU covariance's diagonal, else ``DEFAULT_SIGMA_M`` (a standalone
  receiver's 1-sigma).
- ``nav_msgs/msg/Odometry`` (optional): ``pose.pose`` is T_odom_vehicle (``child_frame_id`` taken to
  be the vehicle), re-based so the odom frame is the vehicle at the first pose (docs/frames.md).
  Without an odometry topic the log's odometry is None and ``write_drive`` runs LiDAR odometry.
- ``tf2_msgs/msg/TFMessage`` on ``/tf_static`` (optional): T_vehicle_lidar when it is not given,
  as the chain from the vehicle frame (the odometry's ``child_frame_id``, else ``base_link``) to
  the clouds' ``frame_id``; identity when there is none.

Topics are the ones named, else the only topic of each type (several: an error listing them).
Times are ``header.stamp`` in float64 seconds (a zero stamp falls back to the recording time).
The clouds are read lazily: the bag is opened again whenever the spins are iterated.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import pose_from_xyz_quat
from geoalign.ingest.drive import DriveLog, GnssFixes, LidarSweep, Odometry
from geoalign.ingest.spin_files import UNKNOWN_LIDAR
from geoalign.ingest.table import rigid_transform
from geoalign.io.meta import LidarInfo

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_STATIC = "/tf_static"
VEHICLE_FRAME = "base_link"  # the REP 105 name, when no odometry names the vehicle frame
DEFAULT_SIGMA_M = (2.0, 2.0, 4.0)  # east, north, up: a standalone (non-RTK) receiver
# sensor_msgs/PointField datatypes 1..8
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_CLOUD_FIELDS = ("x", "y", "z", "intensity", "ring")


def read_rosbag(
    path: str | os.PathLike,
    *,
    lidar_topic: str | None = None,
    gnss_topic: str | None = None,
    odometry_topic: str | None = None,
    name: str | None = None,
    T_vehicle_lidar: np.ndarray | None = None,
    lidar: LidarInfo | None = None,
) -> DriveLog:
    """The drive in the bag at ``path`` (what is read: the module docstring)."""
    bag = Path(path)
    with open_bag(bag) as reader:
        cloud = choose_topic(reader, POINTCLOUD2, lidar_topic, option="--lidar-topic", where=bag)
        fix = choose_topic(reader, NAVSATFIX, gnss_topic, option="--gnss-topic", where=bag)
        odo = choose_topic(reader, ODOMETRY, odometry_topic, option="--odometry-topic", where=bag, required=False)
        assert cloud is not None and fix is not None
        gnss, dropped = read_gnss(reader, fix, bag)
        odometry, vehicle = read_odometry(reader, odo, bag) if odo else (None, VEHICLE_FRAME)
        n_clouds = sum(c.msgcount for c in reader.connections if c.topic == cloud)
        T, T_source = _extrinsic(reader, T_vehicle_lidar, cloud, vehicle, bag)
    topics = {"lidar": cloud, "gnss": fix} | ({"odometry": odo} if odo else {})
    provenance: dict[str, Any] = {"format": "rosbag", "source": str(bag.resolve()), "topics": topics}
    provenance |= {"gnss_without_fix": dropped, "T_vehicle_lidar": T_source}
    sweeps = BagSweeps(bag, cloud, n_clouds)
    return DriveLog(name or bag.stem, gnss, odometry, sweeps, T, lidar or UNKNOWN_LIDAR, provenance)


def _extrinsic(reader: Any, given: np.ndarray | None, cloud: str, vehicle: str, bag: Path) -> tuple[np.ndarray, str]:
    """T_vehicle_lidar (given, else from /tf_static, else identity) and where it came from."""
    if given is not None:
        return rigid_transform(given, f"{bag}: T_vehicle_lidar"), "given"
    T = static_extrinsic(reader, cloud, vehicle)
    if T is None:
        return np.eye(4), f"identity (none given, no {TF_STATIC} chain {vehicle} -> the clouds' frame)"
    return T, f"{TF_STATIC}: {vehicle} -> the clouds' frame"


@contextmanager
def open_bag(bag: Path) -> Iterator[Any]:
    """An open ``AnyReader`` on ``bag``; its failures become one GeoalignError naming the bag."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not bag.exists():
        raise GeoalignError(f"ROS bag not found: {bag}")
    # a bare .db3 may carry no message definitions: fall back to the standard ROS 2 types
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        raise GeoalignError(f"{bag}: not a readable ROS bag ({exc})") from exc
    try:
        yield reader
    finally:
        reader.close()


def choose_topic(
    reader: Any, msgtype: str, topic: str | None, *, option: str, where: Path, required: bool = True
) -> str | None:
    """The named topic (checked to carry ``msgtype``), else the only topic that does."""
    of_type = sorted(t for t, info in reader.topics.items() if info.msgtype == msgtype)
    if topic is not None:
        if topic not in of_type:
            have = ", ".join(of_type) or "none"
            raise GeoalignError(f"{where}: {option} {topic}: no {msgtype} topic of that name (the bag has: {have})")
        return topic
    if len(of_type) > 1:
        raise GeoalignError(f"{where}: several {msgtype} topics ({', '.join(of_type)}); choose one with {option}")
    if not of_type and required:
        raise GeoalignError(f"{where}: no {msgtype} topic in the bag")
    return of_type[0] if of_type else None


def _messages(reader: Any, topic: str) -> Iterator[tuple[int, Any]]:
    """(recording time ns, message) of ``topic`` in recording order."""
    connections = [c for c in reader.connections if c.topic == topic]
    for connection, t_ns, raw in reader.messages(connections=connections):
        yield t_ns, reader.deserialize(raw, connection.msgtype)


def stamp_s(msg: Any, t_record_ns: int) -> float:
    """``header.stamp`` in seconds; a zero stamp (a driver that sets none) is the recording time."""
    sec, nsec = int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)
    return sec + nsec * 1e-9 if sec or nsec else t_record_ns * 1e-9


def _time_order(t: np.ndarray) -> np.ndarray:
    """Indices that sort ``t``, keeping the first of equal times (the fix sequence must increase)."""
    order = np.argsort(t, kind="stable")
    keep = np.concatenate([[True], np.diff(t[order]) > 0]) if len(t) else np.zeros(0, dtype=bool)
    return order[keep]


def read_gnss(reader: Any, topic: str, bag: Path) -> tuple[GnssFixes, int]:
    """The fixes of a NavSatFix topic and how many were left out (no fix, NaN)."""
    rows, dropped = [], 0
    for t_ns, msg in _messages(reader, topic):
        row = [stamp_s(msg, t_ns), msg.latitude, msg.longitude, msg.altitude, *navsat_sigma(msg)]
        if int(msg.status.status) < 0 or not np.isfinite(row).all():
            dropped += 1
            continue
        rows.append(row)
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 7)[_time_order(np.asarray([r[0] for r in rows]))]
    try:
        return GnssFixes(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:7]), dropped
    except GeoalignError as exc:
        raise GeoalignError(f"{bag}: {topic}: {exc}") from exc


def navsat_sigma(msg: Any) -> tuple[float, float, float]:
    """East, north, up 1-sigma (m) of a NavSatFix: its covariance's diagonal, else the default."""
    if int(msg.position_covariance_type) <= 0:
        return DEFAULT_SIGMA_M
    var = np.asarray(msg.position_covariance, dtype=np.float64)[[0, 4, 8]]
    ok = np.isfinite(var) & (var > 0)
    sigma = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), DEFAULT_SIGMA_M)
    return float(sigma[0]), float(sigma[1]), float(sigma[2])


def read_odometry(reader: Any, topic: str, bag: Path) -> tuple[Odometry, str]:
    """T_odom_vehicle of an Odometry topic (re-based to its first pose) and its child frame."""
    t, xyz, quat, child = [], [], [], VEHICLE_FRAME
    for t_ns, msg in _messages(reader, topic):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        t.append(stamp_s(msg, t_ns))
        xyz.append((p.x, p.y, p.z))
        quat.append((q.x, q.y, q.z, q.w))
        child = msg.child_frame_id or child
    q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    good = np.isfinite(q).all(axis=1) & np.isfinite(np.asarray(xyz)).all(axis=1) & (norm > 0.5)
    order = _time_order(np.asarray(t)[good])
    T = pose_from_xyz_quat(np.asarray(xyz)[good][order], (q[good] / norm[good, None])[order])
    try:
        T = np.linalg.inv(T[0]) @ T if len(T) else T
        return Odometry(np.asarray(t)[good][order], T, f"nav_msgs/Odometry ({topic})"), child
    except GeoalignError as exc:
        raise GeoalignError(f"{bag}: {topic}: {exc}") from exc


def static_extrinsic(reader: Any, cloud_topic: str, vehicle: str) -> np.ndarray | None:
    """T_vehicle_lidar from /tf_static: the chain from ``vehicle`` to the first cloud's frame."""
    if TF_STATIC not in reader.topics:
        return None
    cloud_frame = next((msg.header.frame_id for _, msg in _messages(reader, cloud_topic)), None)
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for _, msg in _messages(reader, TF_STATIC):
        for tf in msg.transforms:
            tr, q = tf.transform.translation, tf.transform.rotation
            T = pose_from_xyz_quat(np.array([tr.x, tr.y, tr.z]), np.array([q.x, q.y, q.z, q.w]))[0]
            parent, child = tf.header.frame_id.strip("/"), tf.child_frame_id.strip("/")
            edges.setdefault(parent, []).append((child, T))
            edges.setdefault(child, []).append((parent, np.linalg.inv(T)))
    return _chain(edges, vehicle.strip("/"), (cloud_frame or "").strip("/"))


def _chain(edges: dict[str, list[tuple[str, np.ndarray]]], start: str, goal: str) -> np.ndarray | None:
    """T_start_goal through the frame graph ``edges`` (breadth first), None when unconnected."""
    found = {start: np.eye(4)}
    queue = [start]
    while queue:
        frame = queue.pop(0)
        for child, T in edges.get(frame, []):
            if child not in found:
                found[child] = found[frame] @ T
                queue.append(child)
    return found.get(goal) if goal != start else np.eye(4)


def _cloud_dtype(msg: Any) -> np.dtype:
    """The record type of a PointCloud2's points, with the fields of ``_CLOUD_FIELDS`` it has."""
    fields = {f.name: f for f in msg.fields if f.name in _CLOUD_FIELDS}
    missing = [k for k in "xyz" if k not in fields]
    if missing:
        raise GeoalignError(f"PointCloud2 without field(s) {', '.join(missing)}")
    unknown = [f.name for f in fields.values() if f.datatype not in _FIELD_TYPES]
    if unknown:
        raise GeoalignError(f"PointCloud2 field(s) {', '.join(unknown)} have an unknown datatype")
    order = ">" if msg.is_bigendian else "<"
    spec = {
        "names": list(fields),
        "formats": [order + _FIELD_TYPES[f.datatype] for f in fields.values()],
        "offsets": [int(f.offset) for f in fields.values()],
        "itemsize": int(msg.point_step),
    }
    try:
        return np.dtype(spec)  # type: ignore[call-overload]
    except ValueError as exc:  # a field beyond point_step
        raise GeoalignError(f"PointCloud2 fields do not fit its point_step {msg.point_step} ({exc})") from exc


def decode_pointcloud2(msg: Any) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """xyz (M,3) float64, intensity and ring (M,) or None of a PointCloud2; NaN points dropped."""
    dtype = _cloud_dtype(msg)
    width, height, step = int(msg.width), int(msg.height), int(msg.point_step)
    row_step = max(int(msg.row_step), width * step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if height and data.size < (height - 1) * row_step + width * step:
        raise GeoalignError(f"PointCloud2 data has {data.size} bytes, too few for {height} x {width} points")
    # rows may be padded beyond width * point_step: cut each row, then view the records
    rows = np.lib.stride_tricks.as_strided(data, (height, width * step), (row_step, 1))
    rec = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    xyz = np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float64)
    keep = np.isfinite(xyz).all(axis=1)
    names = dtype.names or ()
    intensity = np.asarray(rec["intensity"], dtype=np.float32)[keep] if "intensity" in names else None
    ring = np.asarray(rec["ring"])[keep] if "ring" in names else None
    return xyz[keep], intensity, ring


class BagSweeps:
    """The PointCloud2 messages of one topic as sweeps; the bag is opened on every iteration."""

    def __init__(self, bag: Path, topic: str, count: int) -> None:
        self.bag, self.topic, self.count = bag, topic, count

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[LidarSweep]:
        with open_bag(self.bag) as reader:
            t_prev = -np.inf
            for k, (t_ns, msg) in enumerate(_messages(reader, self.topic)):
                t = stamp_s(msg, t_ns)
                if not t > t_prev:
                    raise GeoalignError(
                        f"{self.bag}: {self.topic}: cloud {k} (stamp {t:.6f}) is not after the one before "
                        f"({t_prev:.6f}); the clouds must be recorded in stamp order"
                    )
                try:
                    xyz, intensity, ring = decode_pointcloud2(msg)
                except GeoalignError as exc:
                    raise GeoalignError(f"{self.bag}: {self.topic}: cloud {k}: {exc}") from exc
                t_prev = t
                yield LidarSweep(t, xyz, intensity, ring)
