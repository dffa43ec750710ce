"""KITTI raw drives (the "sync" layout) as a ``DriveLog``.

Layout: ``<date>/calib_imu_to_velo.txt`` and ``<date>/<date>_drive_XXXX_sync/`` holding
``oxts/{timestamps.txt,data/*.txt}`` and ``velodyne_points/{timestamps*.txt,data/*.bin}``; line
``i`` of a timestamp file (0-based) belongs to ``data/<i:010d>.*``.

What the files hold (KITTI raw devkit readme, dataformat.txt, and this module's checks on
2011_09_26_drive_0009):

- Stamps: civil time with 9 fractional digits, written by the recording PC; parsed exactly as
  written and read as UTC (no time-zone shift: all streams share the clock). A blank line is a
  frame the sensor dropped.
- OXTS RT3003 (30 fields a row): lat/lon in WGS84 degrees; ``alt`` is metres above mean sea level
  (114.5 m at Karlsruhe, whose ground lies ~115 m above sea level; the ellipsoidal height would be
  ~48 m more). No geoid grid is at hand, so ``alt`` goes into ``height_m`` as given and the
  provenance says so. ``pos_accuracy`` is the horizontal 1-sigma in m (dataformat.txt calls it a
  velocity accuracy: a typo). Rows with ``posmode = -1`` (all three modes -1, 14-digit values) are
  the synchroniser's interpolated fill for missing samples, not measurements.
- Frames: the readme's "GPS/IMU: x forward, y right, z down" is wrong for these files:
  calib_imu_to_velo's rotation is ~identity, so the IMU frame is x forward, y left, z up like the
  Velodyne's, and R|T maps IMU points into the Velodyne frame (readme), i.e. it is T_velo_imu.
- Velodyne HDL-64E spins are raw (not motion-compensated). ``timestamps_start``/``_end`` bracket
  the revolution and ``timestamps.txt`` is their midpoint (within 0.24 us on every spin), the
  moment the lasers face forward and trigger the cameras (readme), so the seam is at the back
  (drive 0009 has too little structure straight ahead or behind to see it in the points). The
  head turns clockwise seen from above, as Velodyne heads do (AV2's per-point times show it on
  the VLP-32C; on KITTI a clockwise de-skew makes spins 0.4-1.2 s apart agree best, a
  counter-clockwise one worse than none). Each .bin row is x, y, z, reflectance (0..1), float32,
  grouped by laser from the top one down, each laser's points in counter-clockwise azimuth order
  from +x (not in time order).
"""

from __future__ import annotations

import calendar
import datetime
import re
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import invert
from geoalign.ingest.deskew import azimuth_times, deskew, se3_exp, sensor_twist
from geoalign.ingest.drive import DriveLog, GnssFixes, LidarSweep, Odometry
from geoalign.ingest.spin_files import read_velodyne_bin
from geoalign.io.meta import LidarInfo

# HDL-64E S2: an upper block of 32 lasers at 1/3 deg from +2 deg and a lower block of 32 at 1/2
# deg from -8.83 deg (data sheet: 26.8 deg field of view; the lasers of drive 0009 measure 0.33
# and 0.50 deg apart). Ring 0 is the top laser, the order of the .bin files.
HDL64E_ELEVATIONS_DEG = tuple(
    [round(2.0 - k / 3.0, 3) for k in range(32)] + [round(-8.83 - 0.5 * k, 3) for k in range(32)]
)
HDL64E = LidarInfo(
    model="Velodyne HDL-64E S2 (KITTI)",
    channels=64,
    elevations_deg=HDL64E_ELEVATIONS_DEG,
    rate_hz=10.0,
    azimuth_resolution_deg=0.09,
    max_range_m=120.0,
    range_noise_m=0.02,
)
SPIN_PERIOD_S = 0.1  # nominal revolution, when timestamps_start/_end are missing

OXTS_FIELDS = 30
_VF, _WF, _POS_ACC, _NAVSTAT, _POSMODE = 8, 20, 23, 25, 27  # columns of vf, wf, pos_accuracy, ...
NAVSTAT_LOCKED = 4  # OXTS NCOM navigation status 4: the INS solution is locked (valid)
# OXTS NCOM position modes without a position: 0 none, 1 search, 10 no data, 11 blanked,
# 19 not recognised; -1 is KITTI's fill. 2 Doppler, 3 SPS, 4 differential, 5 RTK float,
# 6 RTK integer, 7+ WAAS/OmniSTAR/post-processed are solutions.
NO_SOLUTION_POSMODES = frozenset({-1, 0, 1, 10, 11, 19})
FILL_POSMODE = -1
VERTICAL_SIGMA_FACTOR = 2.0  # GNSS height error is typically ~2x the horizontal (no satellites below)

_STAMP_RE = re.compile(r"^(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")
_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")


def parse_stamp(text: str, *, where: str = "timestamp") -> float | None:
    """Seconds since 1970 (float64, as UTC) of 'YYYY-MM-DD HH:MM:SS.fffffffff'; None for a blank line.
    The fraction is read as an integer, so the result is the stamp correctly rounded to float64."""
    text = text.strip()
    if not text:
        return None
    m = _STAMP_RE.match(text)
    if m is None:
        raise GeoalignError(f"{where}: {text!r} is not a 'YYYY-MM-DD HH:MM:SS.fffffffff' timestamp")
    year, month, day, hour, minute, second = (int(v) for v in m.groups()[:6])
    try:
        datetime.datetime(year, month, day, hour, minute, second)  # rejects 2011-02-30 and the like
    except ValueError as exc:
        raise GeoalignError(f"{where}: {text!r} is not a valid date/time ({exc})") from exc
    seconds = calendar.timegm((year, month, day, hour, minute, second, 0, 0, 0))
    digits = m.group(7) or "0"
    ns = int(digits.ljust(9, "0"))
    return float(Fraction(seconds * 10**9 + ns, 10**9))


def read_stamps(path: Path) -> list[float | None]:
    """One entry per line of a KITTI timestamp file, None for blank lines (dropped frames)."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise GeoalignError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    return [parse_stamp(line, where=f"{path} line {i + 1}") for i, line in enumerate(lines)]


@dataclass(frozen=True)
class Oxts:
    """The OXTS rows with a stamp, in time order: ``rows`` (N, 30) as in dataformat.txt."""

    t: np.ndarray
    rows: np.ndarray
    index: np.ndarray  # frame number of each row
    folder: Path  # the oxts folder, for messages


def read_oxts(drive_dir: Path) -> Oxts:
    """oxts/timestamps.txt and oxts/data/*.txt; frames without a stamp are left out."""
    folder = drive_dir / "oxts"
    stamps = read_stamps(folder / "timestamps.txt")
    t, rows, index = [], [], []
    for i, ti in enumerate(stamps):
        if ti is None:
            continue
        path = folder / "data" / f"{i:010d}.txt"
        try:
            values = [float(v) for v in path.read_text().split()]
        except (OSError, ValueError) as exc:
            raise GeoalignError(f"{path}: cannot read the OXTS row ({exc})") from exc
        if len(values) != OXTS_FIELDS:
            raise GeoalignError(f"{path}: expected {OXTS_FIELDS} OXTS values, got {len(values)}")
        t.append(ti)
        rows.append(values)
        index.append(i)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise GeoalignError(f"{folder / 'timestamps.txt'}: timestamps are not strictly increasing")
    return Oxts(np.array(t), np.array(rows).reshape(-1, OXTS_FIELDS), np.array(index, dtype=int), folder)


def oxts_gnss(oxts: Oxts) -> GnssFixes:
    """Fixes with an INS solution and a GNSS position; sigma = pos_accuracy (E, N) and 2x it (up)."""
    r = oxts.rows
    ok = (r[:, _NAVSTAT] == NAVSTAT_LOCKED) & ~np.isin(r[:, _POSMODE], list(NO_SOLUTION_POSMODES))
    ok &= r[:, _POS_ACC] > 0
    acc = r[ok, _POS_ACC]
    sigma = np.column_stack([acc, acc, VERTICAL_SIGMA_FACTOR * acc])
    return GnssFixes(t=oxts.t[ok], lat_deg=r[ok, 0], lon_deg=r[ok, 1], height_m=r[ok, 2], sigma=sigma)


def oxts_odometry(oxts: Oxts, *, cover: tuple[float, float] | None = None) -> Odometry:
    """``T_odom_vehicle`` integrated from the OXTS velocities (vf, vl, vu) and rates (wf, wl, wu),
    taken as the body twist; each step uses the mean twist of its two ends. Fill rows and rows
    without a locked INS are left out (the step across them interpolates, as the fill did).
    ``cover``: extend with the end twists (a few ms, constant) so these times lie inside."""
    r = oxts.rows
    keep = (r[:, _NAVSTAT] == NAVSTAT_LOCKED) & (r[:, _POSMODE] != FILL_POSMODE)
    t = oxts.t[keep]
    twist = np.column_stack([r[keep, _WF : _WF + 3], r[keep, _VF : _VF + 3]])
    if len(t) < 2:
        raise GeoalignError(f"{oxts.folder}: only {len(t)} OXTS row(s) with a locked INS; need 2 to integrate odometry")
    steps = se3_exp(0.5 * (twist[1:] + twist[:-1]) * np.diff(t)[:, None])
    T = [np.eye(4)]
    for step in steps:
        T.append(T[-1] @ step)
    poses = np.array(T)
    if cover is not None:
        t, poses = _extend(t, poses, twist, cover)
    poses = invert(poses[0]) @ poses  # the odom frame is the vehicle frame at the first sample
    return Odometry(t=t, T_odom_vehicle=poses, source="oxts velocities and rates")


def _extend(
    t: np.ndarray, T: np.ndarray, twist: np.ndarray, cover: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Prepend/append one pose at ``cover`` ends outside ``t``, moved by the end twist."""
    lo, hi = cover
    if lo < t[0]:
        T = np.concatenate([(T[0] @ se3_exp((lo - t[0]) * twist[0]))[None], T])
        t = np.concatenate([[lo], t])
    if hi > t[-1]:
        T = np.concatenate([T, (T[-1] @ se3_exp((hi - t[-1]) * twist[-1]))[None]])
        t = np.concatenate([t, [hi]])
    return t, T


def read_imu_to_velo(path: Path) -> np.ndarray:
    """``T_velo_imu`` (4, 4) from calib_imu_to_velo.txt (R: 9 values row by row, T: 3)."""
    try:
        entries = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
        R = np.array([float(v) for v in entries["R"].split()]).reshape(3, 3)
        t = np.array([float(v) for v in entries["T"].split()]).reshape(3)
    except OSError as exc:
        raise GeoalignError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except (KeyError, ValueError) as exc:
        raise GeoalignError(f"{path}: expected 'R:' with 9 numbers and 'T:' with 3 ({exc})") from exc
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise GeoalignError(f"{path}: R is not a rotation matrix")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def ring_of(xyz: np.ndarray, channels: int = 64) -> np.ndarray | None:
    """The laser of each point from the .bin order: a laser's points run 0 -> 360 deg of azimuth,
    so the next laser starts where the azimuth falls back by more than half a turn. None when the
    spin does not split into ``channels`` lasers."""
    az = np.arctan2(xyz[:, 1], xyz[:, 0]) % (2.0 * np.pi)
    ring = np.concatenate([[0], np.cumsum(np.diff(az) < -np.pi)])
    return ring.astype(np.uint8) if len(ring) and ring[-1] == channels - 1 else None


@dataclass(frozen=True)
class KittiFrame:
    """One Velodyne spin on disk: its frame number, .bin file, stamp and revolution time."""

    index: int
    path: Path
    t: float  # reference stamp: lasers facing forward, mid-revolution
    period_s: float


class KittiSweeps:
    """The drive's Velodyne spins, read and de-skewed to their stamps one by one when iterated."""

    def __init__(self, frames: list[KittiFrame], odometry: Odometry, T_vehicle_lidar: np.ndarray) -> None:
        self.frames = frames
        self.odometry = odometry
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=np.float64)

    @property
    def indices(self) -> list[int]:
        """The KITTI frame number of each spin."""
        return [f.index for f in self.frames]

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[LidarSweep]:
        for frame in self.frames:
            yield self.read(frame)

    def read(self, frame: KittiFrame) -> LidarSweep:
        points = read_velodyne_bin(frame.path)
        xyz = points[:, :3].astype(np.float64)
        t_point = azimuth_times(xyz, t_ref=frame.t, period_s=frame.period_s, clockwise=True)
        twist = sensor_twist(self.odometry, frame.t, self.T_vehicle_lidar, span_s=frame.period_s)
        intensity = np.clip(np.rint(points[:, 3] * 255.0), 0, 255).astype(np.uint8)
        return LidarSweep(t=frame.t, xyz=deskew(xyz, t_point, frame.t, twist), intensity=intensity, ring=ring_of(xyz))


def velodyne_frames(drive_dir: Path) -> tuple[list[KittiFrame], dict[str, int]]:
    """Spins with a stamp and a .bin; the counts of what was left out."""
    folder = drive_dir / "velodyne_points"
    mid = read_stamps(folder / "timestamps.txt")
    start, end = (_optional_stamps(folder / f"timestamps_{s}.txt", len(mid)) for s in ("start", "end"))
    frames, blank, missing = [], 0, 0
    for i, t in enumerate(mid):
        path = folder / "data" / f"{i:010d}.bin"
        if t is None:
            blank += 1
            continue
        if not path.is_file():
            missing += 1
            continue
        s, e = start[i], end[i]
        period = e - s if s is not None and e is not None and 0.05 < e - s < 0.2 else SPIN_PERIOD_S
        frames.append(KittiFrame(i, path, t, period))
    return frames, {"stamps": len(mid), "blank_stamps": blank, "stamps_without_bin": missing, "spins": len(frames)}


def _optional_stamps(path: Path, n: int) -> list[float | None]:
    stamps = read_stamps(path) if path.is_file() else []
    return (stamps + [None] * n)[:n]


def _drive_names(folder: str) -> tuple[str, ...]:
    """The names a drive folder answers to: '2011_09_26_drive_0009_sync', '..._0009', '0009'."""
    m = _DRIVE_RE.match(folder)
    return (folder, folder[: -len("_sync")], m.group(2)) if m else (folder,)


def resolve_drive(path: str | Path, drive: str | None = None) -> tuple[Path, Path]:
    """(date folder, drive folder) from either of them; ``drive`` picks one ('0009' or its folder name)."""
    path = Path(path)
    if _DRIVE_RE.match(path.name) and path.is_dir():
        return path.parent, path
    if not path.is_dir():
        raise GeoalignError(f"{path}: no such KITTI folder (give the date folder or a <date>_drive_XXXX_sync folder)")
    drives = sorted(p for p in path.iterdir() if p.is_dir() and _DRIVE_RE.match(p.name))
    if drive is not None:
        drives = [p for p in drives if drive in _drive_names(p.name)]
    if len(drives) != 1:
        found = ", ".join(p.name for p in drives) or "none"
        raise GeoalignError(
            f"{path}: expected one <date>_drive_XXXX_sync folder{f' for drive {drive}' if drive else ''}, "
            f"found {found} (pass drive=)"
        )
    return path, drives[0]


def read_kitti(path: str | Path, *, drive: str | None = None) -> DriveLog:
    """One KITTI raw sync drive: GNSS and odometry from the OXTS, the Velodyne spins de-skewed."""
    date_dir, drive_dir = resolve_drive(path, drive)
    T_velo_imu = read_imu_to_velo(date_dir / "calib_imu_to_velo.txt")
    T_vehicle_lidar = invert(T_velo_imu)
    oxts = read_oxts(drive_dir)
    frames, counts = velodyne_frames(drive_dir)
    if not frames:
        raise GeoalignError(f"{drive_dir / 'velodyne_points'}: no spin has both a stamp and a .bin file")
    cover = (min(f.t - f.period_s for f in frames), max(f.t + f.period_s for f in frames))
    odometry = oxts_odometry(oxts, cover=cover)
    gnss = oxts_gnss(oxts)
    name = drive_dir.name[: -len("_sync")]
    provenance = {
        "format": "kitti raw sync",
        "source": str(drive_dir),
        "oxts_rows": len(oxts.t),
        "gnss_fixes": len(gnss.t),
        "velodyne": counts,
        "height": "OXTS alt as given: metres above mean sea level, not ellipsoidal (which is ~48 m more at Karlsruhe)",
        "gnss_sigma": f"pos_accuracy (1-sigma, m) east/north, {VERTICAL_SIGMA_FACTOR:g}x up",
        "clock": "stamps as written, read as UTC (KITTI wrote the recording PC's local civil time)",
        "vehicle_frame": "the OXTS/IMU frame (x forward, y left, z up), origin at the IMU (~0.93 m above the road)",
        "deskew": "per-point time from azimuth: clockwise, facing +x at the stamp (mid-revolution), "
        "period timestamps_end - timestamps_start; constant twist from the odometry",
    }
    return DriveLog(
        name=name,
        gnss=gnss,
        odometry=odometry,
        sweeps=KittiSweeps(frames, odometry, T_vehicle_lidar),
        T_vehicle_lidar=T_vehicle_lidar,
        lidar=HDL64E,
        provenance=provenance,
    )
