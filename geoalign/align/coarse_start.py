"""A start for the per-node registrations that does not need luck.

GICP against the DSM converges only from within about its correspondence distance (1.5 m), but
the self-consistent graph can sit 2 m and more off the map (a GNSS datum and the map's own
misregistration add up). So, before any GICP, a wide coarse search (registration/coarse.py:
±5 m, ±3°, by correlating height and height-step rasters) runs at every ``every``-th registration
node, from the self-consistent pose. A single search is good to a few decimetres and some decline
(a straight street has no peak), so each node's start is the median of the accepted searches
within ``radius_m`` of it (widened until ``min_votes`` are found): the offset to the map is a
property of the place, shared by every pass there, and varies slowly. The self-consistent poses
moved by that offset are what the registrations start from and what the map-consistent graph is
initialised with; their relative poses (what the submaps are built from) hardly change.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from geoalign.errors import GeoalignError
from geoalign.graph.stage import SelfConsistentGraph
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore
from geoalign.progress import NullProgress, Progress
from geoalign.registration.coarse import CoarseConfig, coarse_search
from geoalign.types import TrajectorySet


@dataclass(frozen=True)
class CoarseStartConfig:
    enabled: bool = True
    every: int = 2  # a coarse search at every n-th registration node (each costs ~0.2-0.4 s)
    range_m: float = 60.0  # submap range of the search: wide, so that cross streets give a peak
    # each node's start: the median of the accepted searches within this distance (any pass), the
    # radius doubled until min_votes are found (up to max_radius_m; none: the node starts unmoved).
    # Wide, so the start removes the bulk offset smoothly: GICP keeps part of where it starts, and
    # a local median's decimetre noise cost tiny 0.029 -> 0.036 m at 60 m (docs/notes/vehicle-to-map.md)
    radius_m: float = 200.0
    min_votes: int = 3
    max_radius_m: float = 500.0
    search: CoarseConfig = field(default_factory=CoarseConfig)

    def __post_init__(self) -> None:
        if self.every < 1 or self.min_votes < 1 or not 0 < self.radius_m <= self.max_radius_m or self.range_m <= 2:
            raise GeoalignError(
                "coarse start needs every >= 1, min_votes >= 1, 0 < radius_m <= max_radius_m and range_m > 2, got "
                f"{self.every}, {self.min_votes}, {self.radius_m}, {self.max_radius_m}, {self.range_m}"
            )


@dataclass(frozen=True)
class CoarseStart:
    """The self-consistent graph moved onto the map by the coarse searches."""

    sc: SelfConsistentGraph  # poses moved by ``offsets``; runs and loops as given
    offsets: list[np.ndarray]  # per run (K,3): dx, dy (m, map frame, at the node) and dyaw (rad)
    searched: int
    accepted: int

    def report(self) -> dict[str, float]:
        d = np.concatenate(self.offsets) if self.offsets else np.zeros((0, 3))
        shift = np.hypot(d[:, 0], d[:, 1])
        return {
            "coarse_searched": self.searched,
            "coarse_accepted": self.accepted,
            "coarse_offset_median_m": float(np.median(shift)) if len(shift) else 0.0,
            "coarse_offset_max_m": float(shift.max()) if len(shift) else 0.0,
            "coarse_offset_median_deg": float(np.degrees(np.median(np.abs(d[:, 2])))) if len(d) else 0.0,
        }


@dataclass(frozen=True)
class NodeSearch:
    """One coarse search, as the displacement it implies at its node."""

    xy: np.ndarray  # (2,) node position, local frame
    d: np.ndarray  # (2,) displacement of the node position, m
    dyaw: float  # rad
    accepted: bool


def unmoved(sc: SelfConsistentGraph) -> CoarseStart:
    return CoarseStart(sc, [np.zeros((len(T), 3)) for T in sc.T], 0, 0)


def coarse_start(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    nodes: list[tuple[int, int]],
    submap: Callable[[int, int, float], np.ndarray],
    cfg: CoarseStartConfig,
    progress: Progress | None = None,
) -> CoarseStart:
    """``sc`` moved onto the map. ``nodes``: the registration nodes (run index, node index), of
    which every ``cfg.every``-th is searched; ``submap(r, k, range_m)``: node k's submap in its
    vehicle frame (placed with ``sc``)."""
    if not cfg.enabled or not nodes:
        return unmoved(sc)
    dsm = store.read_dsm()
    picked = nodes[:: cfg.every]
    searches = []
    with (progress or NullProgress()).stage("coarse search against the DSM", len(picked)) as stage:
        for r, k in picked:
            searches.append(search_node(submap(r, k, cfg.range_m), sc.T[r][k], dsm, store.origin, cfg.search))
            stage.advance()
    offsets = vote_offsets(searches, sc.T, cfg)
    return CoarseStart(moved_graph(sc, offsets), offsets, len(searches), sum(s.accepted for s in searches))


def moved_graph(sc: SelfConsistentGraph, offsets: list[np.ndarray]) -> SelfConsistentGraph:
    """``sc`` with every run's poses moved by its per-node ``offsets`` (K,3) (``apply_offsets``)."""
    moved = [apply_offsets(T, d) for T, d in zip(sc.T, offsets)]
    p = sc.poses
    poses = TrajectorySet.of(
        [tr.run for tr in p], [tr.t for tr in p], moved, [tr.sigma for tr in p], [tr.spin for tr in p]
    )
    return dataclasses.replace(sc, poses=poses)


def search_node(
    points_vehicle: np.ndarray, T: np.ndarray, dsm: Raster, origin: np.ndarray, cfg: CoarseConfig
) -> NodeSearch:
    """The coarse search of one submap placed at pose ``T``, as a displacement at the node."""
    return search_at(points_vehicle @ T[:3, :3].T + T[:3, 3], T[:2, 3], dsm, origin, cfg)


def search_at(
    points_local: np.ndarray, xy: np.ndarray, dsm: Raster, origin: np.ndarray, cfg: CoarseConfig
) -> NodeSearch:
    """The coarse search of ``points_local`` (local frame), as the displacement it implies at ``xy``."""
    res = coarse_search(points_local, dsm, origin, cfg)
    p = np.array([xy[0], xy[1], 0.0])
    moved = res.T_correction[:3, :3] @ p + res.T_correction[:3, 3]
    return NodeSearch(p[:2], (moved - p)[:2], float(np.radians(res.dyaw_deg)), bool(res.accepted))


def vote_offsets(searches: list[NodeSearch], T: list[np.ndarray], cfg: CoarseStartConfig) -> list[np.ndarray]:
    """Per run (K,3) the median (dx, dy, dyaw) of the accepted searches near each node."""
    return [vote(searches, Tr[:, :2, 3], cfg) for Tr in T]


def vote(searches: list[NodeSearch], xy: np.ndarray, cfg: CoarseStartConfig) -> np.ndarray:
    """(M,3) the median (dx, dy, dyaw) of the accepted searches within ``cfg.radius_m`` of each of
    the points ``xy`` (M,2), the radius doubled where fewer than ``cfg.min_votes`` are found;
    zero where none are within ``cfg.max_radius_m``."""
    good = [s for s in searches if s.accepted]
    out = np.zeros((len(xy), 3))
    if not good:
        return out
    tree = cKDTree(np.array([s.xy for s in good]))
    votes = np.array([[*s.d, s.dyaw] for s in good])
    todo = np.arange(len(xy))
    radius = cfg.radius_m
    while len(todo) and radius <= cfg.max_radius_m:
        near = tree.query_ball_point(xy[todo], radius)
        enough = np.array([len(n) >= cfg.min_votes for n in near], dtype=bool)
        for i, n in zip(todo[enough], (n for n, e in zip(near, enough) if e)):
            out[i] = np.median(votes[n], axis=0)
        todo = todo[~enough]
        radius *= 2
    return out


def apply_offsets(T: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(K,4,4) poses, each rotated by its dyaw about its own position and moved by (dx, dy)."""
    out = T.copy()
    c, s = np.cos(offsets[:, 2]), np.sin(offsets[:, 2])
    R = np.zeros((len(T), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, 0, 3] += offsets[:, 0]
    out[:, 1, 3] += offsets[:, 1]
    return out


def tile_starts(
    dsm: Raster,
    origin: np.ndarray,
    vehicle_points: np.ndarray,
    centers: np.ndarray,
    cfg: CoarseStartConfig,
    progress: Progress | None = None,
) -> np.ndarray:
    """(n,4,4) map-to-vehicle starts, one per tile centre (``centers`` (n,2), local frame), each in
    its tile-centred frame: the inverse of the voted vehicle-to-map offset there (the DSM tile is
    moved onto the vehicle map). Searches use the vehicle points within ``cfg.range_m / 2`` of a
    centre (x and y), at every ``cfg.every``-th tile that holds enough of them."""
    n = len(centers)
    starts = np.tile(np.eye(4), (n, 1, 1))
    if not cfg.enabled or n == 0 or len(vehicle_points) == 0:
        return starts
    order = np.argsort(vehicle_points[:, 0], kind="stable")
    xs = vehicle_points[order, 0]
    half = cfg.range_m / 2
    picked = []
    for k in range(n):
        lo, hi = np.searchsorted(xs, [centers[k, 0] - half, centers[k, 0] + half])
        rows = order[lo:hi]
        rows = rows[np.abs(vehicle_points[rows, 1] - centers[k, 1]) <= half]
        if len(rows) >= cfg.search.min_points:
            picked.append((k, rows))
    picked = picked[:: cfg.every]
    searches = []
    with (progress or NullProgress()).stage("coarse search against the DSM", len(picked)) as stage:
        for k, rows in picked:
            searches.append(search_at(vehicle_points[rows], centers[k], dsm, origin, cfg.search))
            stage.advance()
    return inverse_offsets(vote(searches, centers, cfg))


def inverse_offsets(offsets: np.ndarray) -> np.ndarray:
    """(n,4,4): for each vehicle-to-map offset (dx, dy, dyaw) at a place, x' = R x + d in the
    frame centred there, its inverse x = Rᵀ x' - Rᵀ d (map to vehicle)."""
    out = np.tile(np.eye(4), (len(offsets), 1, 1))
    c, s = np.cos(offsets[:, 2]), np.sin(offsets[:, 2])
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, s, -s, c
    out[:, 0, 3] = -(c * offsets[:, 0] + s * offsets[:, 1])
    out[:, 1, 3] = -(-s * offsets[:, 0] + c * offsets[:, 1])
    return out
