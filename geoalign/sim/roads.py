"""The road network: a street grid plus one curved arterial, as a graph of polylines.

Built in the city's own frame, then rotated by ``grid_rotation_deg`` so the streets are not
aligned with the map raster (raster aliasing along streets would be unrealistically kind).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.config import WorldConfig
from geoalign.geometry import arc_length, rotz


@dataclass(frozen=True)
class RoadEdge:
    a: int  # node index at polyline[0]
    b: int  # node index at polyline[-1]
    polyline: np.ndarray  # (K,2) world frame, from node a to node b
    kind: str  # "street" or "arterial"
    width: float

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.polyline, axis=0), axis=1).sum())


@dataclass(frozen=True)
class RoadNetwork:
    nodes: np.ndarray  # (N,2) world frame
    edges: tuple[RoadEdge, ...]
    rotation_rad: float  # city frame -> world frame

    def incident(self, node: int) -> list[tuple[int, int]]:
        """(edge index, other node) for every edge at ``node``."""
        out = []
        for i, e in enumerate(self.edges):
            if e.a == node:
                out.append((i, e.b))
            elif e.b == node:
                out.append((i, e.a))
        return out

    def oriented_polyline(self, edge: int, start_node: int) -> np.ndarray:
        e = self.edges[edge]
        return e.polyline if e.a == start_node else e.polyline[::-1]

    def bounds(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        pts = np.vstack([e.polyline for e in self.edges])
        lo, hi = pts.min(0) - margin, pts.max(0) + margin
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def to_world(self, xy_city: np.ndarray) -> np.ndarray:
        return np.asarray(xy_city) @ rotz(self.rotation_rad).T


def grid_node_city_xy(cfg: WorldConfig, i: int, j: int) -> np.ndarray:
    """City-frame position of grid intersection (i, j); the grid is centred on the origin."""
    cx = cfg.blocks_x * cfg.block_size_m / 2
    cy = cfg.blocks_y * cfg.block_size_m / 2
    return np.array([i * cfg.block_size_m - cx, j * cfg.block_size_m - cy])


def arterial_city_polyline(cfg: WorldConfig, step_m: float = 2.0) -> np.ndarray:
    """A cubic Bezier bowing south of the grid from its south-west to its south-east corner."""
    p0 = grid_node_city_xy(cfg, 0, 0)
    p3 = grid_node_city_xy(cfg, cfg.blocks_x, 0)
    span = p3[0] - p0[0]
    p1 = p0 + np.array([-0.15 * span, -1.33 * cfg.arterial_bulge_m])
    p2 = p3 + np.array([0.15 * span, -1.33 * cfg.arterial_bulge_m])
    u = np.linspace(0, 1, 2000)[:, None]
    curve = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3
    return resample_polyline(curve, step_m)


def resample_polyline(p: np.ndarray, step_m: float) -> np.ndarray:
    """Points at (nearly) equal arc-length spacing, keeping both end points."""
    s = arc_length(p)
    n = max(2, int(np.ceil(s[-1] / step_m)) + 1)
    q = np.linspace(0, s[-1], n)
    return np.column_stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])])


def build_road_network(cfg: WorldConfig) -> RoadNetwork:
    """The grid's nodes and straight street edges, plus the arterial between two grid corners."""
    rot = np.deg2rad(cfg.grid_rotation_deg)
    R = rotz(rot)
    nx, ny = cfg.blocks_x + 1, cfg.blocks_y + 1
    node_id = {(i, j): i * ny + j for i in range(nx) for j in range(ny)}
    nodes_city = np.array([grid_node_city_xy(cfg, i, j) for i in range(nx) for j in range(ny)])
    edges: list[RoadEdge] = []

    def street(n0: int, n1: int) -> None:
        line = resample_polyline(np.vstack([nodes_city[n0], nodes_city[n1]]), 5.0)
        edges.append(RoadEdge(n0, n1, line @ R.T, "street", cfg.street_width_m))

    for i in range(nx):
        for j in range(ny):
            if i + 1 < nx:
                street(node_id[i, j], node_id[i + 1, j])
            if j + 1 < ny:
                street(node_id[i, j], node_id[i, j + 1])
    if cfg.arterial:
        line = arterial_city_polyline(cfg)
        edges.append(RoadEdge(node_id[0, 0], node_id[nx - 1, 0], line @ R.T, "arterial", cfg.arterial_width_m))
    return RoadNetwork(nodes_city @ R.T, tuple(edges), rot)
