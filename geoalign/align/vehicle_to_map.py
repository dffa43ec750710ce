"""Vehicle-to-map alignment: per-node LiDAR submaps registered to the DSM enter the
self-consistent graph, which re-optimised gives the map-consistent graph.

For every ``every``-th node k of every run: the spins in [t_k, t_k + τ] placed with the
self-consistent poses, in the vehicle frame of node k; GICP against the DSM target (built once
for the whole area) from the self-consistent pose. The result measures T_map_vehicle_k with a
covariance in its body frame. It enters the graph either as the reference's PriorFactorPose3 on
node k (``unaries="pose"``) or, by default, as a measurement of the map's smooth correction
field where the submap's features are (``unaries="field"``, align/correction_field.py): the
map's misregistration is not rigid, and what a registration reports is the map *there*.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import groupby

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from geoalign.align.coarse_start import CoarseStartConfig
from geoalign.align.correction_field import FieldConfig, map_pose_sigmas_of_runs, map_poses, solve_with_field
from geoalign.align.node_result import NodeResult
from geoalign.align.orthophoto import OrthophotoConfig
from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses, invert, wrap_angle, yaw_of
from geoalign.graph.build import base_graph
from geoalign.graph.config import GraphConfig
from geoalign.graph.factors import between_mahalanobis2, loop_factor, node_key, robust_gaussian
from geoalign.graph.nodes import RunNodes, fitted_scale, refined_odometry, rescaled
from geoalign.graph.solve import pose_matrices, robust_two_stage
from geoalign.graph.solver import GraphSolver, graph_solver
from geoalign.graph.stage import SelfConsistentGraph
from geoalign.io.store import DatasetStore
from geoalign.parallel import Executor, ExecutorConfig, Shared, run_ordered, using
from geoalign.parallel.executor import chunks
from geoalign.progress import NullProgress, Progress
from geoalign.registration import PreparedCloud, RegistrationConfig, prepare, register
from geoalign.registration.dsm_target import RegistrationDsm, dsm_surface_points, registration_dsm
from geoalign.registration.submaps import accumulate_spins


@dataclass(frozen=True)
class VehicleToMapConfig:
    tau_s: float = 1.0  # submap: spins in [t_k, t_k + tau]
    every: int = 10  # a unary factor at every n-th node (10 = about one per second of driving)
    # submap ranges, shortest first: a registration degenerate or rejected at one is redone at the
    # next. The map's misregistration is not rigid, so a rigid fit measures it where the features
    # are, and far features bias the pose at the car (demo away from degenerate places: 4.5 cm
    # with 60 m only, 3.5 cm with 30 m first; docs/vehicle-to-map.md)
    submap_ranges_m: tuple[float, ...] = (30.0, 60.0)
    with_walls: bool = True  # the DSM target gets vertical faces at height steps (docs/registration.md)
    # the jump gate must pass misregistration (up to ~1.5 m) plus the GNSS bias left in the
    # self-consistent poses (~0.5 m), seen at the submap centroid: 2 m rejected whole streets on demo
    registration: RegistrationConfig = field(default_factory=lambda: RegistrationConfig(max_jump_m=3.0))
    # a wide coarse search first, so that a graph 2-5 m off the map still starts GICP inside its
    # basin (align/coarse_start.py)
    coarse: CoarseStartConfig = field(default_factory=CoarseStartConfig)
    # the orthophoto has its own misregistration: aligned to the map-consistent poses by the road
    # markings the LiDAR sees (align/orthophoto.py), so that imagery and DSM agree in the labels
    orthophoto: OrthophotoConfig = field(default_factory=OrthophotoConfig)
    huber_k: float = 3.0
    cauchy_k: float = 2.0
    prune_chi2: float = 30.0
    target_margin_m: float = 80.0  # DSM target extent beyond the drives
    # GNSS measures the world, not the (misregistered) map: in the map-consistent graph it is only
    # a weak anchor, or it would pull degenerate stretches (along-track on a bare road) off the map
    gnss_sigma_floor_m: tuple[float, float, float] = (2.0, 2.0, 2.0)
    # how a registration enters the graph: "field" — a measurement of the map's smooth correction
    # field where its features are, interpolated to the car (align/correction_field.py); "pose" —
    # the reference's pose prior at the node (docs/vehicle-to-map.md compares them)
    unaries: str = "field"
    correction: FieldConfig = field(default_factory=FieldConfig)
    # marginal sigmas with the field: a joint marginal of the pose and four grid nodes per queried
    # node (~6 ms on demo, ~0.15 s on city), so at every n-th node (≈ n m of driving), interpolated
    field_marginal_every: int = 50
    # along weak directions GICP keeps part of its start (~20 % of a 0.3 m offset on demo): degenerate
    # registrations are run again from the map-consistent poses and the graph solved again
    # (tiny 0.0305 -> 0.028 m, demo yaw 0.031 -> 0.027 deg; docs/vehicle-to-map.md)
    reregister_degenerate: bool = True
    # consecutive degenerate registrations share one stretch's information (shared_stretches:
    # covariance x stretch length). Off: the registrations of a long stretch carry most of what is
    # known there, and x N handed their weight to the field's extrapolation (same registrations,
    # tiny seeds 0-10 median 0.051 -> 0.043 m, worst 0.098 -> 0.081; demo 0.070 -> 0.043; error /
    # sigma at degenerate nodes in the band on 4 of 9 seeds either way; docs/notes/vehicle-to-map.md)
    degenerate_stretches_shared: bool = False
    # ... but their sigmas must say so: the marginals come from the graph with each degenerate
    # registration's along-track variance x (1 + rho0 sum_j w_ij), j the other members of its
    # stretch, w = max(0, 1 - d / (2 x the submap range)) (two submaps share features while they
    # overlap); the estimate keeps the covariances as they are. rho0: the along-track correlation
    # of two registrations at one place, 0.71 on tiny seeds 0-9 and 0.77 on two demo worlds
    # against the truth (across the road it is not consistent: 0.57 and -0.1, so it is left out);
    # 0 takes them as independent (bench/experiments/v2m_stretch_sigmas.py, docs/notes)
    degenerate_error_correlation: float = 0.7
    # a target gridded from airborne points (registration_dsm) misplaces its walls by a fraction
    # of the points' spacing, the same error for every submap that sees those walls: the marginals
    # take the accepted registrations' horizontal errors as correlated rho0 max(0, 1 - d / reach),
    # d between their nodes over all runs (the variance x (1 + rho0 sum_j w_ij), added to the
    # stretches' term); the estimate keeps the covariances as they are. Chosen on hard tiny seeds
    # 0, 4, 7 (error / sigma of all nodes 1.68-2.38 -> 1.05-1.31), checked on 1-3 (2.16-2.83 ->
    # 1.20-1.70; bench/experiments/v2m_points_sigmas.py). 0: independent. The DSM as it is: unused
    points_error_correlation: float = 0.9
    points_error_reach_m: float = 50.0
    rerun_max_jump_m: float = 0.5  # the jump gate of those reruns, from a start a few cm off
    # the odometry's scale, measured by the registrations (field unaries): one solve with the
    # odometry this loose along-track (fraction of distance: 5x the 1 % scale error), each run's scale fitted to its
    # solved world poses, then the graph with that scale and the normal odometry sigmas. The
    # self-consistent graph's GNSS-fitted scale is 0.3-0.8 % off on tiny's seeds (seed 3: true
    # 1.009, GNSS 1.004); None keeps the GNSS-fitted one (docs/notes/vehicle-to-map.md)
    scale_pass_along_track_per_m: float | None = 0.05
    # the odometry's yaw-rate bias (a gyro's, constant over a run), measured in the same solve: its
    # heading this loose (deg/s: 10x the odometry's 0.03), each run's bias fitted to its solved
    # world poses and taken out of the odometry. Left in, the random-walk odometry noise holds a
    # third of the self-consistent graph's heading error against the registrations (tiny seed 6,
    # same registrations: 0.068 -> 0.054 m, 0.071 -> 0.031 deg); None leaves the heading as it is
    scale_pass_yaw_deg_per_s: float | None = 0.3

    def __post_init__(self) -> None:
        if self.tau_s <= 0 or self.every < 1 or self.field_marginal_every < 1 or not self.rerun_max_jump_m > 0:
            raise GeoalignError(
                f"need tau_s > 0, every >= 1, field_marginal_every >= 1 and rerun_max_jump_m > 0, "
                f"got {self.tau_s}, {self.every}, {self.field_marginal_every}, {self.rerun_max_jump_m}"
            )
        if self.scale_pass_yaw_deg_per_s is not None and not self.scale_pass_yaw_deg_per_s > 0:
            raise GeoalignError(f"scale_pass_yaw_deg_per_s must be > 0 or null, got {self.scale_pass_yaw_deg_per_s}")
        if self.scale_pass_along_track_per_m is not None and not self.scale_pass_along_track_per_m > 0:
            raise GeoalignError(
                f"scale_pass_along_track_per_m must be > 0 or null, got {self.scale_pass_along_track_per_m}"
            )
        for name in ("degenerate_error_correlation", "points_error_correlation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise GeoalignError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.points_error_reach_m > 0:
            raise GeoalignError(f"points_error_reach_m must be > 0, got {self.points_error_reach_m}")
        if self.unaries not in ("field", "pose"):
            raise GeoalignError(f"unaries must be 'field' or 'pose', got {self.unaries!r}")
        if not self.submap_ranges_m or min(self.submap_ranges_m) <= 2.0:
            raise GeoalignError(
                f"submap_ranges_m must name ranges beyond the 2 m the car's body takes, got {self.submap_ranges_m}"
            )


def node_submap(
    store: DatasetStore,
    run: str,
    t_nodes: np.ndarray,
    T_nodes: np.ndarray,
    k: int,
    cfg: VehicleToMapConfig,
    max_range_m: float | None = None,
) -> np.ndarray:
    """Spins in [t_k, t_k + tau] in the vehicle frame of node k, placed with the graph's poses;
    returns up to ``max_range_m`` from the sensor (default: the longest of ``cfg.submap_ranges_m``)."""
    reader = store.spins(run)
    ts = reader.timestamps
    idx = np.flatnonzero((ts >= t_nodes[k]) & (ts <= min(t_nodes[k] + cfg.tau_s, t_nodes[-1])))
    T_k_spin = invert(T_nodes[k]) @ interpolate_poses(ts[idx], t_nodes, T_nodes)
    return accumulate_spins(
        reader,
        idx,
        T_k_spin,
        store.meta.T_vehicle_lidar,
        voxel=cfg.registration.source_voxel_m / 2,
        max_range=max_range_m or max(cfg.submap_ranges_m),
    )


def register_node(
    store: DatasetStore, sc: SelfConsistentGraph, r: int, k: int, target: PreparedCloud, cfg: VehicleToMapConfig
) -> NodeResult:
    """The shortest submap range that registers well constrained; else the longest accepted one."""
    results = []
    for range_m in sorted(cfg.submap_ranges_m):
        results.append(
            register_from(
                store, sc, r, k, range_m=range_m, start=sc.T[r][k], target=target, cfg=cfg, reg=cfg.registration
            )
        )
        if results[-1].accepted and not results[-1].degenerate:
            return results[-1]
    accepted = [u for u in results if u.accepted]
    return (accepted or results)[-1]


def register_from(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    r: int,
    k: int,
    *,
    range_m: float,
    start: np.ndarray,
    target: PreparedCloud,
    cfg: VehicleToMapConfig,
    reg: RegistrationConfig,
) -> NodeResult:
    """Node k's submap (placed with the self-consistent poses, out to ``range_m``) registered to
    ``target`` from ``start`` with ``reg``."""
    source = prepare(node_submap(store, sc.runs[r].run, sc.runs[r].t, sc.T[r], k, cfg, range_m), reg)
    return NodeResult.of(r, k, register(source, target, start, reg), range_m)


def reregister_degenerate(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    results: list[NodeResult],
    poses: list[np.ndarray],
    cfg: VehicleToMapConfig,
    progress: Progress | None = None,
    executor: Executor | ExecutorConfig | None = None,
    target: tuple[np.ndarray, RegistrationDsm] | None = None,
) -> tuple[list[NodeResult], list[int]]:
    """``results`` with every accepted degenerate registration run again, same submap, from the
    map-consistent pose in ``poses`` (pruned ones too: the final solve prunes again), and the
    indices replaced. A rerun is kept only if accepted within ``cfg.rerun_max_jump_m`` of its start:
    from a start a few cm off, a longer slide along a weak direction is not information. The
    reruns are tasks of ``executor`` (parallel/)."""
    todo = [i for i, u in enumerate(results) if u.accepted and u.degenerate]
    items = [(u.run, u.node, u.range_m, poses[u.run][u.node]) for u in (results[i] for i in todo)]
    out, replaced = list(results), []
    with (progress or NullProgress()).stage("vehicle-to-map GICP again at degenerate nodes", len(todo)) as stage:
        if todo:
            with using(executor) as ex:
                shared = ex.share(node_tasks(store, sc, cfg, target))
                parts = run_ordered(
                    ex, _reregister_chunk, shared, chunks(items, ex.workers), lambda i, us: stage.advance(len(us))
                )
            for i, u in zip(todo, [u for part in parts for u in part]):
                if u.accepted:
                    out[i] = u
                    replaced.append(i)
    return out, replaced


def with_degenerate_reregistered(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    results: list[NodeResult],
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    progress: Progress | None = None,
    executor: Executor | ExecutorConfig | None = None,
    target: tuple[np.ndarray, RegistrationDsm] | None = None,
) -> tuple[list[NodeResult], list[int]]:
    """``results`` as the final graph takes them, and the indices registered again: with
    ``cfg.reregister_degenerate``, the degenerate nodes registered again from a first
    map-consistent solve."""
    if not cfg.reregister_degenerate:
        return results, []
    first, _, _ = map_consistent_graph(sc, results, graph_cfg, cfg, with_sigmas=False, executor=executor)
    return reregister_degenerate(store, sc, results, first, cfg, progress, executor, target)


def map_consistent_base(
    sc: SelfConsistentGraph, graph_cfg: GraphConfig, cfg: VehicleToMapConfig, runs: list[RunNodes] | None = None
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """What the registrations are added to: odometry (at the scale the self-consistent solve gave
    it), weak GNSS and the saved loop closures, with the self-consistent poses as the initial
    estimate; ``runs``: the nodes with their odometry as given (default ``solved_scale_runs``)."""
    weak_gnss = dataclasses.replace(graph_cfg.gnss, sigma_floor_m=cfg.gnss_sigma_floor_m)
    graph, _ = base_graph(runs or solved_scale_runs(sc), dataclasses.replace(graph_cfg, gnss=weak_gnss))
    for lc in sc.loops:
        graph.add(
            loop_factor(
                node_key(lc.run_a, lc.node_a),
                node_key(lc.run_b, lc.node_b),
                lc.T_a_b,
                lc.covariance,
                "cauchy",
                graph_cfg.loops.cauchy_k,
            )
        )
    initial = gtsam.Values()
    for r, T in enumerate(sc.T):
        for k in range(len(T)):
            initial.insert(node_key(r, k), gtsam.Pose3(T[k]))
    return graph, initial


def solved_scale_runs(sc: SelfConsistentGraph) -> list[RunNodes]:
    """The runs' odometry rescaled to the self-consistent poses. Rebuilt nodes carry the raw
    odometry, whose scale error (0.3-0.9 % on tiny's seeds) the world-frame poses of the
    map-consistent graph would otherwise follow; the field then soaks up the stretch as a false
    gradient and carries it from the features to the car (tiny seed 4: 0.109 -> 0.048 m)."""
    return [rescaled(run, fitted_scale(run.T_odom, T)) for run, T in zip(sc.runs, sc.T)]


def registration_fitted_runs(
    sc: SelfConsistentGraph,
    use: list[NodeResult],
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    executor: Executor | ExecutorConfig | None = None,
) -> list[RunNodes]:
    """The runs' odometry fitted to what the registrations say: the field graph solved with the
    odometry free along-track (``scale_pass_along_track_per_m``) and in heading
    (``scale_pass_yaw_deg_per_s``), then each run's constant yaw-rate bias taken out of its
    odometry and its scale fitted, both to its world poses there.

    Scale: GNSS (a 0.5 m floor, biased) fixes it only to a few 0.1 %, and at 1 % along-track sigma
    the final graph would keep most of that error (tiny seeds 0-10, the same registrations: worst
    0.118 -> 0.097 m). Heading: the odometry's noise is a random walk, a gyro's bias a trend that
    it cannot follow at its sigma, so the final graph would keep part of the self-consistent
    heading error wherever the registrations' yaw is the weaker (docs/notes/vehicle-to-map.md)."""
    runs = solved_scale_runs(sc)
    along, yaw = cfg.scale_pass_along_track_per_m, cfg.scale_pass_yaw_deg_per_s
    if (along is None and yaw is None) or not use:
        return runs
    odometry = graph_cfg.odometry
    if along is not None:
        odometry = dataclasses.replace(odometry, translation_per_m=along)
    if yaw is not None:
        odometry = dataclasses.replace(odometry, yaw_deg_per_s=yaw)
    loose = dataclasses.replace(graph_cfg, odometry=odometry)
    _, values, _, _ = field_solution(sc, use, loose, cfg, runs, executor, marginals=False)
    return [
        refined_odometry(
            run,
            pose_matrices(values, [node_key(r, k) for k in range(len(run))]),
            yaw_rate=yaw is not None,
            scale=along is not None,
        )
        for r, run in enumerate(runs)
    ]


def map_consistent_graph(
    sc: SelfConsistentGraph,
    unaries: list[NodeResult],
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    with_sigmas: bool = True,
    executor: Executor | ExecutorConfig | None = None,
    target_from_points: bool = False,
):
    """The self-consistent graph (odometry, GNSS, loops) plus the accepted DSM registrations,
    solved from the self-consistent poses: as measurements of the correction field where their
    features are (``unaries="field"``) or as pose priors at the node (``"pose"``); above
    ``graph_cfg.partition_above_nodes`` by partitions, as tasks of ``executor``. Returns (poses
    per run, sigmas per run or None without ``with_sigmas``, pruned unaries as (run, node)). The
    field's sigmas take the errors of a degenerate stretch as correlated
    (``cfg.degenerate_error_correlation``), and against a target gridded from airborne points
    (``target_from_points``) those of every registration near another
    (``cfg.points_error_correlation``); the pose priors' as independent."""
    keys = [[node_key(r, k) for k in range(len(T))] for r, T in enumerate(sc.T)]
    use = [u for u in unaries if u.accepted]
    solver = graph_solver(graph_cfg, sum(len(T) for T in sc.T), executor)
    if cfg.unaries == "field":
        runs = registration_fitted_runs(sc, use, graph_cfg, cfg, executor)
        final, values, grid, pruned = field_solution(
            sc, use, graph_cfg, cfg, runs, executor, target_from_points=target_from_points
        )
        poses = [map_poses(values, grid, k) for k in keys]
        sigmas = (
            map_pose_sigmas_of_runs(final, values, grid, keys, cfg.field_marginal_every, graph_cfg.stack_mb, solver)
            if with_sigmas
            else None
        )
        return poses, sigmas, [(use[i].run, use[i].node) for i in pruned]
    graph, initial = map_consistent_base(sc, graph_cfg, cfg)
    final, values, pruned = _solve_with_pose_priors(graph, initial, use, graph_cfg, cfg, solver)
    poses = [pose_matrices(values, k) for k in keys]
    sigmas = solver.sigmas(final, values, keys, graph_cfg.marginal_every, graph_cfg.stack_mb) if with_sigmas else None
    return poses, sigmas, [(use[i].run, use[i].node) for i in pruned]


def field_solution(
    sc: SelfConsistentGraph,
    unaries: list[NodeResult],
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    runs: list[RunNodes] | None = None,
    executor: Executor | ExecutorConfig | None = None,
    marginals: bool = True,
    target_from_points: bool = False,
):
    """The base graph (of ``runs``, see map_consistent_base) plus the accepted registrations as
    field measurements, solved (by partitions above ``graph_cfg.partition_above_nodes``, as tasks
    of ``executor``): (final graph, values, field grid, pruned indices into the accepted). The
    final graph is for marginals; without ``marginals`` (only the values are wanted) it carries
    the solve's own covariances, not the widened ones of ``widened_for_marginals``."""
    graph, initial = map_consistent_base(sc, graph_cfg, cfg, runs)
    use = [u for u in unaries if u.accepted]
    if cfg.degenerate_stretches_shared:
        use = shared_stretches(use)
    widened = widened_for_marginals(use, sc.T, cfg, target_from_points) if marginals else None
    return solve_with_field(
        graph,
        initial,
        use,
        sc.T,
        cfg.correction,
        (cfg.huber_k, cfg.cauchy_k),
        cfg.prune_chi2,
        graph_cfg.max_iterations,
        graph_cfg.stack_mb,
        max(cfg.submap_ranges_m),
        partitions=graph_solver(graph_cfg, sum(len(T) for T in sc.T), executor),
        marginal_unaries=widened,
    )


def widened_for_marginals(
    use: list[NodeResult], T_sc: list[np.ndarray], cfg: VehicleToMapConfig, target_from_points: bool
) -> list[NodeResult] | None:
    """The accepted registrations with the covariances their marginals take (None: as they are):
    each horizontal variance x (1 + the correlated terms): a degenerate stretch's along-track
    (``along_track_terms``) plus, against a target gridded from airborne points, the shared error
    of its walls (``correlated_target_terms``)."""
    rho_stretch = 0.0 if cfg.degenerate_stretches_shared else cfg.degenerate_error_correlation
    rho_points = cfg.points_error_correlation if target_from_points else 0.0
    if rho_stretch <= 0 and rho_points <= 0:
        return None
    terms = np.zeros((len(use), 2))
    if rho_stretch > 0:
        terms[:, 0] += along_track_terms(use, T_sc, rho_stretch, 2 * max(cfg.submap_ranges_m))
    if rho_points > 0:
        terms += correlated_target_terms(use, T_sc, rho_points, cfg.points_error_reach_m)[:, None]
    return [scaled_horizontal(u, 1.0 + t) if t.any() else u for u, t in zip(use, terms)]


def scaled_horizontal(u: NodeResult, factors: np.ndarray) -> NodeResult:
    """``u`` with its along-track (body x) and lateral (body y) variances times ``factors``."""
    s = np.ones(6)
    s[3:5] = np.sqrt(factors)  # [rx ry rz tx ty tz]
    return dataclasses.replace(u, covariance=u.covariance * np.outer(s, s))


def shared_stretches(results: list[NodeResult]) -> list[NodeResult]:
    """``results`` with the covariance of every degenerate registration multiplied by the length
    of its stretch (consecutive degenerate registrations of one run): along a feature-poor road
    they err alike, so N of them carry the information of about one, not N (tiny seed 3: 17 on
    the arterial, error 0.4 m against a marginal sigma of 0.06 m when taken as independent)."""
    out = list(results)
    for stretch in degenerate_stretches(results):
        for j in stretch:
            out[j] = dataclasses.replace(results[j], covariance=results[j].covariance * len(stretch))
    return out


def along_track_terms(results: list[NodeResult], T_sc: list[np.ndarray], rho0: float, reach_m: float) -> np.ndarray:
    """(N,) ``rho0``·Σ_j max(0, 1 − d_ij / ``reach_m``) over the other members j of each degenerate
    registration's stretch (0 elsewhere), d_ij the distance between their nodes (``T_sc``): the
    variance of the mean of errors correlated ``rho0`` at one place and less the less their
    submaps overlap, relative to independent ones, less 1."""
    terms = np.zeros(len(results))
    for stretch in degenerate_stretches(results):
        w = overlap_weights(np.array([T_sc[results[i].run][results[i].node][:2, 3] for i in stretch]), reach_m)
        terms[stretch] = rho0 * w.sum(axis=1)
    return terms


def correlated_target_terms(
    results: list[NodeResult], T_sc: list[np.ndarray], rho0: float, reach_m: float
) -> np.ndarray:
    """(N,) ``rho0``·Σ_j max(0, 1 − d_ij / ``reach_m``) over every other registration j, of any
    run (they see the same walls): the term of a target's own error shared by neighbours. Sparse
    (a k-d tree within ``reach_m``), so city's thousands of registrations stay cheap."""
    if len(results) < 2:
        return np.zeros(len(results))
    xy = np.array([T_sc[u.run][u.node][:2, 3] for u in results])
    tree = cKDTree(xy)
    pairs = tree.sparse_distance_matrix(tree, reach_m, output_type="coo_matrix")
    w = np.where(pairs.row != pairs.col, np.clip(1.0 - pairs.data / reach_m, 0.0, None), 0.0)
    return rho0 * np.bincount(pairs.row, weights=w, minlength=len(results))


def overlap_weights(xy: np.ndarray, reach_m: float) -> np.ndarray:
    """(N,N) max(0, 1 − d_ij / ``reach_m``) between the nodes at ``xy`` (N,2), zero on the diagonal:
    how much two registrations' submaps overlap, the share of their errors they have in common."""
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    w = np.clip(1.0 - d / reach_m, 0.0, None)
    np.fill_diagonal(w, 0.0)
    return w


def degenerate_stretches(results: list[NodeResult]) -> list[list[int]]:
    """Indices into ``results`` of each stretch: maximal runs of consecutive degenerate
    registrations of one run, in driving order."""
    order = sorted(range(len(results)), key=lambda i: (results[i].run, results[i].node))
    return [
        list(block)
        for (_, degenerate), block in groupby(order, key=lambda i: (results[i].run, results[i].degenerate))
        if degenerate
    ]


def _solve_with_pose_priors(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    use: list[NodeResult],
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    solver: GraphSolver,
):
    """The reference's form: each registration a robust PriorFactorPose3 on its node."""

    def factor(i: int, kernel: str):
        u = use[i]
        model = robust_gaussian(u.covariance, kernel, cfg.huber_k if kernel == "huber" else cfg.cauchy_k)
        return gtsam.PriorFactorPose3(node_key(u.run, u.node), gtsam.Pose3(u.T_map_vehicle), model)

    def residual2(i: int, values: gtsam.Values) -> float:
        u = use[i]
        X = values.atPose3(node_key(u.run, u.node)).matrix()
        return between_mahalanobis2(np.eye(4), X, u.T_map_vehicle, u.covariance)

    values, pruned, final = robust_two_stage(
        graph,
        initial,
        len(use),
        factor,
        residual2,
        cfg.prune_chi2,
        graph_cfg.max_iterations,
        graph_cfg.stack_mb,
        solver.solve,
    )
    return final, values, pruned


def degenerate_nodes(runs: list[RunNodes], results: list[NodeResult], tau_s: float) -> list[np.ndarray]:
    """Per run, the nodes inside the submap window [t_k, t_k + τ] of a degenerate registration."""
    flagged = [np.zeros(len(r), dtype=bool) for r in runs]
    for u in results:
        if u.degenerate:
            t = runs[u.run].t
            flagged[u.run][u.node : int(np.searchsorted(t, t[u.node] + tau_s, side="right"))] = True
    return flagged


def correction(T_sc: np.ndarray, T_mc: np.ndarray) -> np.ndarray:
    """(N,3) dx, dy (m, local frame) and dyaw (rad) from self-consistent to map-consistent."""
    return np.column_stack(
        [T_mc[:, 0, 3] - T_sc[:, 0, 3], T_mc[:, 1, 3] - T_sc[:, 1, 3], wrap_angle(yaw_of(T_mc) - yaw_of(T_sc))]
    )


def registration_nodes(sc: SelfConsistentGraph, cfg: VehicleToMapConfig) -> list[tuple[int, int]]:
    """(run index, node index) of the nodes that get a DSM registration: every ``cfg.every``-th."""
    return [(r, k) for r, run in enumerate(sc.runs) for k in range(0, len(run), cfg.every)]


def register_all(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    cfg: VehicleToMapConfig,
    *,
    done: dict[tuple[int, int], NodeResult] | None = None,
    progress: Progress | None = None,
    on_result: Callable[[NodeResult], None] | None = None,
    executor: Executor | ExecutorConfig | None = None,
    target: tuple[np.ndarray, RegistrationDsm] | None = None,
) -> list[NodeResult]:
    """GICP of every ``every``-th node's submap against the DSM; ``done`` results are reused
    (an interrupted run resumes). The registrations are tasks of ``executor`` (parallel/: in this
    process by default, a local process pool or Ray); ``on_result`` sees each new one as it
    finishes, and the list comes back in node order whatever order they finish in. ``target``:
    ``dsm_target``'s result where the caller has it (default: built here)."""
    progress = progress or NullProgress()
    done = dict(done or {})
    todo = registration_nodes(sc, cfg)
    new = [rk for rk in todo if rk not in done]
    with progress.stage("vehicle-to-map GICP", len(todo)) as stage:
        stage.advance(len(todo) - len(new))

        def finished(i: int, part: list[NodeResult]) -> None:
            for u in part:
                if on_result is not None:
                    on_result(u)
            stage.advance(len(part))

        if new:
            with using(executor) as ex:
                shared = ex.share(node_tasks(store, sc, cfg, target))
                parts = run_ordered(ex, _register_node_chunk, shared, chunks(new, ex.workers), finished)
                done.update(zip(new, [u for part in parts for u in part]))
    return [done[rk] for rk in todo]


@dataclass(frozen=True)
class NodeTasks:
    """What every node registration shares, sent once per worker: the store (its path and
    metadata: the spins are read where the task runs), the self-consistent graph, the config and
    the DSM target's points (prepared once per worker process)."""

    store: DatasetStore
    sc: SelfConsistentGraph
    cfg: VehicleToMapConfig
    target_points: np.ndarray


def dsm_target(
    store: DatasetStore, poses: list[np.ndarray], cfg: VehicleToMapConfig
) -> tuple[np.ndarray, RegistrationDsm]:
    """The target's points (local frame: the DSM surface, with walls unless ``cfg.with_walls`` is
    off) over the extent of the drives' ``poses`` (per run (K,4,4)) and ``target_margin_m``
    around it, and the DSM they come from: the store's, or where it is coarser than the target
    voxel, its airborne points gridded finer (``registration_dsm``)."""
    xy = np.vstack([T[:, :2, 3] for T in poses])
    lo, hi = xy.min(0) - cfg.target_margin_m, xy.max(0) + cfg.target_margin_m
    bounds = (lo[0], lo[1], hi[0], hi[1])
    airborne = store.read_dsm_points_local if store.has_dsm_points else None  # read only if needed
    dsm = registration_dsm(store.read_dsm(), airborne, store.origin, cfg.registration.target_voxel_m, bounds)
    return dsm_surface_points(dsm.raster, store.origin, bounds, with_walls=cfg.with_walls), dsm


def dsm_target_for(store: DatasetStore, poses: list[np.ndarray], cfg: VehicleToMapConfig) -> PreparedCloud:
    """``dsm_target``'s points prepared as a target, for scripts that register nodes one at a time
    (``register_node``). The stage also scales the covariance for a target gridded from points
    (``node_tasks``); a script that needs those sigmas takes the factor from ``dsm_target``."""
    return prepare(dsm_target(store, poses, cfg)[0], cfg.registration, role="target")


def node_tasks(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    cfg: VehicleToMapConfig,
    target: tuple[np.ndarray, RegistrationDsm] | None = None,
) -> NodeTasks:
    """The shared inputs of the node registrations: ``target`` (default: ``dsm_target``'s), and
    ``cfg`` with the covariance scale that target's DSM asks for."""
    points, dsm = target if target is not None else dsm_target(store, sc.T, cfg)
    reg = cfg.registration
    reg = dataclasses.replace(reg, covariance_scale=reg.covariance_scale * dsm.covariance_factor)
    return NodeTasks(store, sc, dataclasses.replace(cfg, registration=reg), points)


def _prepared_target(shared: Shared[NodeTasks]) -> PreparedCloud:
    tasks = shared.get()
    return shared.derived("target", lambda: prepare(tasks.target_points, tasks.cfg.registration, role="target"))


def _register_node_chunk(shared: Shared[NodeTasks], nodes: list[tuple[int, int]]) -> list[NodeResult]:
    """Consecutive nodes in one task: with one task per node Ray ran this stage at 0.87 of the
    local pool's rate, in chunks at 1.04 (docs/notes/scale.md, runs 6 and 7)."""
    tasks = shared.get()
    return [register_node(tasks.store, tasks.sc, r, k, _prepared_target(shared), tasks.cfg) for r, k in nodes]


def _reregister_chunk(shared: Shared[NodeTasks], items: list[tuple[int, int, float, np.ndarray]]) -> list[NodeResult]:
    """Degenerate nodes again, each from its ``start``, with the rerun's jump gate."""
    tasks = shared.get()
    reg = dataclasses.replace(tasks.cfg.registration, max_jump_m=tasks.cfg.rerun_max_jump_m)
    target = _prepared_target(shared)
    return [
        register_from(tasks.store, tasks.sc, r, k, range_m=range_m, start=start, target=target, cfg=tasks.cfg, reg=reg)
        for r, k, range_m, start in items
    ]
