"""The dataset store on disk (docs/data-format.md): metadata, readers and a writer.

The pipeline only ever opens a store through ``DatasetStore.open``, which validates everything it
will need up front and reports all problems in one error. ``truth/`` is for the simulator and the
evaluation code; nothing in the pipeline reads it.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import yaml

from geoalign.errors import GeoalignError
from geoalign.io.aerial_checks import laz_problems, raster_problems
from geoalign.io.atomic import atomic_write_text
from geoalign.io.meta import (  # noqa: F401  (re-exported: the store's public names)
    _NAME_RE,
    AERIAL_FILES,
    DATASET_YAML,
    GNSS_COLUMNS,
    SCHEMA_VERSION,
    STAGE_KINDS,
    DatasetMeta,
    LidarInfo,
    RunInfo,
    Split,
    _parse_meta,
    _plain,
    _run_file,
    check_run_name,
    points_in_polygon,
    yaml_problem,
)
from geoalign.io.pointcloud import read_laz, write_laz
from geoalign.io.raster import Raster, read_raster, same_crs, write_raster
from geoalign.io.spins import INDEX_COLUMNS, INDEX_FILE, POINTS_FILE, SpinReader, SpinWriter
from geoalign.io.tables import POSE_COLUMNS, columns_to_poses, poses_to_columns, read_table, write_table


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
        raise GeoalignError(
            f"{where}: timestamps must be strictly increasing ({int(np.sum(np.diff(t) <= 0))} violations)"
        )


class DatasetStore:
    """A validated, read-only view of a dataset store; create it with ``DatasetStore.open``."""

    def __init__(self, root: Path, meta: DatasetMeta) -> None:
        self.root = Path(root)
        self.meta = meta
        self._origin = np.asarray(meta.origin, dtype=np.float64)

    @classmethod
    def open(cls, path: str | os.PathLike) -> DatasetStore:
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
            raise GeoalignError(
                f"invalid dataset store {root}: dataset.yaml: invalid YAML ({yaml_problem(exc)})"
            ) from exc
        meta, problems = _parse_meta(data)
        if meta is not None:
            problems = _check_files(root, meta)
        if problems:
            # one line, so the CLI's single error line names every problem
            raise GeoalignError(f"invalid dataset store {root}: " + "; ".join(problems))
        assert meta is not None  # _parse_meta returns None only with problems
        store = cls(root, meta)
        problems = store._run_problems()
        if problems:
            raise GeoalignError(f"invalid dataset store {root}: " + "; ".join(problems))
        return store

    def _run_problems(self) -> list[str]:
        """What reading each run's GNSS and odometry would refuse (NaN rows, times that go back)."""
        problems = []
        for run in self.run_names:
            for read in (self.read_gnss, self.read_odometry):
                try:
                    read(run)
                except GeoalignError as exc:
                    problems.append(str(exc))
        return problems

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

    @property
    def has_aerial(self) -> bool:
        """Whether the store holds an aerial DSM yet (a store may hold drives first)."""
        return "dsm" in self.meta.aerial

    def require_aerial(self, what: str) -> None:
        """One clear error for a stage that needs the aerial map in a store that has none yet."""
        if not self.has_aerial:
            raise GeoalignError(
                f"{what} needs an aerial DSM, and {self.root} has none yet: "
                f"add one with `geoalign import aerial {self.root} --dsm FILE`"
            )

    def read_dsm(self) -> Raster:
        self.require_aerial("reading the DSM")
        return read_raster(self.root / AERIAL_FILES["dsm"])

    def read_rgb(self) -> Raster:
        path = self.root / AERIAL_FILES["rgb"]
        if "rgb" not in self.meta.aerial and not path.is_file():
            raise GeoalignError(f"this store has no orthophoto ({AERIAL_FILES['rgb']})")
        return read_raster(path)

    @property
    def has_dsm_points(self) -> bool:
        """Whether the store holds the airborne points its DSM came from (``aerial/dsm.laz``)."""
        return (self.root / AERIAL_FILES["dsm_points"]).is_file()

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

    for kind, bands, dtype in (("dsm", 1, "float"), ("rgb", 3, "uint8")):
        rel = AERIAL_FILES[kind]
        if kind in meta.aerial:
            path = root / rel
            found = (
                raster_problems(path, rel, meta.crs, bands=bands, dtype=dtype) if path.is_file() else [f"missing {rel}"]
            )
            problems.extend(found)
    if "dsm_points" in meta.aerial:
        rel = AERIAL_FILES["dsm_points"]
        path = root / rel
        problems.extend(laz_problems(path, rel, meta.crs) if path.is_file() else [f"missing {rel}"])
    for run in meta.runs:
        n0 = len(problems)
        table(_run_file(run.name, "gnss.parquet"), GNSS_COLUMNS)
        table(_run_file(run.name, "odometry.parquet"), POSE_COLUMNS)
        if len(problems) == n0:
            problems += _run_table_problems(root, run.name)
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


def _run_table_problems(root: Path, run: str) -> list[str]:
    """What the graph would refuse in a run's tables: no GNSS rows, odometry rotations that are
    not rotations (quaternions far from unit length)."""
    problems = []
    rel = _run_file(run, "gnss.parquet")
    if pq.read_metadata(root / rel).num_rows == 0:
        problems.append(f"{rel}: has no rows (a run needs GNSS fixes)")
    rel = _run_file(run, "odometry.parquet")
    cols = pq.read_table(root / rel, columns=["qx", "qy", "qz", "qw"])
    q = np.column_stack([cols[c].to_numpy() for c in ("qx", "qy", "qz", "qw")]).astype(np.float64)
    norm = np.linalg.norm(q, axis=1)
    bad = ~(np.abs(norm - 1.0) < 1e-3)
    if bad.any():
        problems.append(
            f"{rel}: {int(bad.sum())} quaternion(s) are not of unit length (first at row {int(np.argmax(bad))})"
        )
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
        write_raster(
            self.root / AERIAL_FILES["dsm"], Raster(data, raster.transform, raster.crs, float("nan"), ("height",))
        )

    def write_rgb(self, raster: Raster) -> None:
        """aerial/rgb.tif: three uint8 bands red, green, blue."""
        if raster.n_bands != 3 or raster.data.dtype != np.uint8:
            raise GeoalignError(f"RGB must be 3 uint8 bands, got {raster.n_bands} {raster.data.dtype}")
        write_raster(
            self.root / AERIAL_FILES["rgb"],
            Raster(raster.data, raster.transform, raster.crs, None, ("red", "green", "blue")),
        )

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
    return check_run_name(run)
