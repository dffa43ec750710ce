"""``write_drive``: one ``DriveLog`` into a dataset store as a new run, atomically.

A new store is created when ``root`` holds none: its CRS is ``crs`` or, without one, the UTM zone
of the first GNSS fix; its origin is that fix rounded to 100 m. An existing store keeps its CRS,
origin and LiDAR setup (a log with another extrinsic is refused: one store, one sensor rig). The
run's files are written into a temporary folder and renamed; ``dataset.yaml`` is replaced last, so
an interrupted import leaves the store as it was.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyproj

from geoalign.errors import GeoalignError
from geoalign.geometry import arc_length
from geoalign.ingest.crs import check_store_crs
from geoalign.ingest.drive import DriveLog, Odometry
from geoalign.io.atomic import atomic_dir, atomic_write_text
from geoalign.io.lock import clear_orphan_runs, holds_only_bookkeeping, store_lock
from geoalign.io.meta import DATASET_YAML, DatasetMeta, RunInfo, check_run_name
from geoalign.io.spins import MAX_ABS_XYZ_M, SpinWriter
from geoalign.io.store import DatasetStore
from geoalign.io.tables import poses_to_columns, write_table
from geoalign.progress import NullProgress, Progress

GNSS_FRAME = "EPSG:4979"  # WGS84 geographic 3D: latitude, longitude, ellipsoidal height
IDENTITY = np.eye(4)


@dataclass(frozen=True)
class ImportedRun:
    """What ``write_drive`` added: the run's name and what it holds."""

    store: Path
    run: str
    spins: int
    gnss_fixes: int
    length_m: float
    odometry_source: str
    created_store: bool
    dropped_points: int  # beyond the store's point range or non-finite


def utm_crs_for(lat_deg: float, lon_deg: float) -> str:
    """The WGS84 UTM zone (EPSG:326xx north, 327xx south) that holds this position."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return f"EPSG:{32600 + zone if lat_deg >= 0 else 32700 + zone}"


def gnss_in_crs(log: DriveLog, crs: str) -> tuple[np.ndarray, np.ndarray]:
    """Fixes as map coordinates (N,3) E, N, H of ``crs`` (heights stay ellipsoidal unless the CRS
    has a vertical part pyproj can reach), and their sigma (N,3)."""
    to_map = pyproj.Transformer.from_crs(GNSS_FRAME, pyproj.CRS.from_user_input(crs).to_3d(), always_xy=True)
    e, n, h = to_map.transform(log.gnss.lon_deg, log.gnss.lat_deg, log.gnss.height_m)
    enh = np.column_stack([e, n, h]).astype(np.float64)
    if not np.isfinite(enh).all():
        raise GeoalignError(f"{log.name}: GNSS fixes fall outside the area of use of {crs}")
    return enh, np.asarray(log.gnss.sigma, dtype=np.float64)


def new_store_meta(log: DriveLog, crs: str | None, name: str) -> DatasetMeta:
    """The metadata of a store created by importing ``log`` (no runs yet)."""
    crs = crs or utm_crs_for(float(log.gnss.lat_deg[0]), float(log.gnss.lon_deg[0]))
    check_store_crs(crs)  # the same rule as the aerial import's
    enh, _ = gnss_in_crs(log, crs)
    origin = (float(np.round(enh[0, 0], -2)), float(np.round(enh[0, 1], -2)), float(np.round(enh[0, 2])))
    return DatasetMeta(
        name=name,
        crs=crs,
        origin=origin,
        T_vehicle_lidar=log.T_vehicle_lidar,
        lidar=log.lidar,
        runs=(),
        aerial=(),
        provenance={"generator": "geoalign import"},
    )


def check_same_rig(meta: DatasetMeta, log: DriveLog) -> None:
    if meta.runs and not np.allclose(meta.T_vehicle_lidar, log.T_vehicle_lidar, atol=1e-6):
        raise GeoalignError(
            f"{log.name}: its T_vehicle_lidar differs from the store's; a store holds one sensor rig "
            "(import this log into another store)"
        )


def write_drive(
    root: str | os.PathLike,
    log: DriveLog,
    *,
    run: str | None = None,
    crs: str | None = None,
    force: bool = False,
    progress: Progress | None = None,
) -> ImportedRun:
    """Add ``log`` to the store at ``root`` (created if absent) as run ``run`` (default: the log's name)."""
    root, progress = Path(root), progress or NullProgress()
    name = check_run_name(run or log.name)
    target_meta(root, log, crs=crs, name=name, force=force)  # fail fast, before the odometry
    odometry = log.odometry or _lidar_odometry(log, progress)
    root.mkdir(parents=True, exist_ok=True)
    with store_lock(root, "geoalign import drive"):
        # again under the lock: another import may have changed the store since
        created = not (root / DATASET_YAML).is_file()
        meta = target_meta(root, log, crs=crs, name=name, force=force)
        if created:
            clear_orphan_runs(root)  # run folders of a first import killed before its dataset.yaml
        try:
            return _write_run(root, meta, log, name=name, odometry=odometry, created=created, progress=progress)
        except BaseException:
            if created:  # nothing of a store this import began may stay behind
                shutil.rmtree(root / "runs" / name, ignore_errors=True)
                if holds_only_bookkeeping(root):
                    shutil.rmtree(root, ignore_errors=True)
            raise


def target_meta(root: Path, log: DriveLog, *, crs: str | None, name: str, force: bool) -> DatasetMeta:
    """The metadata the run goes into (a new store's, or the store's), after every check."""
    if not (root / DATASET_YAML).is_file():
        if root.exists() and not holds_only_bookkeeping(root):
            raise GeoalignError(f"{root} is not a dataset store (no {DATASET_YAML}) and not empty: name a new folder")
        return new_store_meta(log, crs, root.name)
    meta = DatasetStore.open(root).meta
    if crs is not None and pyproj.CRS.from_user_input(crs) != pyproj.CRS.from_user_input(meta.crs):
        raise GeoalignError(f"--crs {crs} differs from the store's {meta.crs}; leave --crs out to use the store's")
    check_same_rig(meta, log)
    if any(r.name == name for r in meta.runs) and not force:
        raise GeoalignError(f"run {name!r} is already in {root}; use --force to replace it or --run to name another")
    return meta


def _write_run(
    root: Path, meta: DatasetMeta, log: DriveLog, *, name: str, odometry: Odometry, created: bool, progress: Progress
) -> ImportedRun:
    """The run's folder, then dataset.yaml (the caller holds the store's lock)."""
    enh, sigma = gnss_in_crs(log, meta.crs)
    with atomic_dir(root / "runs" / name, overwrite=True) as tmp:
        write_table(tmp / "gnss.parquet", _gnss_columns(log.gnss.t, enh, sigma))
        write_table(tmp / "odometry.parquet", poses_to_columns(odometry.t, odometry.T_odom_vehicle))
        spins, t_span, dropped = _write_spins(tmp / "spins", log, progress)
    info = RunInfo(name, t_span[0], t_span[1], spins, float(arc_length(enh[:, :2])[-1]))
    runs = tuple(r for r in meta.runs if r.name != name) + (info,)
    T_rig = log.T_vehicle_lidar if not meta.runs else meta.T_vehicle_lidar
    lidar = log.lidar if not meta.runs else meta.lidar
    # what the adapter said about the log (format, source, datum notes) stays with the run
    sources = {**meta.provenance.get("runs", {}), name: {**log.provenance, "odometry": odometry.source}}
    provenance = {**meta.provenance, "runs": sources}
    updated = dataclasses.replace(meta, runs=runs, T_vehicle_lidar=T_rig, lidar=lidar, provenance=provenance)
    DatasetMeta.from_yaml(updated.to_yaml())  # what we write, we can read
    atomic_write_text(root / DATASET_YAML, updated.to_yaml())
    return ImportedRun(root, name, spins, len(enh), info.length_m, odometry.source, created, dropped)


def _gnss_columns(t: np.ndarray, enh: np.ndarray, sigma: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "t": np.asarray(t, dtype=np.float64),
        "easting": enh[:, 0],
        "northing": enh[:, 1],
        "height": enh[:, 2],
        "sigma_e": sigma[:, 0],
        "sigma_n": sigma[:, 1],
        "sigma_u": sigma[:, 2],
    }


def _write_spins(folder: Path, log: DriveLog, progress: Progress) -> tuple[int, tuple[float, float], int]:
    """The log's sweeps as the store's packed spins; points the store cannot hold are dropped."""
    dropped, times = 0, []
    with SpinWriter(folder) as writer, progress.stage(f"spins of {log.name}", len(log.sweeps)) as bar:
        for sweep in log.sweeps:
            xyz = np.asarray(sweep.xyz, dtype=np.float64)
            keep = np.isfinite(xyz).all(axis=1) & (np.abs(xyz).max(axis=1, initial=0.0) < MAX_ABS_XYZ_M - 0.01)
            dropped += int((~keep).sum())
            inten = None if sweep.intensity is None else np.clip(np.asarray(sweep.intensity)[keep], 0, 255)
            ring = None if sweep.ring is None else np.asarray(sweep.ring)[keep]
            writer.append(sweep.t, xyz[keep], intensity=inten, ring=ring)
            times.append(float(sweep.t))
            bar.advance()
    return len(times), (min(times), max(times)), dropped


def _lidar_odometry(log: DriveLog, progress: Progress) -> Odometry:
    from geoalign.ingest.lidar_odometry import lidar_odometry

    return lidar_odometry(log.sweeps, log.T_vehicle_lidar, progress=progress)
