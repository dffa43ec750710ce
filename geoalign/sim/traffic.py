"""Moving traffic of the drive epoch: other cars driving the road network while a run records.

They are boxes, not mesh triangles (the Embree scene is static): the LiDAR intersects a spin's
rays with the boxes of the cars near it at that moment (``TrafficBoxes``) and keeps the nearer of
that and the mesh hit. They never appear in the aerial data. Each car follows a random route at
a constant fraction of the speed limit in the lane a drive would use, both directions, and
leaves the scene at the end of its route.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.config import DriveConfig
from geoalign.geometry import arc_length
from geoalign.sim.drives import route_path
from geoalign.sim.roads import RoadNetwork
from geoalign.sim.terrain import Terrain

CAR_BOTTOM_M, CAR_TOP_M = 0.25, 1.5  # body above the road
CAR_REFLECTIVITY = 0.45
_CLEARANCE_M = 6.0  # a car this close to the sensor would be inside the recording car: left out


@dataclass(frozen=True)
class TrafficCar:
    path: np.ndarray  # (K,2) lane-centre path, world frame
    s: np.ndarray  # (K,) arc length along it
    heading: np.ndarray  # (K,) rad
    speed: float  # m/s
    s0: float  # arc length at t0
    t0: float
    length: float
    width: float

    def state(self, t: float) -> tuple[np.ndarray, float] | None:
        """(xy, yaw) at time ``t``, or None once it has left its route."""
        s = self.s0 + self.speed * (t - self.t0)
        if s < 0 or s > self.s[-1]:
            return None
        xy = np.array([np.interp(s, self.s, self.path[:, 0]), np.interp(s, self.s, self.path[:, 1])])
        return xy, float(np.interp(s, self.s, self.heading))


def plan_traffic(
    roads: RoadNetwork, cfg: DriveConfig, t0: float, duration: float, rng: np.random.Generator
) -> list[TrafficCar]:
    """The traffic of one run: Poisson(``traffic_per_km`` x network length) cars over [t0, t0 + duration]."""
    if cfg.traffic_per_km <= 0:
        return []
    network_km = sum(e.length for e in roads.edges) / 1000.0
    cars = []
    for _ in range(int(rng.poisson(cfg.traffic_per_km * network_km))):
        factor = rng.uniform(*cfg.traffic_speed_factor)
        speed = factor * cfg.street_speed_mps
        route = _random_route(roads, speed * duration + 200.0, rng)
        path, _, _ = route_path(roads, route, cfg)
        s = arc_length(path)
        d = np.gradient(path, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        s0 = float(rng.uniform(0.0, min(150.0, s[-1])))
        cars.append(TrafficCar(path, s, heading, speed, s0, t0, rng.uniform(4.0, 4.9), rng.uniform(1.7, 1.9)))
    return cars


def _random_route(roads: RoadNetwork, length: float, rng: np.random.Generator) -> list[tuple[int, int]]:
    node = int(rng.integers(len(roads.nodes)))
    route: list[tuple[int, int]] = []
    prev, total = -1, 0.0
    while total < length:
        options = [(e, o) for e, o in roads.incident(node) if e != prev] or roads.incident(node)
        e, other = options[int(rng.integers(len(options)))]
        route.append((e, node))
        total += roads.edges[e].length
        prev, node = e, other
    return route


@dataclass(frozen=True)
class TrafficBoxes:
    """The traffic at one moment: oriented boxes (world frame)."""

    centre: np.ndarray  # (M,3) centre of the box
    yaw: np.ndarray  # (M,)
    half: np.ndarray  # (M,3) half sizes

    @staticmethod
    def at(cars: list[TrafficCar], t: float, terrain: Terrain | None, near: np.ndarray, radius: float) -> TrafficBoxes:
        """The cars on the road at ``t`` within ``radius`` of ``near`` (3,), but not within a car
        length of it (the recording car's own place)."""
        rows = []
        for c in cars:
            st = c.state(t)
            if st is None:
                continue
            xy, yaw = st
            dist = float(np.hypot(*(xy - near[:2])))
            if dist > radius or dist < _CLEARANCE_M:
                continue
            z = float(terrain.height(xy)[0]) if terrain is not None else 0.0
            rows.append((xy[0], xy[1], z + (CAR_BOTTOM_M + CAR_TOP_M) / 2, yaw, c.length, c.width))
        a = np.array(rows, dtype=np.float64).reshape(-1, 6)
        half = np.column_stack([a[:, 4] / 2, a[:, 5] / 2, np.full(len(a), (CAR_TOP_M - CAR_BOTTOM_M) / 2)])
        return TrafficBoxes(a[:, :3], a[:, 3], half)

    def __len__(self) -> int:
        return len(self.yaw)

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit of rays (N,3 origins and unit directions) with any box: distance (N,) (inf:
        none) and the world-frame unit normal of the face hit (N,3)."""
        n = len(origins)
        best = np.full(n, np.inf)
        normal = np.zeros((n, 3))
        if not len(self):
            return best, normal
        # only the rays whose azimuth points at a box are tested against it (the slab test of
        # every ray against every box would cost more than the spin's mesh cast)
        centre = origins.mean(axis=0)
        spread = float(np.linalg.norm(origins - centre, axis=1).max())  # a raw spin moves its origin
        azimuth = np.arctan2(dirs[:, 1], dirs[:, 0])
        for c, yaw, h in zip(self.centre, self.yaw, self.half):
            to_box = c[:2] - centre[:2]
            reach = float(np.hypot(h[0], h[1])) + spread + 0.5
            dist = float(np.hypot(*to_box))
            width = np.pi if dist <= reach else float(np.arcsin(reach / dist))
            gap = np.abs((azimuth - np.arctan2(to_box[1], to_box[0]) + np.pi) % (2.0 * np.pi) - np.pi)
            rays = np.flatnonzero(gap <= width)
            if not len(rays):
                continue
            cs, sn = np.cos(yaw), np.sin(yaw)
            R = np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])  # box frame -> world
            o = (origins[rays] - c) @ R  # into the box frame
            d = dirs[rays] @ R
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
                t1, t2 = (-h - o) * inv, (h - o) * inv
            t_near = np.nanmax(np.minimum(t1, t2), axis=1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (t_near <= t_far) & (t_near > 0) & (t_near < best[rays])
            if not hit.any():
                continue
            axis = np.nanargmax(np.minimum(t1, t2)[hit], axis=1)
            face = np.zeros((int(hit.sum()), 3))
            face[np.arange(len(face)), axis] = -np.sign(d[hit, axis])  # the face turned to the ray
            best[rays[hit]] = t_near[hit]
            normal[rays[hit]] = face @ R.T
        return best, normal
