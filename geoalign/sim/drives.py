"""Drives along the road network: routes, lane-following paths, speed profiles, 10 Hz poses.

Routes prefer the least-driven edge in each direction, so repeated runs cover every street
several times in both directions (the loop closures and the alignment need the overlap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d

from geoalign.config import DriveConfig
from geoalign.geometry import arc_length, pose_from_xyz_rpy
from geoalign.sim.roads import RoadNetwork, resample_polyline
from geoalign.sim.terrain import Terrain

_JUNCTION_TRIM_M = 9.0
_PATH_STEP_M = 0.25


@dataclass(frozen=True)
class Drive:
    name: str
    t: np.ndarray  # (N,) float64 seconds
    T_world_vehicle: np.ndarray  # (N,4,4)
    speed: np.ndarray  # (N,) m/s

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.T_world_vehicle[:, :2, 3], axis=0), axis=1).sum())


def plan_routes(roads: RoadNetwork, cfg: DriveConfig, rng: np.random.Generator) -> list[list[tuple[int, int]]]:
    """Each run as a list of (edge, start node), favouring directed edges driven least so far."""
    visits: dict[tuple[int, int], int] = {}
    routes = []
    for _ in range(cfg.runs):
        node = int(rng.integers(len(roads.nodes)))
        prev_edge, length, route = -1, 0.0, []
        while length < cfg.run_length_m:
            options = [(e, o) for e, o in roads.incident(node) if e != prev_edge] or roads.incident(node)
            # strongly prefer the directed edge driven least so far: every street, both ways, often
            weights = np.array([1.0 / (1.0 + visits.get((e, node), 0)) ** 6 for e, _ in options])
            e, other = options[int(rng.choice(len(options), p=weights / weights.sum()))]
            visits[(e, node)] = visits.get((e, node), 0) + 1
            route.append((e, node))
            length += roads.edges[e].length
            prev_edge, node = e, other
        routes.append(route)
    return routes


def route_path(
    roads: RoadNetwork, route: list[tuple[int, int]], cfg: DriveConfig
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The lane-centre path (K,2) at 0.25 m spacing, its speed limit (K,), and junction indices."""
    pieces: list[np.ndarray] = []
    limits: list[np.ndarray] = []
    junctions: list[int] = []
    for i, (e, start) in enumerate(route):
        edge = roads.edges[e]
        line = resample_polyline(roads.oriented_polyline(e, start), 1.0)
        offset = cfg.arterial_lane_offset_m if edge.kind == "arterial" else cfg.lane_offset_m
        line = line + _right_normals(line) * offset
        s = arc_length(line)
        keep = (s >= (_JUNCTION_TRIM_M if i > 0 else 0)) & (
            s <= s[-1] - (_JUNCTION_TRIM_M if i < len(route) - 1 else 0)
        )
        line = line[keep]
        if pieces:
            turn = _hermite(pieces[-1][-1], _end_dir(pieces[-1], -1), line[0], _end_dir(line, 0))
            junctions.append(sum(len(p) for p in pieces))
            pieces.append(turn[1:-1])
            limits.append(np.full(len(turn) - 2, cfg.street_speed_mps))
        pieces.append(line)
        limits.append(np.full(len(line), cfg.arterial_speed_mps if edge.kind == "arterial" else cfg.street_speed_mps))
    raw = np.vstack(pieces)
    raw_limit = np.concatenate(limits)
    s_raw = arc_length(raw)
    path = resample_polyline(raw, _PATH_STEP_M)
    s = arc_length(path)
    limit = raw_limit[np.clip(np.searchsorted(s_raw, s), 0, len(raw_limit) - 1)]
    junction_idx = [int(np.searchsorted(s, s_raw[j])) for j in junctions]
    return path, limit, junction_idx


def _right_normals(p: np.ndarray) -> np.ndarray:
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.column_stack([d[:, 1], -d[:, 0]])


def _end_dir(p: np.ndarray, end: int) -> np.ndarray:
    d = p[-1] - p[-4] if end == -1 else p[3] - p[0]
    return d / np.linalg.norm(d)


def _hermite(p0, d0, p1, d1, step: float = 0.5) -> np.ndarray:
    """A cubic Hermite curve from p0 (direction d0) to p1 (direction d1): the turn at a junction."""
    chord = float(np.linalg.norm(p1 - p0))
    n = max(3, int(np.ceil(chord / step)))
    u = np.linspace(0, 1, n)[:, None]
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p0 + h10 * chord * d0 + h01 * p1 + h11 * chord * d1


def speed_profile(path: np.ndarray, limit: np.ndarray, stops: list[int], cfg: DriveConfig) -> np.ndarray:
    """Speed at each path point: limits, curvature (lateral acceleration), stops, accel limits."""
    heading = np.unwrap(np.arctan2(*np.gradient(path, axis=0)[:, ::-1].T))
    # curvature over ~10 m: the polyline's vertex kinks are not what a driver steers by
    kappa = uniform_filter1d(np.abs(np.gradient(heading)) / _PATH_STEP_M, size=41, mode="nearest")
    v = np.minimum(limit, np.sqrt(cfg.max_lateral_accel_mps2 / np.maximum(kappa, 1e-6)))
    v[0] = v[-1] = 0.0
    v[stops] = 0.0
    ds = _PATH_STEP_M
    for i in range(1, len(v)):  # accelerate forward, brake backward
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * cfg.max_accel_mps2 * ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * cfg.max_accel_mps2 * ds))
    return v


def simulate_drive(
    name: str,
    roads: RoadNetwork,
    route: list[tuple[int, int]],
    t0: float,
    cfg: DriveConfig,
    rng: np.random.Generator,
    terrain: Terrain | None = None,
) -> Drive:
    """True vehicle poses at ``cfg.pose_rate_hz``: on the road surface, small roll and pitch; on
    ``terrain`` (hills) at its height, tilted with its slope."""
    path, limit, junctions = route_path(roads, route, cfg)
    stops = [j for j in junctions if rng.random() < cfg.stop_probability]
    v = speed_profile(path, limit, stops, cfg)
    v_mid = np.maximum((v[1:] + v[:-1]) / 2, 0.05)  # a stop is passed at walking pace, then held
    t_path = np.concatenate([[0.0], np.cumsum(_PATH_STEP_M / v_mid)])
    dwell = np.zeros(len(path))
    dwell[stops] = rng.uniform(*cfg.stop_duration_s, len(stops))
    t_path += np.cumsum(dwell)
    # the held time is inserted after the stop point: duplicate it so s(t) holds still there
    t_knots = np.concatenate([t_path, t_path[stops] - dwell[stops]])
    s_path = np.arange(len(path)) * _PATH_STEP_M
    s_knots = np.concatenate([s_path, s_path[stops]])
    order = np.lexsort((s_knots, t_knots))
    t_knots, s_knots = t_knots[order], s_knots[order]
    t = np.arange(0.0, t_knots[-1], 1.0 / cfg.pose_rate_hz)
    s = np.interp(t, t_knots, s_knots)
    xy = np.column_stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])])
    d = np.gradient(path, axis=0)
    heading_path = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    yaw = np.interp(s, s_path, heading_path)
    speed = np.gradient(s, t)
    accel = np.gradient(speed, t)
    yaw_rate = np.gradient(yaw, t)
    # body motion: roll into the turn's outside, pitch under braking, plus road roughness
    roll = -0.006 * speed * yaw_rate + _smooth_noise(len(t), 0.002, 10, rng)
    pitch = 0.004 * accel + _smooth_noise(len(t), 0.002, 10, rng)
    xyz = np.column_stack([xy, np.zeros(len(t))])
    if terrain is not None:
        xyz[:, 2] = terrain.height(xy)
        g = terrain.gradient(xy)
        forward = np.column_stack([np.cos(yaw), np.sin(yaw)])
        left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
        # nose up on an uphill (pitch about y: positive pitch lowers the nose); left side up
        # where the road rises to the left (positive roll lifts +y)
        pitch = pitch - np.arctan(np.einsum("ij,ij->i", g, forward))
        roll = roll + np.arctan(np.einsum("ij,ij->i", g, left))
    T = pose_from_xyz_rpy(xyz, np.column_stack([roll, pitch, yaw]))
    return Drive(name, t0 + t, T, speed)


def _smooth_noise(n: int, sigma: float, width: int, rng: np.random.Generator) -> np.ndarray:
    kernel = np.hanning(2 * width + 1)
    x = np.convolve(rng.standard_normal(n + 2 * width), kernel / np.linalg.norm(kernel), mode="valid")
    return sigma * x[:n]
