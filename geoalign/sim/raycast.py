"""Ray casting into a SceneMesh with Embree (through embreex).

Chosen over Open3D's RaycastingScene: both are Embree underneath; embreex is pip-only, while
Open3D needs the system library libusb-1.0-0 and weighs ~400 MB (see docs/simulator.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from geoalign.sim.mesh import SceneMesh


@dataclass(frozen=True)
class RayHits:
    distance: np.ndarray  # (N,) float64, inf where the ray hit nothing
    triangle: np.ndarray  # (N,) int64 triangle index into the mesh, -1 for no hit

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


class RayCaster:
    """First-hit ray casting against one mesh. Build once, cast many batches."""

    def __init__(self, mesh: SceneMesh) -> None:
        self.mesh = mesh
        self.scene = rtcore_scene.EmbreeScene()  # the Embree scene (the bench times it bare)
        TriangleMesh(self.scene, mesh.vertices.astype(np.float32), mesh.triangles.astype(np.int32))

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_distance: float = np.inf) -> RayHits:
        """Cast rays from ``origins`` (N,3) along unit ``directions`` (N,3)."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if len(o) == 0:
            return RayHits(np.zeros(0), np.zeros(0, dtype=np.int64))
        out = self.scene.run(o, d, output=1)
        tri = out["primID"].astype(np.int64)
        dist = out["tfar"].astype(np.float64)
        miss = (out["geomID"] < 0) | (tri < 0) | ~(dist <= max_distance)
        tri[miss] = -1
        dist[miss] = np.inf
        return RayHits(dist, tri)

    def cast_down(self, xy: np.ndarray, z_top: float = 1000.0) -> RayHits:
        """Vertical rays from high above at positions ``xy`` (N,2): the first surface from above."""
        origins = np.column_stack([xy, np.full(len(xy), z_top)])
        directions = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
        return self.cast(origins, directions)

    def surface_height_from_above(self, xy: np.ndarray, z_top: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
        """Height of the first surface seen from above and its triangle index (-1: none)."""
        hits = self.cast_down(xy, z_top)
        return np.where(hits.hit, z_top - hits.distance, np.nan), hits.triangle
