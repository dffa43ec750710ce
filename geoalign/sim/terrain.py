"""Hills: a smooth random height field under the whole scene, and the draping of the flat-built
mesh onto it.

The city is built on the plane z = 0 (scene.py); ``drape`` then lifts it. Surfaces at ground
level (ground, roads, paint, kerbs, sidewalks: triangles of no object) follow the terrain vertex
by vertex, after long triangles are split so that no edge is longer than ``MAX_EDGE_M``. Objects
(buildings, trees, poles, cars, the overpass) move rigidly by the height at their centre, except
that their base vertices (z <= 0 as built) follow the terrain and sink a little into it, so no
wall stands on air on the downhill side.

The height is a sum of plane waves: analytic, so heights and slopes are exact everywhere (the
drives take their z, roll and pitch from it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.config import WorldConfig
from geoalign.sim.mesh import SceneMesh

MAX_EDGE_M = 8.0  # an 8 m chord of the hard variant's hills is off the terrain by ~2 mm (1 cm at most)
BASE_SINK_M = 0.3  # object bases sink this far below the terrain
_WAVES = 12


@dataclass(frozen=True)
class Terrain:
    """h(x, y) = sum_k a_k cos(k_k . (x, y) + phase_k), world frame, metres."""

    wavevectors: np.ndarray  # (K,2) rad/m
    amplitudes: np.ndarray  # (K,)
    phases: np.ndarray  # (K,)

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        return np.cos(xy @ self.wavevectors.T + self.phases) @ self.amplitudes

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """(N,2) dh/dx, dh/dy."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        s = -np.sin(xy @ self.wavevectors.T + self.phases) * self.amplitudes
        return s @ self.wavevectors


def make_terrain(cfg: WorldConfig, rng: np.random.Generator) -> Terrain | None:
    """The hills of ``cfg`` (None when ``hill_sigma_m`` is 0: the flat world, no draws)."""
    if cfg.hill_sigma_m <= 0:
        return None
    wavelength = cfg.hill_wavelength_m * rng.uniform(0.7, 1.4, _WAVES)
    direction = rng.uniform(0.0, 2.0 * np.pi, _WAVES)
    k = (2.0 * np.pi / wavelength)[:, None] * np.column_stack([np.cos(direction), np.sin(direction)])
    a = rng.uniform(0.5, 1.0, _WAVES)
    a *= cfg.hill_sigma_m / np.sqrt(0.5 * np.sum(a**2))  # std of a sum of random-phase cosines
    return Terrain(k, a, rng.uniform(0.0, 2.0 * np.pi, _WAVES))


def split_long_triangles(mesh: SceneMesh, keep_whole: np.ndarray, max_edge: float) -> SceneMesh:
    """Halve triangles at the middle of their longest edge until every edge is at most
    ``max_edge``; triangles where ``keep_whole`` is true stay as they are. New vertices are not
    shared with neighbours: the T-junctions that leaves are steps of millimetres in z, no gap in xy."""
    v = mesh.vertices.copy()
    tris = mesh.triangles.astype(np.int64)
    attrs = [mesh.tri_class, mesh.tri_object, mesh.tri_albedo, mesh.tri_reflectivity]
    whole = np.asarray(keep_whole, dtype=bool)
    while True:
        p = v[tris]
        edges = np.stack([np.linalg.norm(p[:, (i + 1) % 3] - p[:, i], axis=1) for i in range(3)], 1)
        longest = edges.argmax(1)
        split = ~whole & (edges.max(1) > max_edge)
        if not split.any():
            break
        idx = np.flatnonzero(split)
        e = longest[idx]
        a = tris[idx, e]
        b = tris[idx, (e + 1) % 3]
        c = tris[idx, (e + 2) % 3]
        mid = len(v) + np.arange(len(idx))
        v = np.vstack([v, (v[a] + v[b]) / 2])
        first, second = np.stack([a, mid, c], 1), np.stack([mid, b, c], 1)  # same winding as (a, b, c)
        tris = np.vstack([tris[~split], first, second])
        attrs = [np.concatenate([x[~split], x[idx], x[idx]]) for x in attrs]
        whole = np.concatenate([whole[~split], np.zeros(2 * len(idx), dtype=bool)])
    return SceneMesh(v, tris.astype(np.int32), *attrs)


def drape(mesh: SceneMesh, object_xy: np.ndarray, terrain: Terrain) -> SceneMesh:
    """``mesh`` (built on z = 0) lifted onto ``terrain``; ``object_xy`` (n_objects, 2) are the
    world-frame centres of the objects that ``mesh.tri_object`` indexes."""
    mesh = split_long_triangles(mesh, mesh.tri_object >= 0, MAX_EDGE_M)
    v = mesh.vertices.copy()
    vertex_object = np.full(len(v), -1, dtype=np.int64)
    vertex_object[mesh.triangles.ravel()] = np.repeat(mesh.tri_object, 3)  # vertices are never shared across objects
    ground = vertex_object < 0
    base = ~ground & (v[:, 2] <= 1e-9)
    rigid = ~ground & ~base
    v[ground, 2] += terrain.height(v[ground, :2])
    v[base, 2] += terrain.height(v[base, :2]) - BASE_SINK_M
    centre_height = terrain.height(object_xy) if len(object_xy) else np.zeros(0)
    v[rigid, 2] += centre_height[vertex_object[rigid]]
    return SceneMesh(v, mesh.triangles, mesh.tri_class, mesh.tri_object, mesh.tri_albedo, mesh.tri_reflectivity)
