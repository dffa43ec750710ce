"""Labels from the simulator's truth: the true poses in the map frame (``truth``) or in the world
frame against the unaligned aerial data (``world``), and the truth a localizer is scored against."""

from __future__ import annotations

import math

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.config import check_modality
from geoalign.localize.labels import ALIGNED, DELIVERED, LabelSource, RunLabels, store_rasters
from geoalign.sim.truth import SimTruth

# Truth labels are exact; this small sigma only feeds the sigma target (which is floored anyway).
TRUTH_SIGMA = (0.05, 0.05, math.radians(0.1))


def truth_modality(modality: str, orthophoto: str = DELIVERED) -> str:
    """Which misregistration field the truth of ``modality`` follows (rgb+dsm: the DSM's; any
    modality on vehicle-to-map's aligned orthophoto, which is in the DSM's frame: the DSM's)."""
    return "rgb" if check_modality(modality) == "rgb" and orthophoto != ALIGNED else "dsm"


def truth_labels(
    store: DatasetStore,
    modality: str,
    sigma: tuple[float, float, float] = TRUTH_SIGMA,
    orthophoto: Raster | None = None,
) -> LabelSource:
    """The simulator's truth in the map frame (``SimTruth.map_poses``) with a small fixed sigma.
    ``orthophoto``: one already in the DSM's frame (vehicle-to-map's aligned one) in place of the
    store's; the truth then follows the DSM for every modality."""
    dsm, rgb = store_rasters(store, modality)
    which = ALIGNED if orthophoto is not None and rgb is not None else DELIVERED
    frame = truth_modality(modality, which)
    truth = SimTruth.of(store)
    runs = {}
    for run in store.run_names:
        t, T = truth.map_poses(run, frame)
        runs[run] = RunLabels(t, T, np.tile(np.asarray(sigma, dtype=np.float64), (len(t), 1)))
    rgb = orthophoto if which == ALIGNED else rgb
    return LabelSource(f"truth-{frame}", runs, dsm, rgb, "map", tuple(store.origin), orthophoto=which)


def world_truth_labels(
    store: DatasetStore, modality: str, sigma: tuple[float, float, float] = TRUTH_SIGMA
) -> LabelSource:
    """True world poses against the unaligned aerial data: perfect vehicle poses, *no alignment*.

    For experiments: they differ from the map-frame truth by exactly the misregistration.
    """
    truth = SimTruth.of(store)
    runs = {}
    for run in store.run_names:
        t, T = truth.world_poses(run)
        runs[run] = RunLabels(t, T, np.tile(np.asarray(sigma, dtype=np.float64), (len(t), 1)))
    dsm, rgb = store_rasters(store, modality)
    return LabelSource("world-truth", runs, dsm, rgb, "map", tuple(store.origin), "no alignment")


def truth_se2(store: DatasetStore, labels: LabelSource, modality: str, runs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """SE(2) truth at the sample times, in the frame ``labels`` are judged in: map (or world)."""
    if labels.truth_frame not in ("map", "world"):
        raise GeoalignError(
            f"labels {labels.name!r} live in the {labels.truth_frame} frame, which has no truth to "
            "score against: evaluate with --labels truth (the aerial map as delivered)"
        )
    truth = SimTruth.of(store)
    out = np.zeros((len(t), 3))
    for run in np.unique(runs):
        m = runs == run
        tt, T = (
            truth.world_poses(run)
            if labels.truth_frame == "world"
            else truth.map_poses(run, truth_modality(modality, labels.orthophoto))
        )
        out[m] = se2.from_se3(interpolate_poses(t[m], tt, T))
    return out
