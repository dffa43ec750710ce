"""Registration settings shared by GICP, the covariance model and every caller of the layer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from geoalign.errors import GeoalignError

RegistrationType = Literal["GICP", "VGICP"]
AXIS_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


@dataclass(frozen=True)
class RegistrationConfig:
    """Registration settings; the defaults target a LiDAR submap against a 0.5 m DSM."""

    source_voxel_m: float = 0.5  # the DSM has 0.5 m pixels: finer source points add time, not accuracy
    target_voxel_m: float = 0.5
    num_neighbors: int = 10  # covariance neighbourhood (small_gicp's default; 20 blurs roof edges)
    max_correspondence_distance_m: float = 1.5  # > the 0.5-1.5 m GNSS-vs-aerial offsets to recover
    registration_type: RegistrationType = "GICP"
    vgicp_voxel_m: float = 1.0  # VGICP's Gaussian voxel size (only for registration_type="VGICP")
    max_iterations: int = 50
    rotation_epsilon_rad: float = 1e-3  # convergence: last update below both (tighter: oscillation, no gain)
    translation_epsilon_m: float = 1e-3
    # one thread: small_gicp's threaded reductions sum in finishing order, so with more, reruns
    # differ (5 cm on degenerate registrations) and decisions can flip under load; the stages get
    # their parallelism from running registrations side by side (geoalign/parallel/)
    num_threads: int = 1
    covariance_scale: float = 150.0  # s in Σ = s·H⁻¹: NEES-calibrated, 1 s submaps vs DSM (docs)
    sigma_floor_rot_rad: float = np.deg2rad(0.05)  # H⁻¹ ignores correlated errors: never trust less
    sigma_floor_trans_m: float = 0.03
    degeneracy_ratio: float = 5e-3  # eigenvalue / largest below this (scaled, centred H): weak
    weak_sigma_m: float = 10.0  # cap of the sigma along weak directions: "this registration says nothing"
    weak_inflation: float = (
        4.0  # variance factor along weak directions (sigma x2); tiny world: v2m RMS 8.2 -> 7.4 cm vs a flat 10 m
    )
    min_inlier_ratio: float = 0.3
    min_inliers: int = 50
    max_plane_rmse_m: float = 0.3  # aligned: ≈ noise + clutter; a wrong basin: ≈ 0.5-0.8 m
    max_jump_m: float = 2.0  # GNSS-vs-aerial offsets are 0.5-2 m; more is a wrong basin
    max_jump_deg: float = 5.0
    # solution remapping: the result keeps its start along the weak directions, which then carry
    # nothing (the weak sigma). On curved ground GICP trades a weak x or y against the tilt and
    # slides there; on flat ground that motion holds the little a weak feature tells (off:
    # tiny's hills 0.073 -> 0.057 m but seeds 0-10 mixed, docs/notes/vehicle-to-map.md)
    remap_weak: bool = False

    def __post_init__(self) -> None:
        if self.registration_type not in ("GICP", "VGICP"):
            raise GeoalignError(f"registration_type must be 'GICP' or 'VGICP', got {self.registration_type!r}")
        positive = (
            "source_voxel_m",
            "target_voxel_m",
            "max_correspondence_distance_m",
            "vgicp_voxel_m",
            "covariance_scale",
            "weak_sigma_m",
            "max_jump_m",
            "max_jump_deg",
        )
        bad = [n for n in positive if not getattr(self, n) > 0]
        if bad or self.num_neighbors < 5 or self.max_iterations < 1 or self.num_threads < 1:
            raise GeoalignError(f"invalid RegistrationConfig: {', '.join(bad) or 'counts'} must be positive")
