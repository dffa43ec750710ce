"""The dataset store on disk (DESIGN §5, docs/data-format.md): metadata, readers and a writer.

The pipeline only ever opens a store through ``DatasetStore.open``, which validates everything it
will need up front and reports all problems in one error. ``truth/`` is for the simulator and the
evaluation code; nothing in the pipeline reads it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pyproj
import rasterio
import yaml

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_write_text
from geoalign.io.pointcloud import read_laz, write_laz
from geoalign.io.raster import Raster, read_raster, same_crs, write_raster
from geoalign.io.spins import INDEX_COLUMNS, INDEX_FILE, POINTS_FILE, SpinReader, SpinWriter
from geoalign.io.tables import POSE_COLUMNS, columns_to_poses, poses_to_columns, read_table, write_table

SCHEMA_VERSION = 1
DATASET_YAML = "dataset.yaml"
AERIAL_FILES = {"dsm": "aerial/dsm.tif", "rgb": "aerial/rgb.tif", "dsm_points": "aerial/dsm.laz"}
GNSS_COLUMNS = ("t", "easting", "northing", "height", "sigma_e", "sigma_n", "sigma_u")
STAGE_KINDS = ("graphs", "aligned", "models", "reports")
_REQUIRED_KEYS = ("schema_version", "name", "crs", "origin", "T_vehicle_lidar", "lidar", "runs")
_OPTIONAL_KEYS = ("aerial", "split", "provenance")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _run_file(run: str, name: str) -> str:
    """Store-relative path of a per-run file."""
    return f"runs/{run}/{name}"


def _plain(v: Any) -> Any:
    """YAML-safe plain Python values (tuples, numpy arrays and scalars converted)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


class _Problems:
    """Collects validation messages so one error can list them all."""

    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, msg: str) -> None:
        self.items.append(msg)

    def get(self, d: dict, key: str, where: str) -> Any:
        if key not in d:
            self.add(f"{where}: missing key {key!r}")
            return None
        return d[key]

    def number(self, d: dict, key: str, where: str, minimum: float | None = None, integer: bool = False) -> Any:
        v = self.get(d, key, where)
        if v is None:
            return None
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok or not math.isfinite(v):
            self.add(f"{where}: {key} must be {'an integer' if integer else 'a number'}, got {v!r}")
            return None
        if minimum is not None and v < minimum:
            self.add(f"{where}: {key} must be >= {minimum}, got {v!r}")
            return None
        return int(v) if integer else float(v)


@dataclass(frozen=True)
class RunInfo:
    """One drive: its name (folder under runs/), time span, number of spins and length."""

    name: str
    t_start: float
    t_end: float
    spins: int
    length_m: float


@dataclass(frozen=True)
class Split:
    """The geographic hold-out: a polygon in the local frame plus a buffer kept out of training."""

    eval_region: tuple[tuple[float, float], ...]
    buffer_m: float = 0.0


@dataclass(frozen=True)
class LidarInfo:
    """The spinning LiDAR's intrinsics as the pipeline needs them."""

    model: str
    channels: int
    elevations_deg: tuple[float, ...]
    rate_hz: float
    azimuth_resolution_deg: float
    max_range_m: float
    range_noise_m: float
    min_range_m: float = 0.0


@dataclass(frozen=True, eq=False)
class DatasetMeta:
    """Everything in dataset.yaml. ``T_vehicle_lidar`` is a read-only (4,4) float64 array."""

    name: str
    crs: str
    origin: tuple[float, float, float]  # map coordinates of the local frame's origin
    T_vehicle_lidar: np.ndarray
    lidar: LidarInfo
    runs: tuple[RunInfo, ...]
    aerial: tuple[str, ...] = ("dsm",)  # products present: dsm (required), rgb, dsm_points
    split: Split | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        T = np.array(self.T_vehicle_lidar, dtype=np.float64)
        T.setflags(write=False)
        object.__setattr__(self, "T_vehicle_lidar", T)
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        # Plain dicts are accepted for the nested parts, as the simulator builds them that way.
        runs = tuple(RunInfo(**r) if isinstance(r, dict) else r for r in self.runs)
        object.__setattr__(self, "runs", runs)
        object.__setattr__(self, "aerial", tuple(self.aerial))
        if isinstance(self.lidar, dict):
            lidar = dict(self.lidar, elevations_deg=tuple(float(e) for e in self.lidar["elevations_deg"]))
            object.__setattr__(self, "lidar", LidarInfo(**lidar))
        if isinstance(self.split, dict):
            poly = tuple((float(x), float(y)) for x, y in self.split["eval_region"])
            object.__setattr__(self, "split", Split(poly, float(self.split.get("buffer_m", 0.0))))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, DatasetMeta) and self.to_dict() == other.to_dict()

    def run(self, name: str) -> RunInfo:
        """The run called ``name``."""
        for r in self.runs:
            if r.name == name:
                return r
        raise GeoalignError(f"unknown run {name!r}; this store has: {', '.join(r.name for r in self.runs) or 'none'}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict in the key order of dataset.yaml."""
        lidar = self.lidar
        d: dict[str, Any] = {
            "schema_version": self.schema_version,
            "name": self.name,
            "crs": self.crs,
            "origin": list(self.origin),
            "T_vehicle_lidar": self.T_vehicle_lidar.tolist(),
            "lidar": {k: getattr(lidar, k) for k in LidarInfo.__dataclass_fields__},
            "aerial": list(self.aerial),
            "runs": [{k: getattr(r, k) for k in RunInfo.__dataclass_fields__} for r in self.runs],
        }
        if self.split is not None:
            d["split"] = {"eval_region": [list(p) for p in self.split.eval_region], "buffer_m": self.split.buffer_m}
        d["provenance"] = self.provenance
        return _plain(d)

    def to_yaml(self) -> str:
        """dataset.yaml text (floats written exactly, leaf lists in flow style)."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=100)

    @staticmethod
    def from_yaml(text: str) -> "DatasetMeta":
        """Parse and validate dataset.yaml text; one GeoalignError lists every problem."""
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise GeoalignError(f"dataset.yaml: invalid YAML ({exc})") from exc
        meta, problems = _parse_meta(data)
        if problems:
            raise GeoalignError("\n".join(problems))
        return meta


def _parse_meta(data: Any) -> tuple[DatasetMeta | None, list[str]]:
    """DatasetMeta from a YAML mapping, or None and the list of problems."""
    p, w = _Problems(), "dataset.yaml"
    if not isinstance(data, dict):
        return None, [f"{w}: expected a mapping at the top level"]
    version = p.get(data, "schema_version", w)
    if version is None:
        return None, p.items
    if version != SCHEMA_VERSION:
        # Another version may use other keys: report only this.
        return None, [f"schema version {version} is not supported (this geoalign reads version {SCHEMA_VERSION})"]
    for key in sorted(set(data) - set(_REQUIRED_KEYS) - set(_OPTIONAL_KEYS)):
        p.add(f"{w}: unknown key {key!r}")
    name = p.get(data, "name", w)
    if name is not None and not isinstance(name, str):
        p.add(f"{w}: name must be a string")
    crs = p.get(data, "crs", w)
    if crs is not None:
        try:
            c = pyproj.CRS.from_user_input(crs)
            if not c.is_projected or c.axis_info[0].unit_name not in ("metre", "meter"):
                p.add(f"{w}: crs {crs!r} is not a projected CRS in metres")
        except (pyproj.exceptions.CRSError, TypeError) as exc:
            p.add(f"{w}: invalid crs {crs!r} ({exc})")
    origin = p.get(data, "origin", w)
    if origin is not None and not _is_vector(origin, 3):
        p.add(f"{w}: origin must be [E, N, H] (3 finite numbers), got {origin!r}")
    T = p.get(data, "T_vehicle_lidar", w)
    if T is not None:
        why = _rigid_problem(T)
        if why:
            p.add(f"{w}: T_vehicle_lidar is not a rigid 4x4 transform ({why})")
    lidar = _parse_lidar(p, data.get("lidar"), f"{w}: lidar") if "lidar" in data else p.get(data, "lidar", w)
    runs = _parse_runs(p, p.get(data, "runs", w), w)
    aerial = tuple(data.get("aerial", ["dsm"]) or [])
    if not set(aerial) <= set(AERIAL_FILES) or "dsm" not in aerial:
        p.add(f"{w}: aerial must list 'dsm' and optionally 'rgb', 'dsm_points', got {list(aerial)}")
    split = _parse_split(p, data["split"], f"{w}: split") if data.get("split") is not None else None
    prov = data.get("provenance") or {}
    if not isinstance(prov, dict):
        p.add(f"{w}: provenance must be a mapping")
    if p.items:
        return None, p.items
    meta = DatasetMeta(name, crs, tuple(origin), np.asarray(T, float), lidar, runs, aerial, split, prov, version)
    return meta, []


def _is_vector(v: Any, n: int) -> bool:
    """True for a list of ``n`` finite numbers."""
    return (
        isinstance(v, (list, tuple))
        and len(v) == n
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    )


def _rigid_problem(T: Any) -> str:
    """Why ``T`` is not a rigid 4x4 transform ('' when it is)."""
    if not (isinstance(T, (list, tuple, np.ndarray)) and len(T) == 4 and all(_is_vector(list(r), 4) for r in T)):
        return "need 4 rows of 4 finite numbers"
    M = np.asarray(T, dtype=np.float64)
    if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
        return "last row must be [0, 0, 0, 1]"
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        return "rotation part is not orthonormal with determinant +1"
    return ""


def _parse_lidar(p: _Problems, d: Any, w: str) -> LidarInfo | None:
    if not isinstance(d, dict):
        p.add(f"{w}: expected a mapping")
        return None
    n0 = len(p.items)
    model = p.get(d, "model", w)
    channels = p.number(d, "channels", w, minimum=1, integer=True)
    elev = p.get(d, "elevations_deg", w)
    if elev is not None and channels is not None and not _is_vector(elev, channels):
        p.add(f"{w}: elevations_deg must list {channels} numbers (one per channel)")
    vals = {k: p.number(d, k, w, minimum=0.0) for k in ("rate_hz", "azimuth_resolution_deg", "max_range_m", "range_noise_m")}
    min_range = p.number(d, "min_range_m", w, minimum=0.0) if "min_range_m" in d else 0.0
    if len(p.items) > n0:
        return None
    return LidarInfo(str(model), channels, tuple(float(e) for e in elev), min_range_m=min_range, **vals)


def _parse_runs(p: _Problems, runs: Any, w: str) -> tuple[RunInfo, ...]:
    if runs is None:
        return ()
    if not isinstance(runs, list):
        p.add(f"{w}: runs must be a list")
        return ()
    out, seen = [], set()
    for i, r in enumerate(runs):
        where = f"{w}: runs[{i}]"
        if not isinstance(r, dict):
            p.add(f"{where}: expected a mapping")
            continue
        n0 = len(p.items)
        name = p.get(r, "name", where)
        if name is not None and (not isinstance(name, str) or not _NAME_RE.match(name)):
            p.add(f"{where}: run name {name!r} must be letters, digits, '_', '-', '.'")
        elif name in seen:
            p.add(f"{where}: duplicate run name {name!r}")
        seen.add(name)
        t0, t1 = p.number(r, "t_start", where), p.number(r, "t_end", where)
        spins = p.number(r, "spins", where, minimum=0, integer=True)
        length = p.number(r, "length_m", where, minimum=0.0)
        if t0 is not None and t1 is not None and t1 < t0:
            p.add(f"{where}: t_end {t1} is before t_start {t0}")
        if len(p.items) == n0:
            out.append(RunInfo(name, t0, t1, spins, length))
    return tuple(out)


def _parse_split(p: _Problems, d: Any, w: str) -> Split | None:
    if not isinstance(d, dict):
        p.add(f"{w}: expected a mapping")
        return None
    poly = p.get(d, "eval_region", w)
    buffer = p.number(d, "buffer_m", w, minimum=0.0) if "buffer_m" in d else 0.0
    if poly is not None and not (isinstance(poly, list) and len(poly) >= 3 and all(_is_vector(v, 2) for v in poly)):
        p.add(f"{w}: eval_region must be a polygon [[x, y], ...] with at least 3 vertices")
        return None
    if poly is None or buffer is None:
        return None
    return Split(tuple((float(x), float(y)) for x, y in poly), buffer)


def points_in_polygon(xy: np.ndarray, polygon: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Bool (N,): inside the polygon (even-odd rule) or within ``margin`` of its boundary."""
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    poly = np.asarray(polygon, dtype=np.float64)
    x, y = xy[:, 0], xy[:, 1]
    inside = np.zeros(len(xy), dtype=bool)
    near = np.zeros(len(xy), dtype=bool)
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0)):
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < x_at)
        if margin > 0:
            d = np.array([x2 - x1, y2 - y1])
            s = np.clip(((x - x1) * d[0] + (y - y1) * d[1]) / max(d @ d, 1e-300), 0.0, 1.0)
            near |= np.hypot(x - (x1 + s * d[0]), y - (y1 + s * d[1])) <= margin
    return inside | near


@dataclass
class GnssSeries:
    """GNSS fixes in the local frame (map − origin) with the receiver's reported 1-sigma."""

    t: np.ndarray  # (N,) float64 s
    xyz_local: np.ndarray  # (N,3) float64 m
    sigma: np.ndarray  # (N,3) float64 m: east, north, up


@dataclass
class OdometrySeries:
    """Integrated odometry: T_odom_vehicle (N,4,4) at times t (N,)."""

    t: np.ndarray
    T_odom_vehicle: np.ndarray


def _check_times(t: np.ndarray, where: str) -> None:
    """Times must be finite and strictly increasing (interpolation and slerp need that)."""
    if not np.all(np.isfinite(t)):
        raise GeoalignError(f"{where}: non-finite timestamps")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise GeoalignError(f"{where}: timestamps must be strictly increasing ({int(np.sum(np.diff(t) <= 0))} violations)")


class DatasetStore:
    """A validated, read-only view of a dataset store; create it with ``DatasetStore.open``."""

    def __init__(self, root: Path, meta: DatasetMeta) -> None:
        self.root = Path(root)
        self.meta = meta
        self._origin = np.asarray(meta.origin, dtype=np.float64)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "DatasetStore":
        """Open and validate a store: dataset.yaml plus every file it names, all errors at once."""
        root = Path(path)
        if not root.is_dir():
            raise GeoalignError(f"dataset store not found: {root}")
        yml = root / DATASET_YAML
        if not yml.is_file():
            raise GeoalignError(f"{root} is not a dataset store (missing {DATASET_YAML})")
        try:
            data = yaml.safe_load(yml.read_text())
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise GeoalignError(f"invalid dataset store {root}: dataset.yaml: invalid YAML ({exc})") from exc
        meta, problems = _parse_meta(data)
        if meta is not None:
            problems = _check_files(root, meta)
        if problems:
            # one line, so the CLI's single error line names every problem
            raise GeoalignError(f"invalid dataset store {root}: " + "; ".join(problems))
        return cls(root, meta)

    @property
    def run_names(self) -> list[str]:
        return [r.name for r in self.meta.runs]

    @property
    def origin(self) -> np.ndarray:
        """Map coordinates (E, N, H) of the local frame's origin."""
        return self._origin.copy()

    @property
    def has_truth(self) -> bool:
        return (self.root / "truth").is_dir()

    def to_local(self, xyz_map: np.ndarray) -> np.ndarray:
        return np.asarray(xyz_map, dtype=np.float64) - self._origin[: np.shape(xyz_map)[-1]]

    def to_map(self, xyz_local: np.ndarray) -> np.ndarray:
        return np.asarray(xyz_local, dtype=np.float64) + self._origin[: np.shape(xyz_local)[-1]]

    def _run_path(self, run: str, name: str) -> Path:
        self.meta.run(run)  # unknown run: clear error
        return self.root / _run_file(run, name)

    def read_dsm(self) -> Raster:
        return read_raster(self.root / AERIAL_FILES["dsm"])

    def read_rgb(self) -> Raster:
        path = self.root / AERIAL_FILES["rgb"]
        if "rgb" not in self.meta.aerial and not path.is_file():
            raise GeoalignError(f"this store has no orthophoto ({AERIAL_FILES['rgb']})")
        return read_raster(path)

    def read_dsm_points_local(self) -> np.ndarray:
        """Aerial DSM points (N,3) in the local frame."""
        path = self.root / AERIAL_FILES["dsm_points"]
        if not path.is_file():
            raise GeoalignError(f"this store has no DSM point cloud ({AERIAL_FILES['dsm_points']})")
        xyz, crs, _ = read_laz(path)
        if crs is not None and not same_crs(crs, self.meta.crs):
            raise GeoalignError(f"{path}: CRS {crs} differs from the store's {self.meta.crs}")
        return self.to_local(xyz)

    def read_gnss(self, run: str) -> GnssSeries:
        """GNSS of ``run``; rows with NaN are an error (dropouts must be absent rows)."""
        path = self._run_path(run, "gnss.parquet")
        c = read_table(path, list(GNSS_COLUMNS))
        t = np.asarray(c["t"], dtype=np.float64)
        enh = np.column_stack([c["easting"], c["northing"], c["height"]]).astype(np.float64)
        sigma = np.column_stack([c["sigma_e"], c["sigma_n"], c["sigma_u"]]).astype(np.float64)
        bad = ~(np.isfinite(enh).all(axis=1) & np.isfinite(sigma).all(axis=1))
        if bad.any():
            raise GeoalignError(f"run {run}: gnss.parquet has {int(bad.sum())} row(s) with NaN/inf values; remove them")
        if np.any(sigma <= 0):
            raise GeoalignError(f"run {run}: gnss.parquet has non-positive sigma values")
        _check_times(t, f"run {run}: gnss.parquet")
        return GnssSeries(t, enh - self._origin, sigma)

    def read_odometry(self, run: str) -> OdometrySeries:
        path = self._run_path(run, "odometry.parquet")
        t, T = columns_to_poses(read_table(path, list(POSE_COLUMNS)), where=f"run {run}: odometry.parquet")
        _check_times(t, f"run {run}: odometry.parquet")
        return OdometrySeries(t, T)

    def spins(self, run: str) -> SpinReader:
        return SpinReader(self._run_path(run, "spins"))

    def truth_path(self, name: str) -> Path:
        """Path of ``truth/<name>`` (evaluation and simulator only)."""
        if not self.has_truth:
            raise GeoalignError(f"no truth in this store ({self.root})")
        return self.root / "truth" / name

    def read_truth_poses(self, run: str) -> tuple[np.ndarray, np.ndarray]:
        """Times and T_world_vehicle (N,4,4) of ``run`` from truth/."""
        path = self.truth_path(f"runs/{run}/poses.parquet")
        self.meta.run(run)
        t, T = columns_to_poses(read_table(path, list(POSE_COLUMNS)), where=str(path))
        return t, T

    def stage_dir(self, kind: str, name: str = "") -> Path:
        """``<root>/<kind>/<name>`` for a later stage's outputs (not created here)."""
        if kind not in STAGE_KINDS:
            raise GeoalignError(f"unknown stage kind {kind!r}; choose one of {', '.join(STAGE_KINDS)}")
        if name and not _NAME_RE.match(name):
            raise GeoalignError(f"invalid {kind} name {name!r}: letters, digits, '_', '-', '.' only")
        return self.root / kind / name if name else self.root / kind

    def in_eval_region(self, xy_local: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Bool (N,): inside the held-out region (grown by ``margin`` m); all False without a split."""
        xy = np.atleast_2d(np.asarray(xy_local, dtype=np.float64))[:, :2]
        if self.meta.split is None:
            return np.zeros(len(xy), dtype=bool)
        return points_in_polygon(xy, np.asarray(self.meta.split.eval_region), margin)

    def in_train_region(self, xy_local: np.ndarray) -> np.ndarray:
        """Bool (N,): farther than the split's buffer from the held-out region."""
        buffer = self.meta.split.buffer_m if self.meta.split else 0.0
        return ~self.in_eval_region(xy_local, margin=buffer)


def _check_files(root: Path, meta: DatasetMeta) -> list[str]:
    """Problems with the files dataset.yaml names (missing, unreadable, wrong columns/CRS)."""
    problems: list[str] = []

    def table(rel: str, cols: tuple[str, ...]) -> None:
        path = root / rel
        if not path.is_file():
            problems.append(f"missing {rel}")
            return
        try:
            names = pq.read_schema(path).names
        except Exception as exc:  # pyarrow raises several types for a damaged file
            problems.append(f"{rel}: not a readable Parquet file ({exc})")
            return
        missing = [c for c in cols if c not in names]
        if missing:
            problems.append(f"{rel}: missing column(s) {', '.join(missing)}")

    def raster(rel: str, bands: int) -> None:
        path = root / rel
        if not path.is_file():
            problems.append(f"missing {rel}")
            return
        try:
            with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(path) as ds:
                crs, count = ds.crs, ds.count
        except rasterio.errors.RasterioError as exc:
            problems.append(f"{rel}: not a readable GeoTIFF ({exc})")
            return
        if crs is None or not same_crs(crs.to_wkt(), meta.crs):
            problems.append(f"{rel}: CRS {crs.to_string() if crs else 'missing'} differs from dataset.yaml's {meta.crs}")
        if count < bands:
            problems.append(f"{rel}: has {count} band(s), needs {bands}")

    raster(AERIAL_FILES["dsm"], 1)
    if "rgb" in meta.aerial:
        raster(AERIAL_FILES["rgb"], 3)
    if "dsm_points" in meta.aerial and not (root / AERIAL_FILES["dsm_points"]).is_file():
        problems.append(f"missing {AERIAL_FILES['dsm_points']}")
    for run in meta.runs:
        table(_run_file(run.name, "gnss.parquet"), GNSS_COLUMNS)
        table(_run_file(run.name, "odometry.parquet"), POSE_COLUMNS)
        spins = _run_file(run.name, "spins")
        n0 = len(problems)
        table(f"{spins}/{INDEX_FILE}", INDEX_COLUMNS)
        if not (root / spins / POINTS_FILE).is_file():
            problems.append(f"missing {spins}/{POINTS_FILE}")
        if len(problems) == n0:
            try:
                SpinReader(root / spins).close()
            except GeoalignError as exc:
                problems.append(f"{spins}: {exc}")
    return problems


class StoreWriter:
    """Writes the pieces of a store under ``root`` (normally the temp dir of ``atomic_dir``)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def write_meta(self, meta: DatasetMeta) -> None:
        """dataset.yaml; aerial products already written here are added to ``meta.aerial``."""
        present = [k for k, rel in AERIAL_FILES.items() if k in meta.aerial or (self.root / rel).is_file()]
        meta = dataclasses.replace(meta, aerial=tuple(present))
        # Round trip through the parser so the simulator cannot write a store we would reject.
        DatasetMeta.from_yaml(meta.to_yaml())
        atomic_write_text(self.root / DATASET_YAML, meta.to_yaml())

    def write_dsm(self, raster: Raster) -> None:
        """aerial/dsm.tif: one float32 band 'height', NaN nodata."""
        if raster.n_bands != 1:
            raise GeoalignError(f"DSM must have 1 band, got {raster.n_bands}")
        data = raster.data.astype(np.float32)
        write_raster(self.root / AERIAL_FILES["dsm"], Raster(data, raster.transform, raster.crs, float("nan"), ("height",)))

    def write_rgb(self, raster: Raster) -> None:
        """aerial/rgb.tif: three uint8 bands red, green, blue."""
        if raster.n_bands != 3 or raster.data.dtype != np.uint8:
            raise GeoalignError(f"RGB must be 3 uint8 bands, got {raster.n_bands} {raster.data.dtype}")
        write_raster(self.root / AERIAL_FILES["rgb"], Raster(raster.data, raster.transform, raster.crs, None, ("red", "green", "blue")))

    def write_dsm_points(self, xyz_map: np.ndarray, crs: str, classification: np.ndarray | None = None) -> None:
        write_laz(self.root / AERIAL_FILES["dsm_points"], xyz_map, crs, classification=classification)

    def write_gnss(self, run: str, t, easting, northing, height, sigma: np.ndarray) -> None:
        """runs/<run>/gnss.parquet in map coordinates with reported 1-sigma (N,3): e, n, u."""
        t = np.asarray(t, dtype=np.float64)
        cols = [np.asarray(v, dtype=np.float64) for v in (easting, northing, height)]
        sigma = np.asarray(sigma, dtype=np.float64)
        if sigma.shape != (len(t), 3) or any(c.shape != t.shape for c in cols):
            raise GeoalignError(f"run {run}: GNSS arrays must all have {len(t)} rows (sigma (N,3))")
        if not (np.isfinite(np.column_stack(cols)).all() and np.isfinite(sigma).all() and (sigma > 0).all()):
            raise GeoalignError(f"run {run}: GNSS values must be finite with positive sigma (drop dropout rows)")
        _check_times(t, f"run {run}: GNSS")
        names = GNSS_COLUMNS
        values = [t, *cols, sigma[:, 0], sigma[:, 1], sigma[:, 2]]
        write_table(self.root / _run_file(_safe(run), "gnss.parquet"), dict(zip(names, values)))

    def write_odometry(self, run: str, t: np.ndarray, T: np.ndarray) -> None:
        """runs/<run>/odometry.parquet: T_odom_vehicle."""
        _check_times(np.asarray(t, dtype=np.float64), f"run {run}: odometry")
        write_table(self.root / _run_file(_safe(run), "odometry.parquet"), poses_to_columns(t, T))

    def spin_writer(self, run: str) -> SpinWriter:
        return SpinWriter(self.root / _run_file(_safe(run), "spins"))

    def truth_file(self, name: str) -> Path:
        """Path of ``truth/<name>`` with its folder created (for files written by others)."""
        path = self.root / "truth" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def write_truth_poses(self, run: str, t: np.ndarray, T: np.ndarray) -> None:
        """truth/runs/<run>/poses.parquet: T_world_vehicle."""
        _check_times(np.asarray(t, dtype=np.float64), f"run {run}: truth poses")
        write_table(self.truth_file(f"runs/{_safe(run)}/poses.parquet"), poses_to_columns(t, T))

    def write_truth_raster(self, name: str, raster: Raster) -> None:
        write_raster(self.truth_file(name if name.endswith(".tif") else f"{name}.tif"), raster)

    def write_truth_table(self, name: str, columns: dict[str, np.ndarray], metadata: dict | None = None) -> None:
        write_table(self.truth_file(name if name.endswith(".parquet") else f"{name}.parquet"), columns, metadata)


def _safe(run: str) -> str:
    """``run`` if it is a valid run name (it becomes a folder name)."""
    if not isinstance(run, str) or not _NAME_RE.match(run):
        raise GeoalignError(f"invalid run name {run!r}: letters, digits, '_', '-', '.' only")
    return run
