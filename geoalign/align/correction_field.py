"""Map-consistent poses through a smooth correction field (docs/vehicle-to-map.md, *Correction field*).

The aerial map's misregistration is a smooth field in the plane, not one rigid transform. A rigid
registration of a submap measures it *where the submap's features are*, not at the car: on a
bare road with trees 20-40 m off it, a pose prior at the car inherits the field's strain over
that distance. Here each registration is a measurement of the field at its feature centre
(registration.horizontal_centre), and the graph carries the field to the car:

- variables: the poses W of the vehicle-to-map base graph (odometry, weak GNSS, loop closures:
  the world as the car measures it) and the field f = (dx, dy, dz, dyaw) on a square grid,
  bilinear between grid nodes;
- per accepted registration X̂ with centre c (vehicle frame): X̂·c = W·c + f_xyz(q) and
  yaw(X̂) = yaw(W) + f_yaw(q), q the centre's place, with the registration's covariance moved to c;
- field prior: second differences along rows, columns and both diagonals, with the variances a
  Gaussian-correlated field of the configured std and length gives them (constant and linear
  parts cost nothing), and a weak zero-mean level prior;
- the map-consistent pose: X = E(x) ∘ W, E the field's local rigid transform at the car x.

Above ``GraphConfig.partition_above_nodes`` the graph solves by partitions (graph/partition.py:
the grid nodes cut with the poses by their place, the measurements sent to the workers as
recipes), and so do its marginal sigmas (joint marginals of a pose and four grid nodes,
graph/partition_marginals.py).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import gtsam
import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import wrap_angle, yaw_of
from geoalign.graph.factors import node_key, robust_gaussian
from geoalign.graph.partition import Recipe, Recipes
from geoalign.graph.solve import optimize_python_factors, robust_two_stage
from geoalign.graph.solver import GraphSolver, one_piece_joint_marginals
from geoalign.registration import translation_adjoint


@dataclass(frozen=True)
class FieldConfig:
    spacing_m: float = 80.0  # grid of the correction field
    # prior on the aerial product's misregistration: std per axis and correlation length of its
    # smooth part; only its curvature (~ sigma / correlation²) enters the smoothness. Kept looser
    # than the simulator's field (300 m): a prior stiffer than the drive supports holds the field
    # back (demo 0.055 m at 300 m, 0.051 at 150 m; tiny 0.030 / 0.031: docs/vehicle-to-map.md)
    sigma_m: float = 0.5
    correlation_m: float = 150.0
    # the field's local rotation (its curl): ~ sigma / correlation, and shorter-correlated than the field
    yaw_sigma_deg: float = 0.1
    yaw_correlation_m: float = 150.0
    level_sigma_m: float = 5.0  # the field's level: a weak prior, GNSS and the data decide
    level_sigma_deg: float = 1.0

    def __post_init__(self) -> None:
        if not (self.spacing_m > 0 and self.sigma_m > 0 and self.correlation_m > self.spacing_m):
            raise GeoalignError(f"field needs spacing > 0, sigma > 0 and correlation > spacing, got {self}")


@dataclass(frozen=True)
class FieldGrid:
    x0: float
    y0: float
    spacing: float
    shape: tuple[int, int]  # rows (y), columns (x)

    @staticmethod
    def covering(xy: np.ndarray, margin: float, spacing: float) -> FieldGrid:
        lo, hi = xy.min(0) - margin, xy.max(0) + margin
        w, h = np.ceil((hi - lo) / spacing).astype(int) + 1
        return FieldGrid(float(lo[0]), float(lo[1]), spacing, (int(h), int(w)))

    def key(self, row: int, col: int) -> int:
        return gtsam.symbol("F", row * self.shape[1] + col)

    def places(self) -> dict[int, np.ndarray]:
        """Every node's key and (x, y): where a partitioned solve puts it."""
        h, w = self.shape
        return {
            self.key(r, c): np.array([self.x0 + c * self.spacing, self.y0 + r * self.spacing])
            for r in range(h)
            for c in range(w)
        }

    def corners(self, xy: np.ndarray) -> list[tuple[int, float]]:
        """Bilinear (key, weight) of the four grid nodes around ``xy`` (clamped to the grid)."""
        u = np.clip((xy[0] - self.x0) / self.spacing, 0, self.shape[1] - 1 - 1e-9)
        v = np.clip((xy[1] - self.y0) / self.spacing, 0, self.shape[0] - 1 - 1e-9)
        c, r = int(u), int(v)
        a, b = u - c, v - r
        return [
            (self.key(r, c), (1 - a) * (1 - b)),
            (self.key(r, c + 1), a * (1 - b)),
            (self.key(r + 1, c), (1 - a) * b),
            (self.key(r + 1, c + 1), a * b),
        ]


def covariance_at(covariance: np.ndarray, c: np.ndarray) -> np.ndarray:
    """A body-frame pose covariance (about the origin) moved to the body point ``c``."""
    Ad = translation_adjoint(-np.asarray(c, dtype=np.float64))
    out = Ad @ covariance @ Ad.T
    return 0.5 * (out + out.T)


def stencil_sigma(offsets: np.ndarray, coefficients: np.ndarray, sigma: float, length: float) -> float:
    """Std of Σ c_i f(p_i) for a field of std ``sigma`` with Gaussian correlation of ``length``."""
    d2 = np.sum((offsets[:, None] - offsets[None]) ** 2, axis=-1)
    K = sigma**2 * np.exp(-d2 / (2 * length**2))
    return float(np.sqrt(max(coefficients @ K @ coefficients, 1e-18)))


def _second_difference(keys: list[int], sigmas: np.ndarray):
    """f_a - 2 f_b + f_c ~ N(0, diag(sigmas²)) over three 4-vector field nodes: a linear factor,
    evaluated by gtsam itself (linearised about zero, so exact for any values)."""
    eye = np.eye(4)
    linear = gtsam.JacobianFactor(
        keys[0], eye, keys[1], -2 * eye, keys[2], eye, np.zeros(4), gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    )
    zero = gtsam.Values()
    for k in keys:
        zero.insert(k, np.zeros(4))
    return gtsam.LinearContainerFactor(linear, zero)


def field_prior(grid: FieldGrid, cfg: FieldConfig) -> list:
    """Second differences along rows, columns and both diagonals (the diagonals hold the twist
    f_xy that rows and columns miss; constant and linear fields cost nothing), and a weak level
    prior per node."""

    def sig(step: np.ndarray) -> np.ndarray:
        o, k = np.array([-step, [0.0, 0.0], step]), np.array([1.0, -2.0, 1.0])
        m = stencil_sigma(o, k, cfg.sigma_m, cfg.correlation_m)
        return np.array([m, m, m, stencil_sigma(o, k, np.deg2rad(cfg.yaw_sigma_deg), cfg.yaw_correlation_m)])

    level = gtsam.noiseModel.Diagonal.Sigmas(np.array([cfg.level_sigma_m] * 3 + [np.deg2rad(cfg.level_sigma_deg)]))
    h, w = grid.shape
    out = []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        sigmas = sig(grid.spacing * np.array([dc, dr], dtype=float))
        for r in range(h - 2 * dr):
            for c in range(max(0, -2 * dc), w - max(0, 2 * dc)):
                out.append(_second_difference([grid.key(r + i * dr, c + i * dc) for i in range(3)], sigmas))
    out += [gtsam.PriorFactorVector(grid.key(r, c), np.zeros(4), level) for r in range(h) for c in range(w)]
    return out


@dataclass(frozen=True)
class FieldMeasurement:
    """One registration as a measurement of the field at its centre."""

    pose_key: int
    corners: list[tuple[int, float]]
    c: np.ndarray  # (3,) centre, vehicle frame
    X_c: np.ndarray  # (3,) the registration's map position of the centre
    yaw: float  # the registration's yaw
    covariance: np.ndarray  # (4,4) [x, y, z, yaw] in the map frame


def measurement(
    pose_key: int, T_map_vehicle: np.ndarray, covariance: np.ndarray, c: np.ndarray, T_sc: np.ndarray, grid: FieldGrid
) -> FieldMeasurement:
    """A registration (estimate, body-frame covariance, feature centre ``c``) as a field
    measurement; the field is interpolated where ``T_sc`` places the centre."""
    R = T_map_vehicle[:3, :3]
    q = (T_sc[:3, :3] @ c + T_sc[:3, 3])[:2]
    return FieldMeasurement(
        pose_key,
        grid.corners(q),
        c,
        R @ c + T_map_vehicle[:3, 3],
        float(yaw_of(T_map_vehicle[None])[0]),
        measurement_covariance(T_map_vehicle, covariance, c),
    )


def measurement_covariance(T_map_vehicle: np.ndarray, covariance: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(4,4) [x, y, z, yaw] map-frame covariance of the centre ``c`` from a body-frame pose covariance."""
    J = np.zeros((4, 6))  # body [rx ry rz tx ty tz] -> map [x y z] of the centre and yaw
    J[:3, 3:] = T_map_vehicle[:3, :3]
    J[3, 2] = 1.0
    return J @ covariance_at(covariance, c) @ J.T


def _yaw_gradient(R: np.ndarray) -> np.ndarray:
    """d yaw(R·Exp(ω)) / dω at ω = 0."""
    n = R[0, 0] ** 2 + R[1, 0] ** 2
    return np.array([0.0, (R[1, 0] * R[0, 2] - R[0, 0] * R[1, 2]) / n, (R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]) / n])


def measurement_error(m: FieldMeasurement, W: np.ndarray, f: np.ndarray) -> np.ndarray:
    """[x, y, z, yaw] of W·c + f_xyz minus the registration's centre, and yaw(W) + f_yaw minus its yaw."""
    p = W[:3, :3] @ m.c + W[:3, 3]
    return np.r_[p + f[:3] - m.X_c, wrap_angle(yaw_of(W[None])[0] + f[3] - m.yaw)]


def measurement_factor(m: FieldMeasurement, kernel: str, k: float):
    """The measurement as a robust gtsam factor on the pose and the four grid nodes around q."""
    keys = [m.pose_key] + [key for key, _ in m.corners]

    def error(this, values, H):
        W = values.atPose3(m.pose_key).matrix()
        f = interpolate(values, m.corners)
        if H is not None:
            R = W[:3, :3]
            Hw = np.zeros((4, 6))
            Hw[:3, :3] = -R @ np.array([[0.0, -m.c[2], m.c[1]], [m.c[2], 0.0, -m.c[0]], [-m.c[1], m.c[0], 0.0]])
            Hw[:3, 3:] = R
            Hw[3, :3] = _yaw_gradient(R)
            H[0] = Hw
            for i, (_, w) in enumerate(m.corners):
                H[i + 1] = w * np.eye(4)
        return measurement_error(m, W, f)

    return gtsam.CustomFactor(robust_gaussian(m.covariance, kernel, k), gtsam.KeyVector(keys), error)


def interpolate(values: gtsam.Values, corners: list[tuple[int, float]]) -> np.ndarray:
    """The field (4,) from its grid nodes' values and bilinear weights."""
    return cast(np.ndarray, sum(w * values.atVector(k) for k, w in corners))  # corners: never empty


def field_at(values: gtsam.Values, grid: FieldGrid, xy: np.ndarray) -> np.ndarray:
    return interpolate(values, grid.corners(xy))


def compose(W: np.ndarray, f: np.ndarray) -> np.ndarray:
    """E ∘ W with E the field's local rigid transform at the car: rotate by f_yaw about the car,
    then shift by f_xyz."""
    c, s = np.cos(f[3]), np.sin(f[3])
    X = W.copy()
    X[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ W[:3, :3]
    X[:3, 3] = W[:3, 3] + f[:3]
    return X


def solve_with_field(
    base: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    unaries: list,
    T_sc: list[np.ndarray],
    cfg: FieldConfig,
    kernel_k: tuple[float, float],
    prune_chi2: float,
    max_iterations: int,
    stack_mb: int,
    margin_m: float,
    solver: Callable[..., gtsam.Values] = optimize_python_factors,
    partitions: GraphSolver | None = None,
    marginal_unaries: list | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, FieldGrid, list[int]]:
    """``base`` (world-frame poses: odometry, GNSS, loops) plus the field and the accepted
    registrations ``unaries`` (vehicle_to_map.NodeResult) as field measurements, solved robustly
    (Huber, prune, Cauchy) with ``solver`` (bench/bench_field_solve.py compares gtsam's LM), or by
    partitions where ``partitions`` (the graph stage's choice, graph/solver.py) says so.
    ``marginal_unaries``: the same registrations, one for one, with the covariances the returned
    graph gives them for marginals (default ``unaries``): the estimate is not changed by them.
    Returns (final graph, a ``FieldGraph``; values; grid; pruned indices into the accepted)."""
    grid = FieldGrid.covering(np.vstack([T[:, :2, 3] for T in T_sc]), margin_m + cfg.spacing_m, cfg.spacing_m)
    graph = gtsam.NonlinearFactorGraph(base)
    for f in field_prior(grid, cfg):
        graph.add(f)
    use = [u for u in unaries if u.accepted]
    meas = [
        measurement(node_key(u.run, u.node), u.T_map_vehicle, u.covariance, u.feature_centre, T_sc[u.run][u.node], grid)
        for u in use
    ]
    if marginal_unaries is not None and len(marginal_unaries) != len(unaries):
        raise ValueError(f"{len(marginal_unaries)} marginal unaries for {len(unaries)} unaries")
    values = gtsam.Values(initial)
    # start the field at the median correction: its level is ~1 m, hundreds of registration sigmas
    start = (
        -np.median([measurement_error(m, T_sc[u.run][u.node], np.zeros(4)) for m, u in zip(meas, use)], axis=0)
        if meas
        else np.zeros(4)
    )
    for r in range(grid.shape[0]):
        for c in range(grid.shape[1]):
            values.insert(grid.key(r, c), start)

    def residual2(i: int, v: gtsam.Values) -> float:
        m = meas[i]
        e = measurement_error(m, v.atPose3(m.pose_key).matrix(), interpolate(v, m.corners))
        return float(e @ np.linalg.solve(m.covariance, e))

    recipes = Recipes()  # a CustomFactor cannot be pickled: a partition's worker makes it again

    def factor(i: int, kernel: str):
        k = kernel_k[0] if kernel == "huber" else kernel_k[1]
        return recipes.make(Recipe(measurement_factor, (meas[i], kernel, k)))

    if partitions is not None and partitions.partitioned:
        solver = functools.partial(partitions.solve, recipes=recipes, places=grid.places())
    values, pruned, final = robust_two_stage(
        graph, values, len(meas), factor, residual2, prune_chi2, max_iterations, stack_mb, solver
    )
    if marginal_unaries is not None:  # the kept measurements again, with their marginal covariances
        final = gtsam.NonlinearFactorGraph(graph)
        dropped = set(pruned)
        widened = [u for u in marginal_unaries if u.accepted]
        for i in (i for i in range(len(meas)) if i not in dropped):
            u = widened[i]
            m = dataclasses.replace(
                meas[i], covariance=measurement_covariance(u.T_map_vehicle, u.covariance, u.feature_centre)
            )
            final.add(recipes.make(Recipe(measurement_factor, (m, "cauchy", kernel_k[1]))))
    return FieldGraph(final, recipes), values, grid, pruned


class FieldGraph(gtsam.NonlinearFactorGraph):
    """A map-consistent graph and the recipes of its measurements (Python factors, which cannot
    be pickled): what a partitioned marginal sends its workers (``map_pose_sigmas_of_runs``)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, recipes: Recipes) -> None:
        super().__init__(graph)
        self.recipes = recipes


def map_poses(values: gtsam.Values, grid: FieldGrid, keys: list[int]) -> np.ndarray:
    """(K,4,4) map-consistent poses E(x) ∘ W of the world-frame pose ``keys``."""
    out = []
    for k in keys:
        W = values.atPose3(k).matrix()
        out.append(compose(W, field_at(values, grid, W[:2, 3])))
    return np.array(out)


def map_pose_sigmas(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    grid: FieldGrid,
    keys: list[int],
    every: int,
    stack_mb: int,
    solver: GraphSolver | None = None,
) -> np.ndarray:
    """(K,6) 1-sigma [rx ry rz tx ty tz] (body frame) of the map-consistent poses of one run:
    ``map_pose_sigmas_of_runs`` of that run."""
    return map_pose_sigmas_of_runs(graph, values, grid, [keys], every, stack_mb, solver)[0]


def map_pose_sigmas_of_runs(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    grid: FieldGrid,
    runs: list[list[int]],
    every: int,
    stack_mb: int,
    solver: GraphSolver | None = None,
) -> list[np.ndarray]:
    """Per run, (K,6) 1-sigma [rx ry rz tx ty tz] (body frame) of the map-consistent poses: the
    joint marginal of W and the field's four grid nodes at the car, through X = E(x) ∘ W; queried
    at every ``every``-th key and interpolated between. The joints come from ``gtsam.Marginals``
    of the whole graph, or by partitions where ``solver`` partitions (graph/solver.py; the
    measurements travel as the recipes a ``FieldGraph`` carries)."""
    queries = [_sigma_queries(values, grid, keys, every) for keys in runs]
    key_sets = [ks for q in queries for ks, _ in q[1]]
    if solver is not None and solver.partitioned:
        recipes = graph.recipes if isinstance(graph, FieldGraph) else None
        joints = solver.joint_marginals(graph, values, key_sets, stack_mb, recipes, grid.places())
    else:
        joints = one_piece_joint_marginals(graph, values, key_sets, stack_mb)
    out, at = [], 0
    for keys, (idx, sets) in zip(runs, queries):
        sig = np.array([np.sqrt(np.diag(J @ C @ J.T)) for (_, J), C in zip(sets, joints[at : at + len(sets)])])
        at += len(sets)
        out.append(np.column_stack([np.interp(np.arange(len(keys)), idx, sig[:, d]) for d in range(6)]))
    return out


def _sigma_queries(
    values: gtsam.Values, grid: FieldGrid, keys: list[int], every: int
) -> tuple[list[int], list[tuple[list[int], np.ndarray]]]:
    """(queried indices, per index: the keys [W, four grid nodes at the car] and the Jacobian of
    X = E(x) ∘ W's body perturbation with respect to them)."""
    idx = sorted(set(list(range(0, len(keys), every)) + [len(keys) - 1]))
    out = []
    for i in idx:
        W = values.atPose3(keys[i]).matrix()
        corners = grid.corners(W[:2, 3])
        R = compose(W, field_at(values, grid, W[:2, 3]))[:3, :3]
        J = np.zeros((6, 6 + 4 * len(corners)))
        J[:, :6] = np.eye(6)  # a body perturbation of W is (to first order) one of X
        for j, (_, w) in enumerate(corners):
            J[3:, 6 + 4 * j : 9 + 4 * j] = w * R.T  # the field's shift, into X's body frame
            J[:3, 9 + 4 * j] = w * R.T[:, 2]  # its rotation about the vertical
        out.append(([keys[i]] + [k for k, _ in corners], J))
    return idx, out
