"""Aerial products of the synthetic world: the airborne-LiDAR DSM (points and raster) and the
RGB orthophoto, rendered from the aerial-epoch scene and misregistered by their fields.
``NoReturn`` areas (dark roofs, water) give no airborne points and NaN DSM cells; with
``dsm_from_points`` the DSM raster is gridded from the (sparse) points the way an import grids them.

Every product is sampled on the *map* grid: the map position ``q`` shows the world point
``E^-1(q)``, so a field that moves the world by +d moves every feature in the product by +d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.config import AerialConfig
from geoalign.displacement import DisplacementField
from geoalign.ingest.aerial_points import rasterize_highest
from geoalign.ingest.aerial_rasters import Grid, fill_small_gaps
from geoalign.sim.mesh import SceneMesh
from geoalign.sim.mesh import SurfaceClass as C
from geoalign.sim.raycast import RayCaster

# ASPRS LAS classification codes for the airborne point cloud
LAS_CLASS = {
    C.GROUND: 2,
    C.ROAD: 2,
    C.LANE_PAINT: 2,
    C.SIDEWALK: 2,
    C.CURB: 2,
    C.CANOPY: 5,
    C.TRUNK: 5,
    C.ROOF: 6,
    C.WALL: 6,
    C.OVERPASS: 17,
    C.POLE: 1,
    C.CAR: 1,
}
_CHUNK = 1 << 20


@dataclass(frozen=True)
class MapGrid:
    """A north-up raster grid in local map coordinates (map CRS minus the dataset origin)."""

    xmin: float  # left edge
    ymax: float  # top edge
    resolution: float
    width: int
    height: int

    @staticmethod
    def covering(bounds: tuple[float, float, float, float], resolution: float) -> MapGrid:
        xmin, ymin, xmax, ymax = bounds
        x0 = np.floor(xmin / resolution) * resolution
        y1 = np.ceil(ymax / resolution) * resolution
        w = int(np.ceil((xmax - x0) / resolution))
        h = int(np.ceil((y1 - ymin) / resolution))
        return MapGrid(float(x0), float(y1), resolution, w, h)

    def pixel_centres(self, rows: slice | None = None) -> np.ndarray:
        r = np.arange(self.height)[rows if rows is not None else slice(None)]
        c = np.arange(self.width)
        cc, rr = np.meshgrid(c, r)
        x = self.xmin + (cc + 0.5) * self.resolution
        y = self.ymax - (rr + 0.5) * self.resolution
        return np.column_stack([x.ravel(), y.ravel()])


@dataclass(frozen=True)
class NoReturn:
    """Where airborne LiDAR gets no return: the roofs of some buildings and round patches (world
    frame; the aerial data shows them displaced like everything else)."""

    roof_objects: np.ndarray  # (K,) sorted object ids whose ROOF triangles return nothing
    centres: np.ndarray  # (P,2) patch centres
    radii: np.ndarray  # (P,)

    def mask(self, p_world: np.ndarray, tri: np.ndarray, mesh: SceneMesh) -> np.ndarray:
        """(N,) true where the return from world xy ``p_world`` (hit triangle ``tri``) is lost."""
        t = np.maximum(tri, 0)
        out = (tri >= 0) & (mesh.tri_class[t] == C.ROOF) & np.isin(mesh.tri_object[t], self.roof_objects)
        for c, r in zip(self.centres, self.radii):
            out |= np.hypot(p_world[:, 0] - c[0], p_world[:, 1] - c[1]) < r
        return out


def make_no_return(
    building_ids: np.ndarray, bounds: tuple[float, float, float, float], cfg: AerialConfig, rng: np.random.Generator
) -> NoReturn | None:
    """Dark roofs (``dark_roof_fraction`` of the buildings) and Poisson patches over ``bounds``;
    None (and no draws) without either."""
    if cfg.dark_roof_fraction <= 0 and cfg.no_return_patches_per_km2 <= 0:
        return None
    ids = np.asarray(building_ids, dtype=np.int64)
    roofs = np.sort(ids[rng.random(len(ids)) < cfg.dark_roof_fraction])
    xmin, ymin, xmax, ymax = bounds
    n = int(rng.poisson(cfg.no_return_patches_per_km2 * (xmax - xmin) * (ymax - ymin) / 1e6))
    centres = np.column_stack([rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)])
    return NoReturn(roofs, centres, rng.uniform(*cfg.no_return_patch_radius_m, n))


def _row_chunks(grid: MapGrid, samples_per_pixel: int = 1):
    rows = max(1, _CHUNK // max(1, grid.width * samples_per_pixel))
    for r0 in range(0, grid.height, rows):
        yield slice(r0, min(grid.height, r0 + rows))


def render_dsm(
    caster: RayCaster,
    field: DisplacementField,
    grid: MapGrid,
    sigma_z: float,
    rng: np.random.Generator,
    no_return: NoReturn | None = None,
) -> np.ndarray:
    """(H,W) float32 top-surface height at each pixel centre, as seen by airborne LiDAR."""
    out = np.full((grid.height, grid.width), np.nan, dtype=np.float32)
    for rows in _row_chunks(grid):
        q = grid.pixel_centres(rows)
        z, tri, p = _surface_from_above(caster, field, q)
        if no_return is not None:
            z = np.where(no_return.mask(p, tri, caster.mesh), np.nan, z)
        out[rows] = (z + rng.normal(0.0, sigma_z, len(z))).reshape(-1, grid.width)
    return out


def dsm_from_points(points: np.ndarray, grid: MapGrid) -> np.ndarray:
    """(H,W) float32 DSM gridded from airborne points (local map frame) as the import grids a
    point cloud: the highest return per cell, then its small-gap filling (``--fill-gaps``), so
    cells empty for want of density close and no-return areas stay NaN."""
    g = Grid(grid.xmin, grid.ymax, grid.width, grid.height, grid.resolution)
    return fill_small_gaps(rasterize_highest(points, g))[0]


def surface_from_above(caster: RayCaster, field: DisplacementField, q_map: np.ndarray):
    """Map-frame height (N,) and hit triangle (N,) of the first surface from above at map xy."""
    return _surface_from_above(caster, field, q_map)[:2]


def _surface_from_above(caster: RayCaster, field: DisplacementField, q_map: np.ndarray):
    p = field.invert(q_map)
    z, tri = caster.surface_height_from_above(p)
    return z + field.displacement(p)[:, 2], tri, p


def sample_dsm_points(
    caster: RayCaster,
    field: DisplacementField,
    grid: MapGrid,
    cfg: AerialConfig,
    rng: np.random.Generator,
    no_return: NoReturn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Airborne LiDAR points (N,3) in local map coordinates and their LAS classes (N,)."""
    area = grid.width * grid.height * grid.resolution**2
    n = int(rng.poisson(cfg.dsm_point_density_per_m2 * area))
    xy = np.column_stack(
        [
            grid.xmin + rng.uniform(0, grid.width * grid.resolution, n),
            grid.ymax - rng.uniform(0, grid.height * grid.resolution, n),
        ]
    )
    z = np.empty(n)
    cls = np.empty(n, dtype=np.uint8)
    lut = np.zeros(256, dtype=np.uint8)
    for k, v in LAS_CLASS.items():
        lut[int(k)] = v
    for i in range(0, n, _CHUNK):
        zi, tri, p = _surface_from_above(caster, field, xy[i : i + _CHUNK])
        if no_return is not None:
            zi = np.where(no_return.mask(p, tri, caster.mesh), np.nan, zi)
        z[i : i + _CHUNK] = zi
        cls[i : i + _CHUNK] = np.where(tri >= 0, lut[caster.mesh.tri_class[np.maximum(tri, 0)]], 0)
    keep = np.isfinite(z)
    z = z + rng.normal(0.0, cfg.dsm_sigma_z_m, n)
    return np.column_stack([xy, z])[keep], cls[keep]


def sun_direction(cfg: AerialConfig) -> np.ndarray:
    """Unit vector towards the sun; azimuth clockwise from north (+y), elevation above horizon."""
    az, el = np.deg2rad(cfg.sun_azimuth_deg), np.deg2rad(cfg.sun_elevation_deg)
    return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])


def render_rgb(
    caster: RayCaster,
    field: DisplacementField,
    grid: MapGrid,
    cfg: AerialConfig,
    rng: np.random.Generator,
    supersample: int = 2,
) -> np.ndarray:
    """(3,H,W) uint8 orthophoto: albedo x (ambient + sun shading), cast shadows, sensor noise."""
    sun = sun_direction(cfg)
    normals = caster.mesh.normals()
    out = np.zeros((3, grid.height, grid.width), dtype=np.uint8)
    k = supersample
    offsets = (np.stack(np.meshgrid(np.arange(k), np.arange(k)), -1).reshape(-1, 2) + 0.5) / k - 0.5
    for rows in _row_chunks(grid, k * k):
        q = grid.pixel_centres(rows)
        acc = np.zeros((len(q), 3))
        for off in offsets:
            qs = q + off * grid.resolution * np.array([1.0, -1.0])
            acc += _shade(caster, field, qs, normals, sun, cfg)
        rgb = acc / len(offsets) + rng.normal(0.0, cfg.rgb_noise_sigma, acc.shape)
        out[:, rows] = np.clip(np.round(rgb), 0, 255).astype(np.uint8).T.reshape(3, -1, grid.width)
    return out


def _shade(
    caster: RayCaster, field: DisplacementField, q: np.ndarray, normals: np.ndarray, sun: np.ndarray, cfg: AerialConfig
) -> np.ndarray:
    p = field.invert(q)
    z, tri = caster.surface_height_from_above(p)
    hit = tri >= 0
    n = normals[np.maximum(tri, 0)]
    n = np.where(n[:, 2:3] < 0, -n, n)  # seen from above: use the upward-facing side
    lambert = np.clip(n @ sun, 0.0, None) / sun[2]  # 1 on flat ground in full sun
    origin = np.column_stack([p, np.nan_to_num(z)]) + 0.05 * n
    lit = ~caster.cast(origin, np.tile(sun, (len(p), 1)), max_distance=500.0).hit
    light = 0.35 + 0.65 * lambert * np.where(lit, 1.0, cfg.shadow_darkening)
    albedo = caster.mesh.tri_albedo[np.maximum(tri, 0)].astype(np.float64)
    return np.where(hit[:, None], albedo * light[:, None], 0.0)
