"""Argoverse 2 sensor logs as a ``DriveLog``.

A log folder (``<log id>/``) holds ``city_SE3_egovehicle.feather`` (ego poses, ~200 Hz:
timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m), ``calibration/egovehicle_SE3_sensor.feather``
and ``sensors/lidar/<timestamp_ns>.feather`` (x, y, z float16 m, intensity uint8, laser_number
0-63, offset_ns int32). What the files hold (av2-api docs, and checks on log 7fab2350):

- The "city" frame is UTM (the city's zone, WGS84) minus the UTM coordinates of a per-city
  origin given as lat/lon (``CITY_ORIGINS``). Its z has no published datum (66.9 m in Pittsburgh,
  whose streets lie 220-370 m above sea level): heights go on as city z, flagged in provenance.
- AV2 has no GNSS. The fixes made here are the city poses converted to WGS84 and thinned to
  10 Hz: map-aligned localisation, far better than a receiver (``SIGMA_M``), not raw GNSS.
- Sweeps are the two stacked VLP-32C (up_lidar lasers 0-31, down_lidar 32-63, mounted upside
  down and turned 11.6 deg in yaw) merged in the egovehicle frame (x forward, y left, z up) and
  already ego-motion-compensated to the sweep timestamp, the file name, which is the start of
  the sweep: ``offset_ns`` (2.7-106 ms here) is each return's firing time after it, for
  information only. So ``T_vehicle_lidar`` is the identity and the points go on as they are.
- Timestamps are anonymised ns (~3.16e17, early 1980): kept as float64 seconds. Poses 1-10 ns
  apart (314 pairs in log 7fab2350, the same pose twice) are merged: float64 cannot tell them apart.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyproj
from scipy.spatial.transform import Rotation

from geoalign.errors import GeoalignError
from geoalign.geometry import invert
from geoalign.ingest.drive import DriveLog, GnssFixes, LidarSweep, Odometry
from geoalign.io.meta import LidarInfo

# (lat, lon) of each city's origin and its UTM zone (north), from the av2-api's UTM helpers.
CITY_ORIGINS: dict[str, tuple[float, float, int]] = {
    "ATX": (30.27464237939507, -97.7404457407424, 14),  # Austin
    "DTW": (42.29993066912924, -83.17555750783717, 17),  # Detroit
    "MIA": (25.77452579915163, -80.19656914449405, 17),  # Miami
    "PAO": (37.416065, -122.13571963362166, 10),  # Palo Alto
    "PIT": (40.44177902989321, -80.01294377242584, 17),  # Pittsburgh
    "WDC": (38.889377, -77.0355047439081, 18),  # Washington DC
}
SIGMA_M = (0.05, 0.05, 0.10)  # E, N, U 1-sigma of the map-aligned poses taken as fixes
FIX_RATE_HZ = 10.0
DUPLICATE_NS = 1000  # poses closer than 1 us are one pose (the 200 Hz poses are 5 ms apart)
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
SWEEP_COLUMNS = ("x", "y", "z", "intensity", "laser_number")

# VLP-32C elevations by AV2 laser_number (0-31 up_lidar, 32-63 down_lidar), each in its own
# sensor's frame: the data-sheet angles, matched to the lasers by their measured elevation in
# log 7fab2350 (every laser within 0.01 deg). In the ego frame the down lidar's are mirrored
# (it is mounted upside down).
VLP32C_ELEVATIONS_DEG = tuple(
    float(v)
    for v in """7.0 -1.667 1.667 -0.667 15.0 -0.333 3.333 0.667 1.333 0.0 1.0 2.333 0.333 -1.0 4.667 10.333
    -6.148 -15.639 -3.0 -2.0 -4.0 -8.843 -4.667 -3.333 -2.667 -5.333 -1.333 -7.254 -3.667 -11.31 -2.333 -25.0""".split()
)
AV2_LIDAR = LidarInfo(
    model="2x Velodyne VLP-32C (AV2 up_lidar 0-31 + down_lidar 32-63)",
    channels=64,
    elevations_deg=VLP32C_ELEVATIONS_DEG * 2,
    rate_hz=10.0,
    azimuth_resolution_deg=0.2,
    max_range_m=200.0,
    range_noise_m=0.03,
)

_CITY_IN_NAME = re.compile(r"(?:^|_)([A-Z]{3})(?:_city_\d+)?(?:\.[a-z]+)?$")


def read_feather_columns(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a feather file as numpy arrays."""
    try:
        table = feather.read_table(path, columns=list(columns))
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        raise GeoalignError(f"{path}: cannot read the columns {', '.join(columns)} ({exc})") from exc
    return {c: table[c].to_numpy() for c in columns}


def city_of(log_dir: Path) -> str:
    """The city code from the map file names ('..____PIT_city_47896.json') or a folder name ('.._PIT')."""
    names = [p.stem for p in sorted((log_dir / "map").glob("*"))] + [log_dir.name, log_dir.parent.name]
    for name in names:
        m = _CITY_IN_NAME.search(name)
        if m and m.group(1) in CITY_ORIGINS:
            return m.group(1)
    raise GeoalignError(
        f"{log_dir}: cannot tell the AV2 city from the map files or folder names; pass city= "
        f"(one of {', '.join(CITY_ORIGINS)})"
    )


def city_origin_utm(city: str) -> tuple[str, float, float]:
    """(UTM CRS, easting, northing) of a city's origin."""
    if city not in CITY_ORIGINS:
        raise GeoalignError(f"unknown AV2 city {city!r}: its origin is not known (known: {', '.join(CITY_ORIGINS)})")
    lat, lon, zone = CITY_ORIGINS[city]
    crs = f"EPSG:{32600 + zone}"
    e, n = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(lon, lat)
    return crs, float(e), float(n)


def ns_to_s(ns: np.ndarray | int) -> np.ndarray:
    """Integer ns as float64 s, whole seconds and the rest apart (one rounding, not two)."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // 10**9).astype(np.float64) + (ns % 10**9).astype(np.float64) * 1e-9


def read_city_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) float64 s and ``T_city_ego`` (N, 4, 4), one pose per distinct float64 time."""
    c = read_feather_columns(path, POSE_COLUMNS)
    if not all(np.isfinite(c[k]).all() for k in POSE_COLUMNS[1:]):
        raise GeoalignError(f"{path}: ego poses contain NaN/inf values")
    order = np.argsort(c["timestamp_ns"], kind="stable")
    # the same pose logged twice 1-10 ns apart: below float64's 60 ns at 3e8 s, so merged
    keep = np.concatenate([[True], np.diff(c["timestamp_ns"][order]) >= DUPLICATE_NS])
    idx = order[keep]
    if len(idx) < 2:
        raise GeoalignError(f"{path}: need at least 2 ego poses, got {len(idx)}")
    T = np.tile(np.eye(4), (len(idx), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(np.column_stack([c[k][idx] for k in ("qx", "qy", "qz", "qw")])).as_matrix()
    T[:, :3, 3] = np.column_stack([c["tx_m"][idx], c["ty_m"][idx], c["tz_m"][idx]])
    return ns_to_s(c["timestamp_ns"][idx]), T


def thin(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the first sample in each 1/rate_hz bin from t[0]."""
    bins = np.floor((t - t[0]) * rate_hz + 1e-9).astype(np.int64)
    return np.flatnonzero(np.concatenate([[True], np.diff(bins) > 0]))


def city_fixes(t: np.ndarray, T_city_ego: np.ndarray, city: str) -> GnssFixes:
    """GNSS-like fixes: the ego positions (city + origin = UTM) in WGS84, at ``FIX_RATE_HZ``."""
    crs, e0, n0 = city_origin_utm(city)
    idx = thin(t, FIX_RATE_HZ)
    xyz = T_city_ego[idx, :3, 3]
    lon, lat = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(xyz[:, 0] + e0, xyz[:, 1] + n0)
    sigma = np.tile(np.array(SIGMA_M), (len(idx), 1))
    return GnssFixes(t=t[idx], lat_deg=np.asarray(lat), lon_deg=np.asarray(lon), height_m=xyz[:, 2], sigma=sigma)


class Av2Sweeps:
    """The log's LiDAR sweeps (ego frame, motion-compensated), read one by one when iterated."""

    def __init__(self, paths: list[Path]) -> None:
        self.paths = paths

    @property
    def times(self) -> np.ndarray:
        """Sweep timestamps (s): the file names, the start of each sweep."""
        return ns_to_s(np.array([int(p.stem) for p in self.paths], dtype=np.int64))

    def __len__(self) -> int:
        return len(self.paths)

    def __iter__(self) -> Iterator[LidarSweep]:
        for path in self.paths:
            yield read_sweep(path)


def read_sweep(path: Path) -> LidarSweep:
    """One sweep file: float16 ego-frame points as float64, intensity, laser_number as ring."""
    c = read_feather_columns(path, SWEEP_COLUMNS)
    xyz = np.column_stack([c["x"], c["y"], c["z"]]).astype(np.float64)
    if c["laser_number"].size and c["laser_number"].max() > 63:
        raise GeoalignError(f"{path}: laser_number above 63 (AV2 has 2x32 lasers)")
    return LidarSweep(
        t=float(ns_to_s(int(path.stem))),
        xyz=xyz,
        intensity=c["intensity"].astype(np.uint8),
        ring=c["laser_number"].astype(np.uint8),
    )


def sweep_paths(log_dir: Path) -> list[Path]:
    """sensors/lidar/<timestamp_ns>.feather in time order."""
    folder = log_dir / "sensors" / "lidar"
    paths = [p for p in folder.glob("*.feather") if p.stem.isdigit()]
    if not paths:
        raise GeoalignError(f"{folder}: no <timestamp_ns>.feather LiDAR sweeps")
    return sorted(paths, key=lambda p: int(p.stem))


def lidar_extrinsics(log_dir: Path) -> dict[str, list[list[float]]]:
    """``T_ego_sensor`` of up_lidar and down_lidar (for provenance: the sweeps are in the ego frame)."""
    path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    if not path.is_file():
        return {}
    c = read_feather_columns(path, ("sensor_name",) + POSE_COLUMNS[1:])
    out = {}
    for i, name in enumerate(c["sensor_name"]):
        if name in ("up_lidar", "down_lidar"):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([c["qx"][i], c["qy"][i], c["qz"][i], c["qw"][i]]).as_matrix()
            T[:3, 3] = [c["tx_m"][i], c["ty_m"][i], c["tz_m"][i]]
            out[name] = np.round(T, 9).tolist()
    return out


def read_av2(path: str | Path, *, city: str | None = None) -> DriveLog:
    """One AV2 sensor log folder: fixes and odometry from the city poses, the sweeps as they are."""
    log_dir = Path(path)
    pose_file = log_dir / "city_SE3_egovehicle.feather"
    if not pose_file.is_file():
        raise GeoalignError(f"{log_dir}: not an AV2 log folder (no city_SE3_egovehicle.feather)")
    city = city or city_of(log_dir)
    t, T_city_ego = read_city_poses(pose_file)
    paths = sweep_paths(log_dir)
    odometry = Odometry(t=t, T_odom_vehicle=invert(T_city_ego[0]) @ T_city_ego, source="av2 city poses")
    crs, e0, n0 = city_origin_utm(city)
    provenance = {
        "format": "av2 sensor log",
        "source": str(log_dir),
        "city": city,
        "city_crs": crs,
        "city_origin_utm": [e0, n0],
        "poses": len(t),
        "gnss": f"not GNSS: the map-aligned city poses in WGS84 at {FIX_RATE_HZ:g} Hz, sigma {list(SIGMA_M)} m",
        "height": "city z (AV2 publishes no vertical datum for it), not ellipsoidal",
        "sweeps": "ego frame, motion-compensated to the file's timestamp (the sweep start); offset_ns not used",
        "lidar_extrinsics": lidar_extrinsics(log_dir),
    }
    return DriveLog(
        name=log_dir.name,
        gnss=city_fixes(t, T_city_ego, city),
        odometry=odometry,
        sweeps=Av2Sweeps(paths),
        T_vehicle_lidar=np.eye(4),
        lidar=AV2_LIDAR,
        provenance=provenance,
    )
