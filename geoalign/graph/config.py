"""Settings of the self-consistent graph. Nothing here knows the simulator's true noise."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.registration import RegistrationConfig


def loop_registration() -> RegistrationConfig:
    """Submap-to-submap GICP: finer voxels than against the DSM, and room for the relative GNSS
    error between two runs (two biases of ~0.5 m each, up to ~3 m) in the jump gate."""
    return RegistrationConfig(
        source_voxel_m=0.3,
        target_voxel_m=0.3,
        max_correspondence_distance_m=1.5,
        sigma_floor_trans_m=0.01,
        sigma_floor_rot_rad=float(np.deg2rad(0.02)),
        max_jump_m=4.0,
        max_jump_deg=5.0,
        covariance_scale=50.0,
    )


@dataclass(frozen=True)
class OdometryNoise:
    """Sigmas of one odometry increment: a floor plus parts growing with distance and time."""

    translation_per_m: float = 0.01  # along-track scale error + random walk, fraction of distance
    lateral_per_m: float = 0.002
    vertical_per_m: float = 0.003
    yaw_deg_per_s: float = 0.03  # yaw-rate bias + noise
    tilt_deg: float = 0.02  # roll and pitch per increment
    floor_m: float = 0.002
    floor_deg: float = 0.005


@dataclass(frozen=True)
class GnssNoise:
    """How far the graph trusts the receiver: its reported sigma is optimistic, and the
    Gauss-Markov bias makes 10 Hz fixes far from independent, so fixes are decimated and the
    sigma is inflated to cover the bias; a robust kernel cuts multipath bursts."""

    every_s: float = 1.0
    sigma_scale: float = 2.0  # times the reported sigma ...
    sigma_floor_m: tuple[float, float, float] = (0.5, 0.5, 0.8)  # ... but at least this (bias size)
    huber_k: float = 1.5  # in sigmas
    max_interp_gap_s: float = 0.25  # a node gets a fix only if fixes exist this close on both sides


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure candidates, submaps and verification."""

    enabled: bool = True
    candidate_every_m: float = 8.0  # one candidate node per this much driving
    # current-estimate distance to look for a partner (submaps see ~60 m): 20 m reaches runs that
    # pass on parallel lanes or streets 10-20 m apart, which 10 m left untied (docs/notes/map-to-vehicle-seeds.md)
    radius_m: float = 20.0
    max_heading_diff_deg: float = 180.0  # a 360-degree LiDAR matches passes in both directions
    min_separation_s: float = 30.0  # same-run partners must be this far apart in time
    submap_half_window_s: float = 0.3  # spins within +-this of the node form its submap
    submap_voxel_m: float = 0.3
    submap_max_range_m: float = 60.0
    max_correspondence_m: float = 1.5
    min_inlier_ratio: float = 0.5
    max_jump_m: float = 4.0  # from the GNSS-based initial guess
    max_jump_deg: float = 5.0
    huber_k: float = 3.0  # first loop solve: convex, so loops far from the GNSS-only estimate still pull
    prune_chi2: float = 30.0  # after it, drop loops whose Mahalanobis^2 exceeds this
    cauchy_k: float = 2.0  # final solve from there: redescending, outliers left have ~no weight
    sigma_floor_m: float = 0.01
    sigma_floor_deg: float = 0.02
    inject_false_fraction: float = 0.0  # robustness tests only: add wrong loops that "passed"
    registration: RegistrationConfig = field(default_factory=loop_registration)


def scaled_odometry_noise() -> OdometryNoise:
    """Odometry once its per-run scale is fitted: the along-track sigma no longer has to cover a
    0.5 % scale error, only its random walk (2 mm/√m in the simulator) and what is left of the
    scale (a few 0.01 %). demo consistency for 0.001 / 0.002 / 0.003 / 0.005: 4.3 / 4.7 / 5.1 / 6.0 cm."""
    return OdometryNoise(translation_per_m=0.001)


@dataclass(frozen=True)
class GraphConfig:
    node_every: int = 1  # one node per this many spins
    estimate_odometry_scale: bool = False  # per run, from the whole GNSS track: mixed results (docs/graph.md)
    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    # After the loop solve: each run's odometry scale solved with the poses (``scale_joint``,
    # graph/scale_fit.py: a Gauss-Newton step with the runs' log-scales as variables, under a
    # prior of scale_prior_sigma), the odometry rescaled and the graph solved again with
    # odometry_scaled; this many times (0: off). Without ``scale_joint`` the scale is fitted to
    # the last solve instead, which stalls: a solve that trusts the odometry's length moves it
    # only ~3 % of the way a round (tiny seed 24: 0.64 % of its 1.07 % left after 3 rounds;
    # docs/notes/graph.md, "The scale solved with the poses")
    scale_refinements: int = 3
    scale_joint: bool = True
    scale_prior_sigma: float = 0.02  # log-scale; wheel odometry is within ~1 %
    # in the same refinements, fit each run's constant yaw-rate bias (a gyro's) and take it out of
    # the odometry: its random-walk noise cannot follow a heading trend. Off until the alignments
    # and benchmarks downstream are measured with it (docs/notes/vehicle-to-map.md, the gyro's bias)
    fit_yaw_rate_bias: bool = False
    odometry_scaled: OdometryNoise = field(default_factory=scaled_odometry_noise)
    gnss: GnssNoise = field(default_factory=GnssNoise)
    loops: LoopConfig = field(default_factory=LoopConfig)
    tilt_prior_deg: float = 5.0  # weak prior on each run's first roll/pitch (graph/build.py: tilt_prior)
    max_iterations: int = 100
    marginal_every: int = 10  # marginals at every n-th node, interpolated between
    gnss_outage: tuple[str, float, float] | None = None  # (run, start offset s, duration s): tests
    stack_mb: int = 512  # gtsam recursion on large graphs overflows the default 8 MB stack
    # A graph of more nodes is solved by partitions (graph/partition.py, docs/scale.md): squares of
    # partition_cell_m, as tasks of the stage's executor. Up to 10^6 nodes gtsam's one-piece solve
    # is faster on one machine and fits in its memory (5.6 GB at 10^6): tiny, demo, city stay there.
    partition_above_nodes: int = 1_000_000
    partition_cell_m: float = 500.0
    seed: int = 0

    def __post_init__(self) -> None:
        counts = {
            "node_every": self.node_every,
            "max_iterations": self.max_iterations,
            "marginal_every": self.marginal_every,
            "stack_mb": self.stack_mb,
        }
        bad = [f"{k} = {v}" for k, v in counts.items() if not (isinstance(v, int) and v >= 1)]
        if not self.scale_prior_sigma > 0:
            bad.append(f"scale_prior_sigma = {self.scale_prior_sigma} (must be > 0)")
        if self.scale_refinements < 0 or not self.tilt_prior_deg > 0:
            bad.append(f"scale_refinements = {self.scale_refinements}, tilt_prior_deg = {self.tilt_prior_deg}")
        if not (isinstance(self.partition_above_nodes, int) and self.partition_above_nodes >= 1):
            bad.append(f"partition_above_nodes = {self.partition_above_nodes}")
        if not self.partition_cell_m > 0:
            bad.append(f"partition_cell_m = {self.partition_cell_m} (must be > 0)")
        if bad:
            raise GeoalignError(f"invalid graph config: {', '.join(bad)} (counts must be >= 1, the tilt prior > 0)")


# Settings that choose where and how a graph is solved, not what it is: left out of a config's
# digest while at their defaults, so that stores built before they existed stay current (the
# default solve is the one those stores were built with, bit for bit).
# (Settings added later, such as `fit_yaw_rate_bias`, are left out by `digest_config` itself while
# at their defaults: io/stage.py, LATER_DEFAULTS.)
SOLVER_FIELDS = ("partition_above_nodes", "partition_cell_m")


def digest_fields(cfg: GraphConfig) -> dict:
    """``dataclasses.asdict(cfg)`` without the solver settings that are at their defaults: what a
    stage that depends on a graph config digests."""
    defaults = {f.name: f.default for f in dataclasses.fields(GraphConfig) if f.name in SOLVER_FIELDS}
    out = dataclasses.asdict(cfg)
    for name, default in defaults.items():
        if out[name] == default:
            del out[name]
    return out
