"""Many tracks, one model call per step: ``BatchTracker`` steps B independent ``Tracker``s (B
vehicles, or B stretches of a log replayed at once) and runs their narrow inferences as one batch.

Each track keeps its own filter, odometry and height; only the model's forward pass is shared.
Every module of the localizer acts per sample (GroupNorm, one correlation group per item), so a
batched track equals the same track stepped alone to float rounding (tests/test_track_batch.py).
The rare wide searches (cold start, a lost track) take a larger patch and stay single calls.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from geoalign.errors import GeoalignError
from geoalign.localize.infer import Estimate, localize, localize_batch
from geoalign.localize.raster import AerialMaps
from geoalign.track.config import TrackerConfig
from geoalign.track.tracker import PendingWindow, Tracker, TrackEstimate
from geoalign.track.window import TrackWindow

if TYPE_CHECKING:
    from geoalign.localize.baseline import NCCBaseline
    from geoalign.localize.model import Localizer


class BatchTracker:
    """B tracks on one model and one aerial map. ``priors`` (B,3): each track's cold-start pose
    (local map frame); the other arguments as ``Tracker``'s, shared by all. ``device``: where the
    model runs ("cpu", "cuda"; None: where it is)."""

    def __init__(
        self,
        model: Localizer | NCCBaseline,
        maps: AerialMaps,
        T_vehicle_lidar: np.ndarray,
        *,
        priors: np.ndarray,
        cfg: TrackerConfig | None = None,
        sigma_scale: np.ndarray | None = None,
        prior_sigma: np.ndarray | None = None,
        device: str | torch.device | None = None,
        error_correlation: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        priors = np.asarray(priors, dtype=np.float64)
        if priors.ndim != 2 or priors.shape[1] != 3 or len(priors) == 0:
            raise GeoalignError(f"priors must be (B, 3) with B >= 1, got {priors.shape}")
        self.model = (model if device is None else model.to(device)).eval()
        self.tracks = [
            Tracker(
                self.model,
                maps,
                T_vehicle_lidar,
                prior=p,
                cfg=cfg,
                sigma_scale=sigma_scale,
                prior_sigma=prior_sigma,
                error_correlation=error_correlation,
            )
            for p in priors
        ]

    def __len__(self) -> int:
        return len(self.tracks)

    def step(self, windows: Sequence[TrackWindow | None]) -> list[TrackEstimate | None]:
        """One window per track (None: that track has none this step and is left as it is) ->
        one estimate per track (None where no window was given). Every track's ``seconds`` is the
        whole batch step's compute time divided by the windows in it (the cost per window)."""
        if len(windows) != len(self.tracks):
            raise GeoalignError(f"{len(windows)} windows for {len(self.tracks)} tracks")
        start = time.perf_counter()
        pending: list[PendingWindow | None] = [
            None if w is None else t.begin(w) for t, w in zip(self.tracks, windows, strict=True)
        ]
        ready = [i for i, p in enumerate(pending) if p is not None and p.patch is not None]
        estimates: dict[int, Estimate | None] = dict.fromkeys(range(len(self.tracks)))
        if ready:
            online = np.stack([pending[i].online for i in ready])  # type: ignore[union-attr]
            patches = np.stack([pending[i].patch for i in ready])  # type: ignore[union-attr,misc]
            try:
                estimates.update(zip(ready, localize_batch(self.model, online, patches), strict=True))
            except GeoalignError:  # one bad input (NaN): each alone, as single trackers would
                for i in ready:
                    estimates[i] = self._single(pending[i])  # type: ignore[arg-type]
        out = [
            None if p is None else t.finish(p, estimates[i])
            for i, (t, p) in enumerate(zip(self.tracks, pending, strict=True))
        ]
        seconds = (time.perf_counter() - start) / max(sum(p is not None for p in pending), 1)
        return [None if e is None else dataclasses.replace(e, seconds=seconds) for e in out]

    def _single(self, pending: PendingWindow) -> Estimate | None:
        try:
            return localize(self.model, pending.online, pending.patch)
        except GeoalignError:
            return None
