"""Reading the simulator's truth back from a store: only tests and evaluation do this."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from geoalign.displacement import DisplacementField, field_from_raster
from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses
from geoalign.io.raster import read_raster
from geoalign.io.store import DatasetStore
from geoalign.io.tables import read_table
from geoalign.sim.mesh import SceneMesh
from geoalign.sim.scene import KINDS
from geoalign.sim.seams import PiecewiseOffsets, SeamedField


@dataclass(frozen=True)
class SimTruth:
    store: DatasetStore

    @staticmethod
    def of(store: DatasetStore) -> SimTruth:
        if not store.has_truth:
            raise GeoalignError(f"{store.root} has no truth/ (only simulated stores do)")
        return SimTruth(store)

    def _raster_field(self, stem: str) -> DisplacementField:
        r = read_raster(self.store.truth_path(f"{stem}.tif"))
        return field_from_raster(r.data, r.transform, self.store.meta.origin[:2])

    def _field(self, name: str) -> DisplacementField:
        """The misregistration as the simulator applied it: the stored raster, or, for a world with
        tile and strip seams, its smooth part and the seams exactly (``SeamedField``)."""
        stem = f"misregistration_{name}"
        seams = self.store.root / "truth" / f"{stem}_seams.json"
        if not seams.is_file():
            return self._raster_field(stem)
        return SeamedField.of(self._raster_field(f"{stem}_smooth"), PiecewiseOffsets.from_json(seams.read_text()))

    @cached_property
    def field_dsm(self) -> DisplacementField:
        return self._field("dsm")

    @cached_property
    def field_rgb(self) -> DisplacementField:
        return self._field("rgb")

    def scene(self, epoch: str) -> SceneMesh:
        """The scene mesh at ``epoch``: "drive" or "aerial"."""
        return SceneMesh.load_npz(self.store.truth_path(f"scene_{epoch}.npz"))

    @cached_property
    def objects(self) -> dict[str, np.ndarray]:
        cols = read_table(self.store.truth_path("objects.parquet"))
        cols["kind_name"] = np.array([KINDS[k] for k in cols["kind"]])
        return cols

    def world_poses(self, run: str) -> tuple[np.ndarray, np.ndarray]:
        return self.store.read_truth_poses(run)

    def world_poses_at(self, run: str, t: np.ndarray) -> np.ndarray:
        """T_world_vehicle (N,4,4) at times ``t`` (interpolated between the 10 Hz truth)."""
        return interpolate_poses(t, *self.world_poses(run))

    def map_poses_at(self, run: str, t: np.ndarray) -> np.ndarray:
        """T_map_vehicle_true (N,4,4, local map frame, DSM's misregistration) at times ``t``."""
        return self.field_dsm.transform_poses(self.world_poses_at(run, t))

    def point_error(self, run: str, t: float, T_map_vehicle: np.ndarray, c: np.ndarray) -> np.ndarray:
        """(2,) map-frame horizontal error of an estimate ``T_map_vehicle`` at time ``t`` where it
        places the vehicle-frame point ``c`` (a registration's feature centre): T·c minus where the
        misregistered map truly shows that point."""
        T_world = self.world_poses_at(run, np.array([t]))[0]
        true_map = self.field_dsm.apply((T_world[:3, :3] @ c + T_world[:3, 3])[None])[0]
        return (T_map_vehicle[:3, :3] @ c + T_map_vehicle[:3, 3] - true_map)[:2]

    def map_poses(self, run: str, modality: str = "dsm") -> tuple[np.ndarray, np.ndarray]:
        """T_map_vehicle_true (local map frame) against the DSM's or the RGB's misregistration."""
        t, T = self.world_poses(run)
        field = self.field_dsm if modality == "dsm" else self.field_rgb
        return t, field.transform_poses(T)


def no_alignment_label_error(truth: SimTruth, modality: str = "dsm") -> dict[str, float]:
    """What a "no alignment" label (the true world pose used against the aerial map as delivered)
    carries at every 10 Hz drive pose: the misregistration there, horizontally. ``rms_m`` splits
    into the constant part (``mean_m``, the norm of the mean offset: what a matcher could learn
    as a bias) and the varying rest (``varying_rms_m``): rms² = mean² + varying_rms²."""
    field = truth.field_dsm if modality == "dsm" else truth.field_rgb
    xy = np.vstack([truth.world_poses(run)[1][:, :2, 3] for run in truth.store.run_names])
    d = field.displacement(xy)[:, :2]
    mean = d.mean(axis=0)
    yaw = np.degrees(field.local_yaw(xy))
    return {
        "poses": float(len(xy)),
        "rms_m": float(np.sqrt(np.mean(np.sum(d**2, axis=1)))),
        "mean_m": float(np.hypot(*mean)),
        "mean_dx_m": float(mean[0]),
        "mean_dy_m": float(mean[1]),
        "varying_rms_m": float(np.sqrt(np.mean(np.sum((d - mean) ** 2, axis=1)))),
        "max_m": float(np.hypot(d[:, 0], d[:, 1]).max()),
        "yaw_rms_deg": float(np.sqrt(np.mean(yaw**2))),
    }
