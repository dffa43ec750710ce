"""One node's DSM registration as the map-consistent graph and the per-node report use it, and its
table form (the vehicle-to-map resume chunks)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.io.tables import columns_to_records, records_to_columns
from geoalign.registration import RegistrationResult


@dataclass(frozen=True)
class NodeResult:
    """What the map-consistent graph and the per-node report need of one node's registration."""

    run: int
    node: int
    T_map_vehicle: np.ndarray  # (4,4) the registration's estimate of the node pose
    covariance: np.ndarray  # (6,6) body frame, [rx ry rz tx ty tz]
    accepted: bool
    reason: str
    degenerate: bool
    weak_axes: str  # e.g. "tx" or "tx,rz"; "" when well constrained
    inlier_ratio: float
    plane_rmse_m: float
    jump_m: float
    sigma_xy_m: float  # sqrt of the larger horizontal variance about the submap centre
    range_m: float  # the submap range this result was registered with
    feature_centre: np.ndarray  # (3,) vehicle frame: where it measures the map (registration.horizontal_centre)

    @staticmethod
    def of(run: int, node: int, r: RegistrationResult, range_m: float) -> NodeResult:
        return NodeResult(
            run,
            node,
            r.T_target_source,
            r.covariance,
            r.accepted,
            r.reason,
            r.degenerate,
            ",".join(r.weak_axes),
            float(r.inlier_ratio),
            float(r.plane_rmse_m),
            float(r.jump_m),
            float(np.sqrt(np.max(np.diag(r.covariance_at_center)[3:5]))),
            float(range_m),
            np.asarray(r.feature_centre, dtype=np.float64),
        )

    @staticmethod
    def to_columns(results: list[NodeResult]) -> dict[str, np.ndarray]:
        """A table of ``results``: the scalar fields, then pose, covariance and feature-centre columns."""
        return records_to_columns(
            results, NodeResult, pose="T_map_vehicle", covariance="covariance", vectors=("feature_centre",)
        )

    @staticmethod
    def from_columns(cols: dict[str, np.ndarray]) -> list[NodeResult]:
        """The inverse of ``to_columns``."""
        return columns_to_records(
            cols, NodeResult, pose="T_map_vehicle", covariance="covariance", vectors=("feature_centre",)
        )
