"""One node's DSM registration as the map-consistent graph and the per-node report use it, and its
table form (the vehicle-to-map resume chunks)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from geoalign.io.tables import columns_to_covariances, columns_to_poses, covariances_to_columns, poses_to_columns
from geoalign.registration import RegistrationResult

_ARRAYS = ("T_map_vehicle", "covariance", "feature_centre")  # stored as pose, covariance and xyz columns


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
        cols = {
            f.name: np.array([getattr(r, f.name) for r in results], dtype=object if f.type == "str" else None)
            for f in dataclasses.fields(NodeResult)
            if f.name not in _ARRAYS
        }
        cols.update(
            {f"feature_centre_{a}": np.array([r.feature_centre[i] for r in results]) for i, a in enumerate("xyz")}
        )
        cols.update(
            poses_to_columns(np.zeros(len(results)), np.array([r.T_map_vehicle for r in results]).reshape(-1, 4, 4))
        )
        cols.update(covariances_to_columns(np.array([r.covariance for r in results]).reshape(-1, 6, 6)))
        return cols

    @staticmethod
    def from_columns(cols: dict[str, np.ndarray]) -> list[NodeResult]:
        """The inverse of ``to_columns``."""
        _, T = columns_to_poses(cols)
        cov = columns_to_covariances(cols)
        # f.type is the annotation's text here (postponed annotations); str() only tells mypy so
        kinds = {f.name: str(f.type) for f in dataclasses.fields(NodeResult) if f.name not in _ARRAYS}
        cast = {"int": int, "bool": bool, "str": str, "float": float}
        out = []
        for i in range(len(T)):
            scalars = {name: cast[kind](cols[name][i]) for name, kind in kinds.items()}
            centre = np.array([cols[f"feature_centre_{a}"][i] for a in "xyz"], dtype=np.float64)
            out.append(NodeResult(T_map_vehicle=T[i], covariance=cov[i], feature_centre=centre, **scalars))
        return out
