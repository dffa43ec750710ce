"""The scene mesh: triangles with a semantic class, an object id and material properties.

Every surface the simulator ray casts (car LiDAR, airborne LiDAR, orthophoto camera) is one
``SceneMesh``. Coordinates are the simulator's ``world`` frame in metres, float64 here and
float32 inside the ray caster (the world is kept within a few km of its origin).
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class SurfaceClass(IntEnum):
    """Semantic class of a triangle; names are used in docs and figures."""

    GROUND = 0
    ROAD = 1
    LANE_PAINT = 2
    SIDEWALK = 3
    CURB = 4
    WALL = 5
    ROOF = 6
    TRUNK = 7
    CANOPY = 8
    POLE = 9
    CAR = 10
    OVERPASS = 11


@dataclass(frozen=True)
class SceneMesh:
    vertices: np.ndarray  # (V,3) float64, world frame
    triangles: np.ndarray  # (M,3) int32 indices into vertices
    tri_class: np.ndarray  # (M,) uint8 SurfaceClass
    tri_object: np.ndarray  # (M,) int32 object id (-1: static ground-level surfaces)
    tri_albedo: np.ndarray  # (M,3) uint8 RGB albedo seen from above
    tri_reflectivity: np.ndarray  # (M,) float32 LiDAR reflectivity in [0, 1]

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))

    def normals(self) -> np.ndarray:
        """Unit normals (M,3) by the right-hand rule on the vertex order."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def subset(self, keep: np.ndarray) -> SceneMesh:
        """The mesh restricted to triangles where ``keep`` is true (vertices are shared)."""
        return SceneMesh(
            self.vertices,
            self.triangles[keep],
            self.tri_class[keep],
            self.tri_object[keep],
            self.tri_albedo[keep],
            self.tri_reflectivity[keep],
        )

    def save_npz(self, path) -> None:
        """A compressed .npz with fixed zip timestamps, so equal meshes give equal bytes."""
        arrays = {f: getattr(self, f) for f in self.__dataclass_fields__}
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, arr in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(2026, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                zf.writestr(info, buf.getvalue())

    @staticmethod
    def load_npz(path) -> SceneMesh:
        with np.load(path) as z:
            return SceneMesh(**{k: z[k] for k in z.files})


class MeshBuilder:
    """Accumulates primitives; ``build()`` concatenates them into one SceneMesh."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        # (class, object, RGB albedo, reflectivity, triangle count); albedo length is not checked here
        self._attrs: list[tuple[int, int, tuple[int, ...], float, int]] = []
        self._n = 0

    def add(self, verts, tris, cls: SurfaceClass, obj: int, albedo, reflectivity: float) -> None:
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        self._verts.append(verts)
        self._tris.append(tris + self._n)
        self._attrs.append((int(cls), int(obj), tuple(int(a) for a in albedo), float(reflectivity), len(tris)))
        self._n += len(verts)

    def quad(self, corners, cls, obj, albedo, refl) -> None:
        """A planar quad from 4 corners in counter-clockwise order seen from its front."""
        self.add(corners, [[0, 1, 2], [0, 2, 3]], cls, obj, albedo, refl)

    def box(self, center_xy, size_xy, yaw, z0, z1, side_cls, top_cls, obj, albedo, refl, top_albedo=None):
        """An oriented box without bottom: 4 outward walls and a top."""
        corners = _rect_corners(center_xy, size_xy, yaw)
        self.prism(corners, z0, z1, side_cls, top_cls, obj, albedo, refl, top_albedo)

    def prism(self, polygon_xy, z0, z1, side_cls, top_cls, obj, albedo, refl, top_albedo=None):
        """A vertical prism over a convex counter-clockwise polygon: walls and a flat top."""
        p = np.asarray(polygon_xy, dtype=np.float64)
        k = len(p)
        bottom = np.column_stack([p, np.full(k, z0)])
        top = np.column_stack([p, np.full(k, z1)])
        verts = np.vstack([bottom, top])
        i = np.arange(k)
        j = (i + 1) % k
        walls = np.concatenate([np.stack([i, j, j + k], 1), np.stack([i, j + k, i + k], 1)])
        self.add(verts, walls, side_cls, obj, albedo, refl)
        fan = np.stack([np.zeros(k - 2, int), np.arange(1, k - 1), np.arange(2, k)], 1)
        self.add(top, fan, top_cls, obj, top_albedo if top_albedo is not None else albedo, refl)

    def cylinder(self, center_xy, radius, z0, z1, cls, obj, albedo, refl, sides: int = 8):
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        poly = np.column_stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)])
        self.prism(poly, z0, z1, cls, cls, obj, albedo, refl)

    def ellipsoid(self, center, radii, cls, obj, albedo, refl, n_lat: int = 6, n_lon: int = 10):
        """A closed UV ellipsoid with outward normals."""
        lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
        lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
        la, lo = np.meshgrid(lat, lon, indexing="ij")
        unit = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1).reshape(-1, 3)
        verts = np.asarray(center) + unit * np.asarray(radii)
        tris = []
        for r in range(n_lat):
            for c in range(n_lon):
                a, b = r * n_lon + c, r * n_lon + (c + 1) % n_lon
                tris += [[a, b, b + n_lon], [a, b + n_lon, a + n_lon]]
        self.add(verts, tris, cls, obj, albedo, refl)

    def strip(self, polyline_xy, width, z, cls, obj, albedo, refl):
        """A flat ribbon of ``width`` centred on a polyline, at height ``z``."""
        p = np.asarray(polyline_xy, dtype=np.float64)
        normal = _polyline_normals(p) * (width / 2)
        left, right = p + normal, p - normal
        n = len(p)
        verts = np.vstack([np.column_stack([right, np.full(n, z)]), np.column_stack([left, np.full(n, z)])])
        i = np.arange(n - 1)
        tris = np.concatenate([np.stack([i, i + 1, i + 1 + n], 1), np.stack([i, i + 1 + n, i + n], 1)])
        self.add(verts, tris, cls, obj, albedo, refl)

    def build(self) -> SceneMesh:
        tris = np.concatenate(self._tris).astype(np.int32)
        counts = [a[4] for a in self._attrs]
        return SceneMesh(
            vertices=np.concatenate(self._verts),
            triangles=tris,
            tri_class=np.repeat([a[0] for a in self._attrs], counts).astype(np.uint8),
            tri_object=np.repeat([a[1] for a in self._attrs], counts).astype(np.int32),
            tri_albedo=np.repeat(np.array([a[2] for a in self._attrs], dtype=np.uint8), counts, axis=0),
            tri_reflectivity=np.repeat([a[3] for a in self._attrs], counts).astype(np.float32),
        )


def _rect_corners(center_xy, size_xy, yaw) -> np.ndarray:
    hx, hy = size_xy[0] / 2, size_xy[1] / 2
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    c, s = np.cos(yaw), np.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center_xy)


def _polyline_normals(p: np.ndarray) -> np.ndarray:
    """Unit left normals at each vertex of a polyline (averaged at interior vertices)."""
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.column_stack([-d[:, 1], d[:, 0]])
