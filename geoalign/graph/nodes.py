"""Graph nodes of one run: times, odometry and GNSS at the nodes, and an initial estimate."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.geometry import body_increments, interpolate_poses, invert, yaw_of
from geoalign.graph.config import GraphConfig
from geoalign.io.store import DatasetStore


@dataclass(frozen=True)
class RunNodes:
    run: str
    spin: np.ndarray  # (K,) spin index of each node
    t: np.ndarray  # (K,) node times (the spin timestamps)
    T_odom: np.ndarray  # (K,4,4) integrated odometry at the nodes
    gnss_xyz: np.ndarray  # (K,3) local-frame fix interpolated to the node, NaN where none
    gnss_sigma: np.ndarray  # (K,3) reported sigma, NaN where none
    T_init: np.ndarray  # (K,4,4) initial T_local_vehicle: odometry placed onto the GNSS track
    scale: float = 1.0  # applied to the odometry's translations (T_odom is already scaled)
    yaw_rate_bias_rps: float = 0.0  # taken out of the odometry's heading (T_odom is already corrected)

    def __len__(self) -> int:
        return len(self.t)


def gnss_at(t_nodes: np.ndarray, t: np.ndarray, xyz: np.ndarray, sigma: np.ndarray, max_gap: float):
    """Fixes linearly interpolated to ``t_nodes``; NaN where no fix lies within ``max_gap`` on both sides."""
    out_xyz = np.full((len(t_nodes), 3), np.nan)
    out_sigma = np.full((len(t_nodes), 3), np.nan)
    if len(t) < 2:
        return out_xyz, out_sigma
    i = np.clip(np.searchsorted(t, t_nodes), 1, len(t) - 1)
    ok = (t_nodes - t[i - 1] <= max_gap) & (t[i] - t_nodes <= max_gap) & (t_nodes >= t[0]) & (t_nodes <= t[-1])
    w = np.clip((t_nodes - t[i - 1]) / np.maximum(t[i] - t[i - 1], 1e-9), 0, 1)[:, None]
    out_xyz[ok] = ((1 - w) * xyz[i - 1] + w * xyz[i])[ok]
    out_sigma[ok] = np.maximum(sigma[i - 1], sigma[i])[ok]
    return out_xyz, out_sigma


def rigid_2d_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The yaw + translation (and z offset) T (4,4) minimising |T src - dst|² (Umeyama, no scale)."""
    a, b = src[:, :2] - src[:, :2].mean(0), dst[:, :2] - dst[:, :2].mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    R = (u @ vt).T
    if np.linalg.det(R) < 0:
        R = (u @ np.diag([1.0, -1.0]) @ vt).T
    T = np.eye(4)
    T[:2, :2] = R
    T[:2, 3] = dst[:, :2].mean(0) - R @ src[:, :2].mean(0)
    T[2, 3] = float(np.mean(dst[:, 2] - src[:, 2]))
    return T


def odometry_scale(src: np.ndarray, dst: np.ndarray) -> float:
    """The horizontal scale of the odometry track against the GNSS track (Umeyama similarity).

    The wheel odometry's scale error is constant per run (tyre radius); GNSS over a whole run pins
    it far better (bias difference / run length: ~0.03 % over 1 km) than the graph can at each
    increment, where it would be modelled as independent noise."""
    a, b = src[:, :2] - src[:, :2].mean(0), dst[:, :2] - dst[:, :2].mean(0)
    u, sv, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    return float((sv[0] + d * sv[1]) / max(float((a**2).sum()), 1e-12))


def run_nodes(store: DatasetStore, run: str, cfg: GraphConfig) -> RunNodes:
    """Nodes at every ``cfg.node_every``-th spin within the odometry's time span."""
    spins = store.spins(run)
    odo = store.read_odometry(run)
    gnss = store.read_gnss(run)
    t_spins = spins.timestamps
    keep = np.arange(0, len(t_spins), cfg.node_every)
    keep = keep[(t_spins[keep] >= odo.t[0]) & (t_spins[keep] <= odo.t[-1])]
    if len(keep) < 2:
        raise GeoalignError(f"run {run}: fewer than 2 spins inside the odometry's time span; cannot build a graph")
    t = t_spins[keep]
    T_odom = interpolate_poses(t, odo.t, odo.T_odom_vehicle)
    g_t, g_xyz, g_sigma = _apply_outage(run, gnss.t, gnss.xyz_local, gnss.sigma, cfg)
    xyz, sigma = gnss_at(t, g_t, g_xyz, g_sigma, cfg.gnss.max_interp_gap_s)
    fixed = np.isfinite(xyz[:, 0])
    if fixed.sum() < 10:
        raise GeoalignError(
            f"run {run}: only {int(fixed.sum())} nodes have a GNSS fix; the self-consistent graph needs GNSS "
            "in every run to place it (drop the run or supply its GNSS)"
        )
    scale = odometry_scale(T_odom[fixed, :3, 3], xyz[fixed]) if cfg.estimate_odometry_scale else 1.0
    T_odom = scale_odometry(T_odom, scale)
    T_init = rigid_2d_fit(T_odom[fixed, :3, 3], xyz[fixed]) @ T_odom
    return RunNodes(run, keep, t, T_odom, xyz, sigma, T_init, scale)


def fitted_scale(T_odom: np.ndarray, T_solved: np.ndarray) -> float:
    """The factor that best maps the odometry's increments onto the solved trajectory's (least
    squares over every increment, each in its own start frame)."""
    d_odo, d_sol = body_increments(T_odom), body_increments(T_solved)
    norm = float((d_odo**2).sum())
    return float((d_odo * d_sol).sum() / norm) if norm > 1e-9 else 1.0


def rescaled(run: RunNodes, factor: float) -> RunNodes:
    """``run`` with its odometry's translations multiplied by ``factor`` (scale accumulates)."""
    return dataclasses.replace(run, T_odom=scale_odometry(run.T_odom, factor), scale=run.scale * factor)


def fitted_yaw_rate_bias(t: np.ndarray, T_odom: np.ndarray, T_solved: np.ndarray) -> float:
    """The constant yaw-rate bias (rad/s) that best explains how the odometry's heading drifts
    from the solved trajectory's: the slope over time of their heading difference (least squares
    with an offset, so neither end's noise decides it). A gyro's bias is constant over a run to
    first order, while the graph's odometry noise is a random walk that averages it away."""
    t = np.asarray(t, dtype=np.float64)
    if len(t) < 3 or t[-1] - t[0] <= 0:
        return 0.0
    drift = np.unwrap(yaw_of(T_odom)) - np.unwrap(yaw_of(T_solved))
    A = np.column_stack([np.ones_like(t), t - t[0]])
    return float(np.linalg.lstsq(A, drift, rcond=None)[0][1])


def yaw_rate_corrected(run: RunNodes, bias_rps: float) -> RunNodes:
    """``run`` with a constant yaw-rate bias taken out of its odometry: each increment's rotation
    turned back by bias·dt about the vehicle's z axis and the poses integrated again, so the
    positions follow the corrected heading (the correction accumulates in ``yaw_rate_bias_rps``)."""
    T = np.asarray(run.T_odom, dtype=np.float64)
    steps = invert(T[:-1]) @ T[1:]
    angle = -bias_rps * np.diff(run.t)
    c, s = np.cos(angle), np.sin(angle)
    turn = np.tile(np.eye(4), (len(steps), 1, 1))
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1] = c, -s, s, c
    out = np.empty_like(T)
    out[0] = T[0]
    for k, step in enumerate(steps @ turn):
        out[k + 1] = out[k] @ step
    return dataclasses.replace(run, T_odom=out, yaw_rate_bias_rps=run.yaw_rate_bias_rps + bias_rps)


def refined_odometry(run: RunNodes, T_solved: np.ndarray, *, yaw_rate: bool, scale: bool = True) -> RunNodes:
    """``run``'s odometry fitted to a solved trajectory: with ``yaw_rate`` its constant yaw-rate
    bias taken out first, then with ``scale`` its scale fitted."""
    if yaw_rate:
        run = yaw_rate_corrected(run, fitted_yaw_rate_bias(run.t, run.T_odom, T_solved))
    return rescaled(run, fitted_scale(run.T_odom, T_solved)) if scale else run


def scale_odometry(T_odom: np.ndarray, scale: float) -> np.ndarray:
    """Odometry poses with every increment's translation scaled (the odom frame starts at the run)."""
    out = np.array(T_odom, dtype=np.float64, copy=True)
    out[:, :3, 3] *= scale
    return out


def _apply_outage(run: str, t, xyz, sigma, cfg: GraphConfig):
    """Drop fixes in the configured outage window (robustness experiments)."""
    if cfg.gnss_outage is None or cfg.gnss_outage[0] != run:
        return t, xyz, sigma
    start = t[0] + cfg.gnss_outage[1]
    keep = (t < start) | (t > start + cfg.gnss_outage[2])
    return t[keep], xyz[keep], sigma[keep]
