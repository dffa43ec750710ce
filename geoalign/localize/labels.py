"""Label sources: where the localizer's training poses and aerial rasters come from.

A ``LabelSource`` gives, per run, times ``t`` (N,), poses ``T_map_vehicle`` (N,4,4) in the *local*
map frame and 1-sigma ``sigma`` (N,3) of (x, y, yaw), plus the aerial rasters (DSM and
optionally RGB) those poses are consistent with. Alignment stages produce other sources
(map-consistent poses; or warped rasters with vehicle-frame poses); the simulator provides the
truth. Evaluation never compares against labels, only against ``SimTruth``.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore
from geoalign.io.tables import POSE_COLUMNS, columns_to_poses, read_table
from geoalign.localize.config import check_modality
from geoalign.types import TrajectorySet

SIGMA_COLUMNS = ("sigma_x", "sigma_y", "sigma_yaw")


@dataclass(frozen=True)
class RunLabels:
    t: np.ndarray  # (N,) float64 s, strictly increasing
    T_map_vehicle: np.ndarray  # (N,4,4) float64, local map frame
    sigma: np.ndarray  # (N,3) float64: x m, y m, yaw rad (1-sigma)

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.T_map_vehicle.shape != (n, 4, 4) or self.sigma.shape != (n, 3):
            raise GeoalignError(
                f"labels need t (N,), T (N,4,4), sigma (N,3); got {n}, {self.T_map_vehicle.shape}, {self.sigma.shape}"
            )
        if n < 2 or np.any(np.diff(self.t) <= 0):
            raise GeoalignError("labels need at least 2 poses with strictly increasing times")
        if not (np.isfinite(self.T_map_vehicle).all() and np.isfinite(self.sigma).all()):
            raise GeoalignError("labels contain NaN/inf poses or sigmas")

    def at(self, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated poses (M,4,4), sigmas (M,3) and a mask of queries inside the label span."""
        t_query = np.asarray(t_query, dtype=np.float64)
        inside = (t_query >= self.t[0]) & (t_query <= self.t[-1])
        T = interpolate_poses(t_query, self.t, self.T_map_vehicle)
        idx = np.clip(np.searchsorted(self.t, t_query), 0, len(self.t) - 1)
        return T, self.sigma[idx], inside


# LabelSource.orthophoto: the store's orthophoto, or vehicle-to-map's aligned to its poses (DSM frame)
DELIVERED, ALIGNED = "delivered", "vehicle-to-map"


@dataclass(frozen=True, eq=False)
class LabelSource:
    """Per-run labels plus the aerial rasters they are consistent with."""

    name: str
    runs: dict[str, RunLabels]
    dsm: Raster
    rgb: Raster | None = None
    # The truth frame estimates are judged in: "map" (aerial data as stored), "world", or
    # "self-consistent" (map-to-vehicle: rasters warped to the graph's frame, which has no truth of
    # its own: such models are evaluated with the truth labels on the aerial map as delivered).
    truth_frame: str = "map"
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # map coordinates of the local frame
    note: str = field(default="")
    # which orthophoto ``rgb`` is: "delivered" (the store's), "vehicle-to-map" (aligned to the
    # map-consistent poses, in the DSM's frame) or "map-to-vehicle" (warped to the drives' frame)
    orthophoto: str = DELIVERED

    def run(self, name: str) -> RunLabels:
        if name not in self.runs:
            raise GeoalignError(f"label source {self.name!r} has no labels for run {name!r}")
        return self.runs[name]

    def digest(self) -> str:
        """A short digest of the poses (cache key: relative poses shape the online raster) and of
        the orthophoto where it is not the delivered one (a checkpoint trained on one orthophoto
        does not resume on another)."""
        h = hashlib.sha256(self.name.encode())
        if self.orthophoto != DELIVERED:
            h.update(self.orthophoto.encode())
        for run in sorted(self.runs):
            lab = self.runs[run]
            h.update(run.encode())
            h.update(np.ascontiguousarray(lab.t).tobytes())
            h.update(np.ascontiguousarray(lab.T_map_vehicle).tobytes())
        return h.hexdigest()[:12]


def store_rasters(store: DatasetStore, modality: str) -> tuple[Raster, Raster | None]:
    """The store's DSM and, when the modality needs it, its orthophoto."""
    check_modality(modality)
    store.require_aerial("the localizer")
    rgb = store.read_rgb() if "rgb" in modality else None
    return store.read_dsm(), rgb


def labels_from_poses(
    store: DatasetStore,
    name: str,
    poses: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    modality: str,
    default_sigma: tuple[float, float, float] = (0.1, 0.1, math.radians(0.2)),
    dsm: Raster | None = None,
    rgb: Raster | None = None,
    truth_frame: str = "map",
) -> LabelSource:
    """A label source from in-memory poses ``{run: (t, T_map_vehicle, sigma or None)}``."""
    store_dsm, store_rgb = (dsm, rgb) if dsm is not None else store_rasters(store, modality)
    if "rgb" in modality and store_rgb is None:
        raise GeoalignError(f"modality {modality!r} needs an RGB raster")
    runs = {}
    for run, (t, T, sigma) in poses.items():
        store.meta.run(run)  # unknown run: clear error
        t = np.asarray(t, dtype=np.float64)
        sig = np.tile(default_sigma, (len(t), 1)) if sigma is None else np.asarray(sigma, dtype=np.float64)
        runs[run] = RunLabels(t, np.asarray(T, dtype=np.float64), sig)
    if not runs:
        raise GeoalignError(f"label source {name!r} has no runs")
    return LabelSource(name, runs, store_dsm, store_rgb, truth_frame, tuple(store.origin))


def labels_from_trajectories(
    store: DatasetStore, name: str, trajectories: TrajectorySet, modality: str, **kwargs
) -> LabelSource:
    """Labels from a graph-like stage's trajectories: sigma (x, y, yaw) are the body-frame marginal
    sigmas (tx, ty, rz)."""
    poses = {tr.run: (tr.t, tr.T, tr.sigma[:, [3, 4, 2]]) for tr in trajectories}
    return labels_from_poses(store, name, poses, modality, **kwargs)


def labels_from_poses_parquet(
    store: DatasetStore, path: str | os.PathLike, modality: str, name: str | None = None, **kwargs
) -> LabelSource:
    """Labels from a pose table (t, x, y, z, qx, qy, qz, qw; local map frame).

    Optional columns: ``run`` (else each row goes to the run whose time span holds it) and
    ``sigma_x``, ``sigma_y``, ``sigma_yaw`` (m, m, rad; else ``default_sigma``).
    """
    path = Path(path)
    cols = read_table(path, list(POSE_COLUMNS))
    t, T = columns_to_poses(cols, where=str(path))
    # the graph stages' schema names the body-frame tangent: tx along, ty across, rz yaw
    names = SIGMA_COLUMNS if all(c in cols for c in SIGMA_COLUMNS) else ("sigma_tx", "sigma_ty", "sigma_rz")
    sigma = np.column_stack([cols[c] for c in names]).astype(np.float64) if all(c in cols for c in names) else None
    runs = np.asarray(cols["run"]).astype(str) if "run" in cols else _runs_by_time(store, t, path)
    poses = {}
    for run in dict.fromkeys(runs):
        m = runs == run
        order = np.argsort(t[m], kind="stable")
        poses[run] = (t[m][order], T[m][order], None if sigma is None else sigma[m][order])
    return labels_from_poses(store, name or path.parent.name or path.stem, poses, modality, **kwargs)


def _runs_by_time(store: DatasetStore, t: np.ndarray, where: Path) -> np.ndarray:
    out = np.full(len(t), "", dtype=object)
    for info in store.meta.runs:
        out[(t >= info.t_start - 1e-6) & (t <= info.t_end + 1e-6)] = info.name
    if np.any(out == ""):
        raise GeoalignError(f"{where}: {int(np.sum(out == ''))} pose(s) fall outside every run's time span")
    return out.astype(str)
