"""LiDAR loop closures: candidates by proximity of the current estimate, submap-to-submap GICP,
verification, and (for robustness experiments only) injected false loops."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from geoalign.geometry import arc_length, interpolate_poses, invert, wrap_angle, yaw_of
from geoalign.graph.config import LoopConfig
from geoalign.graph.nodes import RunNodes, scale_odometry
from geoalign.io.store import DatasetStore
from geoalign.io.tables import columns_to_records, records_to_columns
from geoalign.registration import RegistrationConfig, prepare, register
from geoalign.registration.submaps import accumulate_spins


@dataclass(frozen=True)
class LoopClosure:
    run_a: int  # target side: index into the runs list
    node_a: int
    run_b: int  # source side
    node_b: int
    T_a_b: np.ndarray  # measured T_vehicle_a_vehicle_b
    covariance: np.ndarray  # (6,6) [rx, ry, rz, tx, ty, tz]
    accepted: bool
    reason: str
    inlier_ratio: float
    jump_m: float
    degenerate: bool
    injected: bool = False

    @property
    def key(self) -> tuple[int, int, int, int]:
        """The candidate it verified: (run_a, node_a, run_b, node_b)."""
        return self.run_a, self.node_a, self.run_b, self.node_b

    @staticmethod
    def to_columns(loops: list[LoopClosure]) -> dict[str, np.ndarray]:
        """A table of ``loops``: scalar fields, then the measurement's pose and covariance columns."""
        return records_to_columns(loops, LoopClosure, pose="T_a_b", covariance="covariance")

    @staticmethod
    def from_columns(cols: dict[str, np.ndarray]) -> list[LoopClosure]:
        """The inverse of ``to_columns``."""
        return columns_to_records(cols, LoopClosure, pose="T_a_b", covariance="covariance")


def find_candidates(runs: list[RunNodes], T_est: list[np.ndarray], cfg: LoopConfig) -> list[tuple[int, int, int, int]]:
    """(run_a, node_a, run_b, node_b): one partner per candidate node and other pass, nearest first."""
    xy = np.vstack([T[:, :2, 3] for T in T_est])
    owner = np.concatenate([np.full(len(T), r) for r, T in enumerate(T_est)])
    index = np.concatenate([np.arange(len(T)) for T in T_est])
    tree = cKDTree(xy)
    out, seen = [], set()
    for ra in range(len(runs)):
        dist = arc_length(T_est[ra][:, :2, 3])
        picks = np.unique(np.searchsorted(dist, np.arange(0.0, dist[-1], cfg.candidate_every_m)))
        for na in picks:
            partner = _best_partner(tree, xy, owner, index, runs, T_est, ra, int(na), cfg)
            for rb, nb in partner:
                key = (min((ra, na), (rb, nb)), max((ra, na), (rb, nb)))
                if key not in seen:
                    seen.add(key)
                    out.append((ra, int(na), rb, int(nb)))
    return out


def _best_partner(tree, xy, owner, index, runs, T_est, ra, na, cfg: LoopConfig) -> list[tuple[int, int]]:
    """The nearest node of each other pass near node (ra, na) within the radius and heading gate."""
    near = tree.query_ball_point(xy[_flat(T_est, ra, na)], cfg.radius_m)
    yaw_a = yaw_of(T_est[ra][na])
    best: dict[tuple[int, int], tuple[float, int]] = {}
    for f in near:
        rb, nb = int(owner[f]), int(index[f])
        if rb == ra and abs(runs[ra].t[na] - runs[rb].t[nb]) < cfg.min_separation_s:
            continue
        if abs(wrap_angle(yaw_of(T_est[rb][nb]) - yaw_a)) > np.deg2rad(cfg.max_heading_diff_deg):
            continue
        d = float(np.linalg.norm(xy[f] - xy[_flat(T_est, ra, na)]))
        # one partner per other run, and per separate pass of the same run (10 s buckets)
        bucket = (rb, int(runs[rb].t[nb] // 10.0) if rb == ra else -1)
        if bucket not in best or d < best[bucket][0]:
            best[bucket] = (d, nb)
    return [(b[0], nb) for b, (_, nb) in best.items()]


def _flat(T_est: list[np.ndarray], r: int, n: int) -> int:
    return int(sum(len(T) for T in T_est[:r]) + n)


class SubmapCache:
    """Submaps (vehicle frame of their node) built once per node, from odometry-relative poses."""

    def __init__(self, store: DatasetStore, runs: list[RunNodes], cfg: LoopConfig, reg: RegistrationConfig) -> None:
        self.store, self.runs, self.cfg, self.reg = store, runs, cfg, reg
        self._odo = {r.run: store.read_odometry(r.run) for r in runs}
        self._spins = {r.run: store.spins(r.run) for r in runs}
        self._cache: OrderedDict[tuple[int, int], object] = OrderedDict()

    def get(self, r: int, n: int, capacity: int = 64):
        """The prepared submap of node n of run r; least recently used ones are dropped (each
        holds ~5 MB of points, covariances and a KdTree: all of them would not fit)."""
        if (r, n) in self._cache:
            self._cache.move_to_end((r, n))
        else:
            self._cache[(r, n)] = prepare(self.points(r, n), self.reg)
            while len(self._cache) > capacity:
                self._cache.popitem(last=False)
        return self._cache[(r, n)]

    def points(self, r: int, n: int) -> np.ndarray:
        run = self.runs[r]
        reader, odo = self._spins[run.run], self._odo[run.run]
        t0, t1 = run.t[n] - self.cfg.submap_half_window_s, run.t[n] + self.cfg.submap_half_window_s
        ts = reader.timestamps
        idx = np.flatnonzero((ts >= max(t0, odo.t[0])) & (ts <= min(t1, odo.t[-1])))
        T_odom_k = scale_odometry(interpolate_poses(ts[idx], odo.t, odo.T_odom_vehicle), run.scale)
        T_node_k = invert(run.T_odom[n]) @ T_odom_k
        return accumulate_spins(
            reader,
            idx,
            T_node_k,
            self.store.meta.T_vehicle_lidar,
            voxel=self.cfg.submap_voxel_m,
            max_range=self.cfg.submap_max_range_m,
        )


def verify_candidate(
    cache: SubmapCache,
    cand: tuple[int, int, int, int],
    T_est: list[np.ndarray],
    cfg: LoopConfig,
    reg: RegistrationConfig,
) -> LoopClosure:
    ra, na, rb, nb = cand
    T_init = invert(T_est[ra][na]) @ T_est[rb][nb]
    result = register(cache.get(rb, nb), cache.get(ra, na), T_init, reg)
    jump = float(np.linalg.norm(result.T_target_source[:3, 3] - T_init[:3, 3]))
    reason = result.reason
    if result.accepted and result.inlier_ratio < cfg.min_inlier_ratio:
        reason = f"inlier ratio {result.inlier_ratio:.2f} < {cfg.min_inlier_ratio}"
    cov = _floored(result.covariance, cfg)
    return LoopClosure(
        ra,
        na,
        rb,
        nb,
        result.T_target_source,
        cov,
        not reason,
        reason,
        float(result.inlier_ratio),
        jump,
        bool(result.degenerate),
    )


def _floored(cov: np.ndarray, cfg: LoopConfig) -> np.ndarray:
    """Raise the diagonal to the floors: GICP on good geometry claims sub-millimetre sigmas."""
    floor = np.array([np.deg2rad(cfg.sigma_floor_deg)] * 3 + [cfg.sigma_floor_m] * 3) ** 2
    out = cov.copy()
    d = np.diag(out)
    out[np.diag_indices(6)] = np.maximum(d, floor)
    return out


def inject_false_loops(
    runs: list[RunNodes], T_est: list[np.ndarray], n: int, rng: np.random.Generator
) -> list[LoopClosure]:
    """``n`` wrong loops that look verified: places 15-60 m apart claimed to coincide within ~1 m,
    with a confident covariance (what a repetitive street front can make GICP believe)."""
    flat = [(r, k) for r, T in enumerate(T_est) for k in range(len(T))]
    out: list[LoopClosure] = []
    while len(out) < n:
        (ra, na), (rb, nb) = (flat[i] for i in rng.choice(len(flat), 2, replace=False))
        gap = float(np.linalg.norm(T_est[ra][na][:3, 3] - T_est[rb][nb][:3, 3]))
        if not 15.0 < gap < 60.0:
            continue
        T = np.eye(4)
        T[:2, 3] = rng.uniform(-1.0, 1.0, 2)
        cov = np.diag([np.deg2rad(0.05)] * 3 + [0.02] * 3) ** 2
        out.append(LoopClosure(ra, na, rb, nb, T, cov, True, "", 0.9, gap, False, injected=True))
    return out
