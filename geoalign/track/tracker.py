"""The streaming tracker: one 0.5 s window in, one pose out.

``Tracker(model, maps, T_vehicle_lidar, prior=...)`` starts from a GNSS-like prior (up to a few
metres and degrees off). ``step(window)``:

1. builds the window's online raster from its spins placed with the window's own odometry;
2. predicts the filter with the odometry increment since the previous window;
3. localizes the window with the learned model around the predicted pose: the normal search
   window while tracking; while acquiring or lost, first a wide search (the same model on a
   larger aerial patch, whose cost-volume peak is the coarse pose, radius from the covariance),
   then the normal search around that peak;
4. while tracking, checks an estimate from the gate's tail (``verify_probability``), and every
   estimate after a contradicted one, by a wide search around the same pose: if its peak lies
   beyond the normal search window, a better match lies where the narrow search could not see,
   and the estimate is not believed (a rejection);
5. hands the estimate, with the model's sigma (times the model's calibration, if it has one), to
   the ``TrackFilter``: gate, update, loss, re-acquisition.

It never reads labels or truth: a ROS node or a replay tool can drive it with live data.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.stats import chi2

from geoalign.errors import GeoalignError
from geoalign.localize import se2
from geoalign.localize.config import LocalizerConfig
from geoalign.localize.infer import Estimate, localize
from geoalign.localize.model import Localizer
from geoalign.localize.raster import AerialMaps, accumulate_points, aerial_patch, rasterize
from geoalign.track.config import TrackerConfig
from geoalign.track.filter import FilterStep, Measurement, TrackFilter
from geoalign.track.window import TrackWindow, ground_height

if TYPE_CHECKING:
    from geoalign.localize.baseline import NCCBaseline


def sigma_floor(mcfg: LocalizerConfig, cfg: TrackerConfig) -> np.ndarray:
    """(3,) the lowest sigma the tracker believes of a matcher on this grid (x m, y m, yaw rad)."""
    yaws = mcfg.yaws_rad()
    step = float(np.diff(yaws).min()) if len(yaws) > 1 else math.radians(mcfg.yaw_range_deg)
    return cfg.sigma_floor_cells * np.array([mcfg.grid_m, mcfg.grid_m, step])


def believed_sigma(sigma: np.ndarray, floor: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The matcher's sigma as the filter uses it: floored, scaled by its calibration, and floored
    again. The calibration is measured where the model trained; a scale below one there must not
    make the filter believe less than the floor where it did not (docs/notes/tracking.md, the floor)."""
    return np.maximum(np.maximum(sigma, floor) * scale, floor)


@dataclass(frozen=True)
class PendingWindow:
    """A step between ``Tracker.begin`` and ``Tracker.finish``: the inputs of its narrow inference."""

    window: TrackWindow
    start: float  # perf_counter at the step's start
    online: np.ndarray  # (4, n, n) online raster
    z: float | None  # the vehicle height used (None: none known yet)
    wide: bool  # searched wide first (acquiring or lost)
    prior: np.ndarray | None  # (3,) the pose searched around (the wide peak, else the prediction)
    patch: np.ndarray | None  # (C, m, m) the aerial patch there; None: no inference this window


@dataclass(frozen=True)
class TrackEstimate:
    """The tracker's answer for one window (SE(2) poses in the local map frame)."""

    t: float
    pose: np.ndarray  # (3,) filtered pose (the odometry's prediction while lost)
    sigma: np.ndarray  # (3,) its 1-sigma x m, y m, yaw rad (vehicle frame)
    cov: np.ndarray  # (3,3)
    accepted: bool  # this window's measurement updated the filter
    lost: bool  # not tracking after this window (acquiring or lost)
    mode: str  # acquiring | tracking | lost
    reacquired: bool
    mahalanobis2: float
    measurement: np.ndarray | None  # (3,) the model's pose for this window, if it gave one
    measurement_sigma: np.ndarray | None  # (3,) its (calibrated) 1-sigma
    wide: bool  # the window was searched wide
    seconds: float  # compute time of the whole step (raster, patch, inference, filter)
    z: float  # the vehicle height used for the aerial patch (local frame; NaN: none known yet)
    spin: int = -1
    verified: bool = False  # a verification search checked the measurement (see ``Tracker``)


class Tracker:
    """See the module docstring. ``sigma_scale``: per-axis factors on the model's sigma
    (``calibration.read_sigma_scale``); ``prior_sigma``: the cold-start 1-sigma (x m, y m,
    yaw rad), default the config's; ``device``: moves the model there first;
    ``error_correlation``: (share (3,), length m) of the matcher's errors that persist from window
    to window (``calibration.read_error_correlation``; ``PoseEKF``), default none."""

    def __init__(
        self,
        model: Localizer | NCCBaseline,
        maps: AerialMaps,
        T_vehicle_lidar: np.ndarray,
        *,
        prior: np.ndarray,
        cfg: TrackerConfig | None = None,
        sigma_scale: np.ndarray | None = None,
        prior_sigma: np.ndarray | None = None,
        device: str | torch.device | None = None,
        error_correlation: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        # device: where the model runs ("cpu", "cuda"); None leaves it where it is
        self.model, self.maps = (model if device is None else model.to(device)).eval(), maps
        self.cfg = cfg or TrackerConfig()
        self.mcfg: LocalizerConfig = model.cfg
        self.modality: str = model.modality
        maps.channels_available(self.modality)
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=np.float64)
        self.sigma_scale = np.ones(3) if sigma_scale is None else np.asarray(sigma_scale, dtype=np.float64)
        if prior_sigma is None:
            prior_sigma = np.array(
                [self.cfg.prior_sigma_m, self.cfg.prior_sigma_m, math.radians(self.cfg.prior_sigma_deg)]
            )
        use = error_correlation is not None and self.cfg.correlated_errors
        share, length = error_correlation if use else (None, np.inf)  # type: ignore[misc]
        self.filter = TrackFilter(
            self.cfg, np.asarray(prior, dtype=np.float64), np.diag(np.asarray(prior_sigma) ** 2), share, length
        )
        self._last_odometry: np.ndarray | None = None
        self._z: float | None = None  # the last height used, and the odometry's height then
        self._z_odometry: float | None = None
        self._edge_xy = (self.mcfg.search_px - self.cfg.edge_cells) * self.mcfg.grid_m
        self.sigma_floor = sigma_floor(self.mcfg, self.cfg)
        self._verify_above = float(chi2.ppf(self.cfg.verify_probability, df=3))
        self._contradicted = False  # the last verification found a better match elsewhere
        yaws = self.mcfg.yaws_rad()
        self._edge_yaw = float(np.max(np.abs(yaws))) - 0.5 * float(np.diff(yaws).min() if len(yaws) > 1 else 0.0)

    # --- one window --------------------------------------------------------------------------------

    def step(self, window: TrackWindow) -> TrackEstimate:
        pending = self.begin(window)
        est = None
        if pending.patch is not None:
            try:
                est = localize(self.model, pending.online, pending.patch)
            except GeoalignError:
                est = None
        return self.finish(pending, est)

    def begin(self, window: TrackWindow) -> PendingWindow:
        """Everything of a step before the narrow inference: the odometry prediction, the online
        raster, the height, the wide search while not tracking, and the aerial patch around the
        pose to search from (None where there is none to search: off the map, no points, no
        height). ``BatchTracker`` runs the inference of many of these in one model call."""
        start = time.perf_counter()
        now = window.odometry[-1]
        if self._last_odometry is not None:
            increment = se2.relative(se2.from_se3(self._last_odometry), se2.from_se3(now))
            self.filter.predict(increment)
        self._last_odometry = now
        predicted = self.filter.pose.copy()
        wide = self.filter.searching
        online = self.online_raster(window)
        z = self._height(window, online, predicted)
        prior, patch = None, None
        if z is not None and bool((online[3] > 0).any()):
            try:
                prior = self._wide_peak(online, predicted, z, self.filter.search_radius_m()) if wide else predicted
                patch = aerial_patch(self.maps, prior, z, self.modality, self.mcfg).data
            except GeoalignError:
                prior, patch = None, None
        return PendingWindow(window, start, online, z, wide, prior, patch)

    def finish(self, pending: PendingWindow, est: Estimate | None, seconds: float | None = None) -> TrackEstimate:
        """The step after the inference: the model's estimate (prior frame; None: it gave none)
        to a measurement, the filter's gate and update. ``seconds``: the step's compute time when
        the caller measured it (a batch), else from ``begin`` on."""
        measured = None if est is None or pending.prior is None else self._measurement(pending.prior, est)
        verified = measured is not None and self._needs_verification(measured)
        if verified:
            measured = self._verify(pending, measured)  # type: ignore[arg-type]
            self._contradicted = not measured.valid
        result: FilterStep = self.filter.correct(measured)
        if result.mode != "tracking":
            self._contradicted = False  # a new track starts from its own re-acquisition
        window, z = pending.window, pending.z
        return TrackEstimate(
            t=window.t,
            pose=result.pose,
            sigma=np.sqrt(np.diag(result.cov)),
            cov=result.cov,
            accepted=result.accepted,
            lost=result.lost,
            mode=result.mode,
            reacquired=result.reacquired,
            mahalanobis2=result.mahalanobis2,
            measurement=None if measured is None else measured.pose,
            measurement_sigma=None if measured is None else measured.sigma,
            wide=pending.wide,
            seconds=time.perf_counter() - pending.start if seconds is None else seconds,
            z=float("nan") if z is None else z,
            spin=window.spin,
            verified=verified,
        )

    def _needs_verification(self, z: Measurement) -> bool:
        """Whether a valid measurement the gate would take, while tracking, lies past the
        verification quantile or follows a contradicted one (a track that is off can be matched
        confidently at its wrong place: one contradiction keeps every window checked until a
        check agrees)."""
        if self.filter.mode != "tracking" or not z.valid:
            return False
        d2 = self.filter.mahalanobis2(z)
        if d2 > self.filter.gate:  # the gate rejects it anyway
            return False
        return self._contradicted or d2 > self._verify_above

    def _verify(self, pending: PendingWindow, z: Measurement) -> Measurement:
        """``z`` checked by a wide search around the pose the narrow one searched from: invalid
        (a rejection) where the wide peak lies beyond the narrow search window. One such window
        costs the filter nothing but an update; ``lost_after`` in a row declare the track lost,
        and the lost track's own wide search re-acquires it."""
        assert pending.prior is not None and pending.z is not None  # a measurement was made
        try:
            peak = self._wide_peak(pending.online, pending.prior, pending.z, self.filter.search_radius_m())
        except GeoalignError:  # the wide patch leaves the map: nothing to check against
            return z
        offset = se2.relative(pending.prior, peak)
        if np.all(np.abs(offset[:2]) <= self._edge_xy):
            return z
        return replace(z, valid=False)

    def _height(self, window: TrackWindow, online: np.ndarray, pose: np.ndarray) -> float | None:
        """The window's own height, else the ground it sees against the DSM, carried by the
        odometry's height change where the reading jumps (a bridge or a roof over the road);
        None before any reading."""
        if window.z is not None:
            return float(window.z)
        reading = ground_height(self.maps, online, pose, self.mcfg)
        carried = None
        if self._z is not None and self._z_odometry is not None:
            carried = self._z + float(window.odometry[-1][2, 3] - self._z_odometry)
        if math.isfinite(reading) and (carried is None or abs(reading - carried) <= self.cfg.height_jump_m):
            z: float | None = reading
        else:
            z = carried
        if z is not None:
            self._z, self._z_odometry = z, float(window.odometry[-1][2, 3])
        return z

    def online_raster(self, window: TrackWindow) -> np.ndarray:
        """(4, n, n) online raster of the window, its spins placed with its odometry."""
        xyz, intensity = accumulate_points(window.spins, window.odometry, window.odometry[-1], self.T_vehicle_lidar)
        return rasterize(xyz, intensity, self.mcfg)

    def _measurement(self, prior: np.ndarray, est: Estimate) -> Measurement:
        """The model's estimate around ``prior`` as a map-frame measurement, its sigma floored and
        calibrated; invalid with its peak at the search window's edge (the true one may lie outside)."""
        offset = np.array(est[:3])
        valid = bool(np.all(np.abs(offset[:2]) <= self._edge_xy) and abs(offset[2]) <= self._edge_yaw)
        sigma = believed_sigma(np.array(est[3:]), self.sigma_floor, self.sigma_scale)
        return Measurement(se2.compose(prior, offset), sigma, valid)

    @torch.no_grad()
    def _wide_peak(self, online: np.ndarray, prior: np.ndarray, z: float, radius_m: float) -> np.ndarray:
        """The pose of the cost-volume peak over a ±radius_m search (the model on a larger patch:
        both encoders are fully convolutional and the correlation takes any patch size)."""
        half = int(math.ceil(radius_m / self.mcfg.grid_m))
        size = self.mcfg.raster_px + 2 * half
        patch = aerial_patch(self.maps, prior, z, self.modality, self.mcfg, size_px=size)
        dev = next(iter(self.model.buffers())).device
        on = torch.as_tensor(online, dtype=torch.float32)[None].to(dev)
        ae = torch.as_tensor(patch.data, dtype=torch.float32)[None].to(dev)
        if not (on[:, 3] > 0).any():
            raise GeoalignError("the online raster is empty")
        prob = self.model(on, ae)["prob"][0].float().cpu().numpy()  # (K, 2h+1, 2h+1)
        k, i, j = np.unravel_index(int(np.argmax(prob)), prob.shape)
        yaws = self.mcfg.yaws_rad()
        offset = np.array([(i - half) * self.mcfg.grid_m, (j - half) * self.mcfg.grid_m, float(yaws[k])])
        return se2.compose(prior, offset)
