"""``dataset.yaml``: the store's metadata, its dataclasses and validation (docs/data-format.md)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyproj
import yaml

from geoalign.errors import GeoalignError

SCHEMA_VERSION = 1
DATASET_YAML = "dataset.yaml"
AERIAL_FILES = {"dsm": "aerial/dsm.tif", "rgb": "aerial/rgb.tif", "dsm_points": "aerial/dsm.laz"}
GNSS_COLUMNS = ("t", "easting", "northing", "height", "sigma_e", "sigma_n", "sigma_u")
STAGE_KINDS = ("graphs", "aligned", "models", "reports")
_REQUIRED_KEYS = ("schema_version", "name", "crs", "origin", "runs")
# a store made by importing aerial data first has no sensor rig yet: lidar and T_vehicle_lidar
# come with its first drive (and are then required)
_OPTIONAL_KEYS = ("T_vehicle_lidar", "lidar", "aerial", "split", "provenance")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def yaml_problem(exc: yaml.YAMLError) -> str:
    """A YAML error in one line: what and where (PyYAML's own text spans several lines)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or type(exc).__name__
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else str(problem)


def check_run_name(run: str) -> str:
    """``run`` if it is a valid run name (it becomes a folder name under runs/)."""
    if not isinstance(run, str) or not _NAME_RE.match(run):
        raise GeoalignError(f"invalid run name {run!r}: letters, digits, '_', '-', '.' only")
    if ".partial-" in run or ".old-" in run:  # the marks of temporary files (io/lock.py sweeps them)
        raise GeoalignError(f"invalid run name {run!r}: '.partial-' and '.old-' are reserved")
    return run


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
    lidar: LidarInfo | None  # None only in a store without runs
    runs: tuple[RunInfo, ...]
    aerial: tuple[str, ...] = ("dsm",)  # products present: none yet, or dsm and optionally rgb, dsm_points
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
            **({"lidar": {k: getattr(lidar, k) for k in LidarInfo.__dataclass_fields__}} if lidar is not None else {}),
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
    def from_yaml(text: str) -> DatasetMeta:
        """Parse and validate dataset.yaml text; one GeoalignError lists every problem."""
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise GeoalignError(f"dataset.yaml: invalid YAML ({yaml_problem(exc)})") from exc
        meta, problems = _parse_meta(data)
        if problems:
            raise GeoalignError("\n".join(problems))
        assert meta is not None  # _parse_meta returns None only with problems
        return meta


def _parse_meta(data: Any) -> tuple[DatasetMeta | None, list[str]]:
    """DatasetMeta from a YAML mapping, or None and the list of problems."""
    p, w = _Problems(), "dataset.yaml"
    if not isinstance(data, dict):
        return None, [f"{w}: expected a mapping at the top level"]
    version = p.get(data, "schema_version", w)
    if version is None:
        return None, p.items or [f"{w}: schema_version must not be empty"]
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
    T = data.get("T_vehicle_lidar", np.eye(4).tolist())
    if T is not None:
        why = _rigid_problem(T)
        if why:
            p.add(f"{w}: T_vehicle_lidar is not a rigid 4x4 transform ({why})")
    lidar = _parse_lidar(p, data.get("lidar"), f"{w}: lidar") if "lidar" in data else None
    runs = _parse_runs(p, p.get(data, "runs", w), w)
    if runs and "lidar" not in data:
        p.add(f"{w}: missing key 'lidar' (a store with runs needs its LiDAR's description)")
    if runs and "T_vehicle_lidar" not in data:
        p.add(f"{w}: missing key 'T_vehicle_lidar' (a store with runs needs its LiDAR's extrinsic)")
    aerial = tuple(data.get("aerial", ["dsm"]) or [])
    if not set(aerial) <= set(AERIAL_FILES) or (aerial and "dsm" not in aerial):
        p.add(f"{w}: aerial must be empty or list 'dsm' and optionally 'rgb', 'dsm_points', got {list(aerial)}")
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
    vals = {
        k: p.number(d, k, w, minimum=0.0) for k in ("rate_hz", "azimuth_resolution_deg", "max_range_m", "range_noise_m")
    }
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
        elif name is not None and (".partial-" in name or ".old-" in name):
            p.add(f"{where}: run name {name!r} holds '.partial-' or '.old-', the marks of temporary files")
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
