"""Where localizers fail, from the simulator's objects: under the overpass, far from buildings on the
arterial, next to a building that changed between the drives and the aerial capture."""

from __future__ import annotations

import numpy as np

from geoalign.io.store import DatasetStore
from geoalign.sim.truth import SimTruth


def failure_places(store: DatasetStore, xy: np.ndarray) -> dict[str, tuple[int, str]]:
    """The spin index per failure mode, with a note on how it was chosen (anywhere in the world:
    the held-out region need not hold the overpass)."""
    obj = SimTruth.of(store).objects
    kind = obj["kind_name"]
    centres = np.column_stack([obj["x"], obj["y"]])  # world frame = the local frame's axes

    def distances(mask: np.ndarray) -> np.ndarray:
        return np.min(np.linalg.norm(xy[:, None, :] - centres[mask][None], axis=2), axis=1)

    out = {}
    if (kind == "overpass").any():
        d = distances(kind == "overpass")
        out["underpass"] = (int(np.argmin(d)), f"{d.min():.0f} m from the overpass")
    building = kind == "building"
    if building.any():
        d = distances(building)
        out["feature-poor arterial"] = (int(np.argmax(d)), f"{d.max():.0f} m from the nearest building")
    changed = (np.asarray(obj["in_drive"]) != np.asarray(obj["in_aerial"])) & building
    if changed.any():
        d = distances(changed)
        out["changed scene"] = (
            int(np.argmin(d)),
            f"{d.min():.0f} m from a building that differs between the drives and the aerial capture",
        )
    return out
