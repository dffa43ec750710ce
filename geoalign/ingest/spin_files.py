"""One LiDAR spin per file: PCD, PLY, LAS/LAZ and KITTI .bin, and a folder of them as a lazy
``SweepSource``.

Each reader gives the points in the LiDAR frame (float64, non-finite points dropped), their
intensity on the 0-255 scale (None when the file has none) and their laser channel (None when the
file has no ``ring``/``laser_id``/``channel`` field). Intensities: PCD and PLY values are taken as
they are; LAS intensities are 16 bit, so files with values above 255 are scaled by 255/65535;
KITTI reflectance (0-1) is scaled by 255.

PCD: ``DATA ascii`` and ``DATA binary`` are read here (pypcd4 is not a dependency);
``binary_compressed`` is refused with a hint to convert it (``pcl_convert_pcd_ascii_binary``).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.ingest.drive import LidarSweep
from geoalign.io.meta import LidarInfo
from geoalign.io.pointcloud import read_las_data, read_ply

SPIN_SUFFIXES = (".pcd", ".ply", ".las", ".laz", ".bin")
TIMES_FILE = "times.csv"
INTENSITY_NAMES = ("intensity", "reflectance", "reflectivity")
RING_NAMES = ("ring", "laser_id", "channel")
# for logs that do not describe their LiDAR: a neutral entry, not a guess at a real sensor
UNKNOWN_LIDAR = LidarInfo("unknown (not described by the log)", 1, (0.0,), 10.0, 0.2, 120.0, 0.03)

SpinPoints = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]  # xyz (M,3), intensity, ring
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}
_PCD_TYPES |= {("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_NS_DIGITS = 16  # an integer name this long is nanoseconds (1e15 s is far past any log)


def read_spin_file(path: str | os.PathLike) -> SpinPoints:
    """xyz (M,3) float64, intensity (M,) float32 0-255 or None, ring (M,) or None of one spin file."""
    path = Path(path)
    if not path.is_file():
        raise GeoalignError(f"spin file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".pcd":
        fields = read_pcd(path)
    elif suffix == ".ply":
        fields = read_ply(path)
    elif suffix in (".las", ".laz"):
        fields = _read_las(path)
    elif suffix == ".bin":
        fields = _read_kitti_bin(path)
    else:
        raise GeoalignError(f"{path}: unknown spin file type (use one of {', '.join(SPIN_SUFFIXES)})")
    return _points(fields, path)


def _points(fields: dict[str, np.ndarray], path: Path) -> SpinPoints:
    """The xyz, intensity and ring of a file's fields, non-finite points left out."""
    missing = [k for k in "xyz" if k not in fields]
    if missing:
        raise GeoalignError(f"{path}: no {', '.join(missing)} field(s) (has {', '.join(fields)})")
    xyz = np.column_stack([fields["x"], fields["y"], fields["z"]]).astype(np.float64)
    keep = np.isfinite(xyz).all(axis=1)
    inten = next((fields[k] for k in INTENSITY_NAMES if k in fields), None)
    ring = next((fields[k] for k in RING_NAMES if k in fields), None)
    inten = None if inten is None else np.asarray(inten, dtype=np.float32)[keep]
    ring = None if ring is None else np.asarray(ring)[keep]
    return xyz[keep], inten, ring


def read_pcd(path: Path) -> dict[str, np.ndarray]:
    """The fields of a PCD file (ascii or binary) as 1-D arrays by name (first element of each)."""
    with open(path, "rb") as fh:
        header = _pcd_header(fh, path)
        dtype, n = _pcd_dtype(header, path), _pcd_points(header, path)
        data = header["DATA"][0].lower()
        if data == "binary":
            body = fh.read(n * dtype.itemsize)
            if len(body) < n * dtype.itemsize:
                raise GeoalignError(f"{path}: PCD data is truncated ({len(body)} of {n * dtype.itemsize} bytes)")
            rec = np.frombuffer(body, dtype=dtype, count=n)
        elif data == "ascii":
            rec = _pcd_ascii(fh, dtype, n, path)
        else:
            raise GeoalignError(
                f"{path}: PCD 'DATA {data}' is not supported (convert it to binary, "
                "e.g. pcl_convert_pcd_ascii_binary IN OUT 1)"
            )
    assert dtype.names is not None
    return {k: np.array(rec[k] if rec[k].ndim == 1 else rec[k][:, 0]) for k in dtype.names if not k.startswith("_")}


def _pcd_header(fh, path: Path) -> dict[str, list[str]]:
    """The header lines of a PCD file up to and including DATA, by keyword."""
    header: dict[str, list[str]] = {}
    while "DATA" not in header:
        raw = fh.readline()
        if not raw:
            raise GeoalignError(f"{path}: not a PCD file (no DATA line in its header)")
        words = raw.decode("ascii", errors="replace").split()
        if words and not words[0].startswith("#"):
            header[words[0].upper()] = words[1:]
    return header


def _pcd_points(header: dict[str, list[str]], path: Path) -> int:
    """The number of points: POINTS, else WIDTH x HEIGHT."""
    try:
        if "POINTS" in header:
            return int(header["POINTS"][0])
        return int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, IndexError, ValueError) as exc:
        raise GeoalignError(f"{path}: PCD header has no valid POINTS or WIDTH ({exc})") from exc


def _pcd_dtype(header: dict[str, list[str]], path: Path) -> np.dtype:
    """The record type of a PCD file from FIELDS, SIZE, TYPE and COUNT."""
    names = header.get("FIELDS", [])
    sizes, types = header.get("SIZE", []), header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not names or not len(names) == len(sizes) == len(types) == len(counts):
        raise GeoalignError(f"{path}: PCD header needs FIELDS, SIZE, TYPE (and COUNT) of equal length")
    formats = []
    for i, (name, size, typ, count) in enumerate(zip(names, sizes, types, counts)):
        code = _PCD_TYPES.get((typ.upper(), int(size) if size.isdigit() else -1))
        if code is None or not count.isdigit():
            raise GeoalignError(f"{path}: PCD field {name!r} has an unknown TYPE {typ} SIZE {size} COUNT {count}")
        shape = (int(count),) if int(count) > 1 else ()
        formats.append((name if name != "_" else f"_pad{i}", "<" + code, shape))  # '_' fields are padding
    return np.dtype(formats)


def _pcd_ascii(fh, dtype: np.dtype, n: int, path: Path) -> np.ndarray:
    """The records of an ascii PCD body: one point per line, values in field order."""
    text = fh.read().decode("ascii", errors="replace")
    width = sum(int(np.prod(dtype[k].shape or (1,))) for k in dtype.names or ())
    values = np.array(text.split(), dtype=np.float64)
    if values.size < n * width:
        raise GeoalignError(f"{path}: PCD ascii data has {values.size} values, expected {n * width}")
    table = values[: n * width].reshape(n, width)
    rec = np.zeros(n, dtype=dtype)
    col = 0
    for k in dtype.names or ():
        w = int(np.prod(dtype[k].shape or (1,)))
        rec[k] = table[:, col] if w == 1 else table[:, col : col + w]
        col += w
    return rec


def _read_las(path: Path) -> dict[str, np.ndarray]:
    """x, y, z, intensity (0-255) and, when the file has that extra dimension, ring of a LAS/LAZ file."""
    las = read_las_data(path)
    intensity = np.asarray(las.intensity, dtype=np.float32)
    if intensity.size and intensity.max() > 255:
        intensity = np.round(intensity * (255.0 / 65535.0))  # a 16-bit intensity scale
    fields = {"x": np.asarray(las.x), "y": np.asarray(las.y), "z": np.asarray(las.z), "intensity": intensity}
    dims = set(las.point_format.dimension_names)
    fields |= {k: np.asarray(las[k]) for k in RING_NAMES if k in dims}
    return fields


def read_velodyne_bin(path: Path) -> np.ndarray:
    """(M, 4) float32 x, y, z, reflectance of one .bin spin."""
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise GeoalignError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if raw.size % 4:
        raise GeoalignError(f"{path}: size is not a multiple of 16 bytes (x, y, z, reflectance float32)")
    return raw.reshape(-1, 4)


def _read_kitti_bin(path: Path) -> dict[str, np.ndarray]:
    """x, y, z and reflectance (scaled to 0-255) of a KITTI-style float32 .bin spin."""
    pts = read_velodyne_bin(path)
    intensity = np.clip(np.rint(pts[:, 3] * 255.0), 0, 255)
    return {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "intensity": intensity}


def time_from_name(name: str) -> float | None:
    """The time (s) a spin file's name gives: '<seconds>.<ext>' or '<nanoseconds>.<ext>'."""
    stem = Path(name).stem
    if stem.isdigit() and len(stem) >= _NS_DIGITS:
        ns = int(stem)
        return ns // 10**9 + (ns % 10**9) * 1e-9  # split: float64 cannot hold 19 digits
    try:
        t = float(stem)
    except ValueError:
        return None
    return t if np.isfinite(t) else None


def spin_times(folder: Path) -> dict[str, float]:
    """File name -> time of the spins in ``folder``: from ``times.csv`` (file, t) when present,
    else from the files' names."""
    listed = folder / TIMES_FILE
    if listed.is_file():
        return _read_times_csv(listed)
    files = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in SPIN_SUFFIXES)
    times = {name: time_from_name(name) for name in files}
    bad = [name for name, t in times.items() if t is None]
    if bad:
        raise GeoalignError(
            f"{folder}: spin file name(s) {', '.join(bad[:3])} are not timestamps; name spins by "
            f"their time in seconds (or nanoseconds), or list them in {TIMES_FILE} (columns file, t)"
        )
    return {name: float(t) for name, t in times.items() if t is not None}


def _read_times_csv(path: Path) -> dict[str, float]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if rows and not {"file", "t"} <= set(rows[0]):
        raise GeoalignError(f"{path}: needs the columns file and t (has {', '.join(rows[0])})")
    try:
        return {row["file"].strip(): float(row["t"]) for row in rows}
    except ValueError as exc:
        raise GeoalignError(f"{path}: a time is not a number ({exc})") from exc


class SpinFolder:
    """The spin files of ``folder`` in time order, read one at a time when iterated.

    ``times`` maps file names (relative to ``folder``) to their times; without it, see
    ``spin_times``."""

    def __init__(self, folder: str | os.PathLike, times: Mapping[str, float] | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise GeoalignError(f"spin folder not found: {self.folder}")
        times = spin_times(self.folder) if times is None else times
        order = sorted(times.items(), key=lambda kv: kv[1])
        self.files = [self.folder / name for name, _ in order]
        self.times = np.array([t for _, t in order], dtype=np.float64)
        missing = [p.name for p in self.files if not p.is_file()]
        if missing:
            raise GeoalignError(f"{self.folder}: listed spin file(s) missing: {', '.join(missing[:3])}")
        if len(self.times) > 1 and np.any(np.diff(self.times) <= 0):
            k = int(np.argmax(np.diff(self.times) <= 0))
            raise GeoalignError(f"{self.folder}: spins {self.files[k].name} and {self.files[k + 1].name} share a time")

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[LidarSweep]:
        for path, t in zip(self.files, self.times):
            xyz, intensity, ring = read_spin_file(path)
            yield LidarSweep(float(t), xyz, intensity, ring)
