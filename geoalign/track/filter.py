"""The tracking filter's logic: odometry prediction, the Mahalanobis gate, loss and re-acquisition.

``TrackFilter`` holds a ``PoseEKF`` and one of three modes:

- ``acquiring`` (the cold start) and ``lost``: the tracker searches wide around the predicted
  pose. A search result becomes a *candidate*, carried forward by the odometry; the next result
  that agrees with it (their difference against the odometry between them passes the gate)
  restarts the filter there: two independent windows must agree before one is believed.
- ``tracking``: each measurement is gated by its Mahalanobis distance under S = P + R against the
  chi-square(3) quantile; an accepted one updates the filter, ``lost_after`` rejections in a row
  declare the track lost. An invalid measurement (its peak at the search window's edge, or
  contradicted by the tracker's verification search) is a rejection whatever its distance.

It knows nothing of the model: measurements are poses with sigmas, so it is tested on synthetic
ones (tests/test_track.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from geoalign.track.config import TrackerConfig
from geoalign.track.ekf import PoseEKF, log_between, mahalanobis2

MODES = ("acquiring", "tracking", "lost")


@dataclass(frozen=True)
class Measurement:
    """A pose measured in the map frame with its 1-sigma (x m, y m, yaw rad) in its own frame;
    ``valid=False`` when the matcher gave nothing usable (its peak at the search window's edge)."""

    pose: np.ndarray
    sigma: np.ndarray
    valid: bool = True

    @property
    def cov(self) -> np.ndarray:
        return np.diag(np.asarray(self.sigma, dtype=np.float64) ** 2)


@dataclass(frozen=True)
class FilterStep:
    """What one window did to the filter."""

    pose: np.ndarray  # (3,) the filtered (or, while not tracking, the predicted) pose
    cov: np.ndarray  # (3,3) its covariance (body frame)
    mode: str  # after this window: acquiring | tracking | lost
    accepted: bool  # the measurement updated the filter (or restarted it)
    reacquired: bool  # this window ended an acquisition or a loss
    mahalanobis2: float  # the measurement's squared distance under S (NaN when not gated)

    @property
    def lost(self) -> bool:
        return self.mode != "tracking"


def odometry_cov(increment: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    """Process noise Q of one odometry increment (x, y, yaw), in the frame of its end."""
    dist = float(np.hypot(increment[0], increment[1]))
    s_xy = np.sqrt(
        (cfg.odom_sigma_fraction * dist) ** 2
        + cfg.odom_sigma_sqrt_m**2 * dist
        + cfg.odom_sigma_floor_m**2
        + cfg.process_sigma_m**2
    )
    s_yaw = np.sqrt(
        np.radians(cfg.odom_sigma_yaw_deg_per_m * dist) ** 2
        + np.radians(cfg.odom_sigma_floor_deg) ** 2
        + np.radians(cfg.process_sigma_deg) ** 2
    )
    return np.diag([s_xy**2, s_xy**2, s_yaw**2])


class TrackFilter:
    """See the module docstring. Start it from a prior pose and covariance (mode ``acquiring``)."""

    def __init__(
        self,
        cfg: TrackerConfig,
        prior_pose: np.ndarray,
        prior_cov: np.ndarray,
        bias_share: np.ndarray | None = None,
        bias_length_m: float | np.ndarray = float("inf"),
    ) -> None:
        """``bias_share``, ``bias_length_m``: the matcher's correlated errors (``PoseEKF``;
        ``calibration.read_error_correlation``); none by default."""
        self.cfg = cfg
        self.ekf = PoseEKF(prior_pose, prior_cov, bias_share, bias_length_m)
        self.mode = "acquiring"
        self.rejections = 0
        self.candidate: PoseEKF | None = None
        self.gate = float(chi2.ppf(cfg.gate_probability, df=3))

    @property
    def pose(self) -> np.ndarray:
        return self.ekf.pose

    @property
    def cov(self) -> np.ndarray:
        return self.ekf.cov

    @property
    def searching(self) -> bool:
        """Whether the next window needs a wide search (acquiring or lost)."""
        return self.mode != "tracking"

    def search_radius_m(self) -> float:
        """Half-width of the wide search: three sigma of the predicted position, within bounds."""
        three_sigma = 3.0 * float(np.sqrt(np.max(np.linalg.eigvalsh(self.cov[:2, :2]))))
        return float(np.clip(three_sigma, self.cfg.wide_search_m, self.cfg.wide_search_max_m))

    def predict(self, increment: np.ndarray) -> None:
        """Move the state (and a re-acquisition candidate) by one odometry increment."""
        q = odometry_cov(increment, self.cfg)
        self.ekf.predict(increment, q)
        if self.candidate is not None:
            self.candidate.predict(increment, q)

    def correct(self, z: Measurement | None) -> FilterStep:
        """Gate and fuse one window's measurement (``None``: the window gave none)."""
        if self.mode == "tracking":
            return self._track(z)
        return self._search(z)

    def _step(self, accepted: bool, reacquired: bool, d2: float) -> FilterStep:
        return FilterStep(self.pose.copy(), self.cov.copy(), self.mode, accepted, reacquired, d2)

    def mahalanobis2(self, z: Measurement) -> float:
        """The measurement's squared distance from the state under S = P + R."""
        nu, s = self.ekf.innovation(z.pose, z.cov)
        return mahalanobis2(nu, s)

    def _track(self, z: Measurement | None) -> FilterStep:
        d2 = float("nan")
        if z is not None:
            d2 = self.mahalanobis2(z)
            if z.valid and d2 <= self.gate:
                self.ekf.update(z.pose, z.cov)
                self.rejections = 0
                return self._step(True, False, d2)
        self.rejections += 1
        if self.rejections >= self.cfg.lost_after:
            self.mode, self.candidate = "lost", None
        return self._step(False, False, d2)

    def _search(self, z: Measurement | None) -> FilterStep:
        if z is None or not z.valid:
            self.candidate = None  # agreement needs consecutive windows
            return self._step(False, False, float("nan"))
        if self.candidate is not None:
            # the candidate (moved by the odometry since) against the new result
            nu = log_between(self.candidate.pose, z.pose)
            d2 = mahalanobis2(nu, self.candidate.cov + z.cov)
            if d2 <= self.gate:
                k = self.cfg.reacquire_inflation
                self.ekf.reset(self.candidate.pose, k * k * self.candidate.cov)
                self.ekf.update(z.pose, k * k * z.cov)
                self.mode, self.rejections, self.candidate = "tracking", 0, None
                return self._step(True, True, d2)
        self.candidate = PoseEKF(z.pose, z.cov)
        return self._step(False, False, float("nan"))
