"""Settings of the tracker: odometry noise, the measurement gate, loss and re-acquisition."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from geoalign.config import from_dict as config_from_dict
from geoalign.errors import GeoalignError


@dataclass(frozen=True)
class TrackerConfig:
    # --- odometry (process noise per window, in the vehicle frame) ------------------------------
    # the scale error of wheel odometry is systematic (a few 0.1 %), so translation noise grows
    # linearly with the distance, plus a random walk and a floor for a standing vehicle
    odom_sigma_fraction: float = 0.01  # of the distance travelled, along and across
    odom_sigma_sqrt_m: float = 0.005  # random walk, m per sqrt(m)
    odom_sigma_yaw_deg_per_m: float = 0.01  # heading drift per metre travelled
    odom_sigma_floor_m: float = 0.01  # per window, x and y
    odom_sigma_floor_deg: float = 0.02  # per window, yaw
    # window-to-window errors of the matcher are correlated (the same road ridge, the same
    # facade): a process-noise floor keeps the filter from averaging them as if independent
    process_sigma_m: float = 0.03
    process_sigma_deg: float = 0.05
    # --- measurements -----------------------------------------------------------------------------
    # the matcher's errors persist from window to window (overlapping rasters see the same
    # scene): model them as a bias state with the share and length its calibration measured
    # (PoseEKF). Off by default: with a model whose sigma is the same everywhere it trades the
    # ring road's NEES for the city's lateral accuracy (docs/tracking.md, consistency)
    correlated_errors: bool = False
    gate_probability: float = 0.997  # chi-square(3) quantile of the Mahalanobis gate
    # a measurement in the gate's tail (past this quantile) is checked by a wide search before it
    # is believed: after a kidnap or a slow divergence the model's narrow answers around the
    # wrong pose can fall just inside the gate, and the filter would walk after them
    verify_probability: float = 0.95
    edge_cells: float = 1.0  # an estimate this close to the search window's edge is rejected
    # a softmax collapsed onto one cell claims a precision the grid cannot give (the NCC baseline
    # does), and a calibration scale below one, measured where the model trained, claims more than
    # the model does where it did not: the matcher's sigma is floored at this many cells (x, y) and
    # yaw steps, before its calibration scale and after (docs/notes/tracking.md, the floor)
    sigma_floor_cells: float = 0.25
    height_jump_m: float = 1.0  # a DSM ground reading this far from the carried height is ignored
    lost_after: int = 3  # consecutive rejections before the track is declared lost
    # --- cold start and re-acquisition ----------------------------------------------------------
    prior_sigma_m: float = 1.5  # a GNSS-like cold-start prior: 1-sigma x, y (±3 m is 2 sigma)
    prior_sigma_deg: float = 1.5  # and yaw
    wide_search_m: float = 4.0  # half-width of the x-y search while acquiring (at least)
    wide_search_max_m: float = 8.0  # the search grows with the covariance, up to this
    reacquire_inflation: float = 2.0  # the filter restarts at the found pose with this x its sigma

    def __post_init__(self) -> None:
        if not 0.5 < self.gate_probability < 1.0:
            raise GeoalignError(f"gate_probability must lie in (0.5, 1), got {self.gate_probability}")
        if not 0.5 < self.verify_probability <= self.gate_probability:
            raise GeoalignError(
                f"verify_probability must lie in (0.5, gate_probability], got {self.verify_probability}"
            )
        if self.lost_after < 1:
            raise GeoalignError(f"lost_after must be >= 1, got {self.lost_after}")
        if not 0 < self.wide_search_m <= self.wide_search_max_m:
            raise GeoalignError("wide_search_m must be positive and at most wide_search_max_m")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and v < 0:
                raise GeoalignError(f"{f.name} must be >= 0, got {v}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackerConfig:
        """Settings from a mapping (a YAML file's): unknown keys and values of the wrong kind are
        one-line errors naming the key, as for every other config."""
        return config_from_dict(cls, d, "tracker")
