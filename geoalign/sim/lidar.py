"""A Hesai Pandar40P-like spinning LiDAR, ray cast into the scene mesh.

Frames: the ``lidar`` frame has x forward, y left, z up; azimuth is counter-clockwise from +x
and elevation is positive upwards. One spin sweeps azimuth 0 -> 360 degrees in ``1 / rate_hz``
seconds; ``t_offset`` is each ray's firing time within that sweep.

All rays of a spin are cast from the single pose ``T_world_lidar`` given to ``scan``: the points
come out *motion-compensated to the spin timestamp*, as most drive logs deliver them, so a
consumer never has to de-skew. ``t_offset`` is still reported so a consumer can do its own
per-point timing if it wants to. ``scan_raw`` instead casts each azimuth step from its own pose
(the sensor sweeping while the car moves) and gives the points in the sensor frame of their
firing time, as a raw log does.

Moving traffic (``TrafficBoxes``) is intersected beside the mesh; a return from a traffic car has
``triangle`` -1.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from geoalign.config import LidarConfig
from geoalign.errors import GeoalignError
from geoalign.geometry import pose_from_xyz_rpy
from geoalign.sim.raycast import RayCaster
from geoalign.sim.traffic import CAR_REFLECTIVITY, TrafficBoxes


def _pandar40p_elevations() -> np.ndarray:
    """The 40 channel elevations, ring 0 the highest: coarse at the top and bottom, 1/3 deg
    spacing from +1.667 to -6 deg where a road scene has most of its structure."""
    top = [15.0, 11.0, 8.0, 5.0, 3.0, 2.0]
    fine = (5.0 - np.arange(24)) / 3.0  # +5/3 ... -18/3 = -6
    bottom = [-7.0, -8.0, -9.0, -10.0, -11.0, -12.0, -13.0, -14.0, -19.0, -25.0]
    elev = np.concatenate([top, fine, bottom])
    assert len(elev) == 40 and np.all(np.diff(elev) < 0)
    elev.setflags(write=False)
    return elev


PANDAR40P_ELEVATIONS_DEG: np.ndarray = _pandar40p_elevations()
N_CHANNELS: int = len(PANDAR40P_ELEVATIONS_DEG)

INTENSITY_NOISE_DN: float = 2.0  # additive Gaussian noise on the 0-255 intensity scale
INTENSITY_FALLOFF_RANGE_M: float = 150.0  # mild range falloff 1 / (1 + (r / R)^2)


@dataclass(frozen=True)
class SimSpin:
    """One simulated spin; every array has one row per return, in firing order."""

    xyz: np.ndarray  # (N,3) float32, lidar frame, motion-compensated to the spin timestamp
    intensity: np.ndarray  # (N,) uint8
    ring: np.ndarray  # (N,) uint8 channel index, 0 = highest elevation
    t_offset: np.ndarray  # (N,) float32 seconds since the start of the sweep
    triangle: np.ndarray  # (N,) int64 index of the mesh triangle hit, -1 a traffic car (tests, labels)

    def __len__(self) -> int:
        return int(len(self.xyz))


def lidar_mount(cfg: LidarConfig) -> np.ndarray:
    """The extrinsic ``T_vehicle_lidar`` (4,4) from the configured mount position and rotation."""
    rpy = np.deg2rad(np.asarray(cfg.mount_rpy_deg, dtype=np.float64))
    return pose_from_xyz_rpy(np.asarray(cfg.mount_xyz_m, dtype=np.float64), rpy)[0]


def _azimuth_steps(azimuth_resolution_deg: float) -> int:
    steps = 360.0 / azimuth_resolution_deg
    n = int(round(steps))
    # a resolution that does not divide 360 would leave a seam at azimuth 0
    if n < 1 or abs(steps - n) > 1e-6 * steps:
        raise GeoalignError(f"azimuth_resolution_deg={azimuth_resolution_deg} must divide 360")
    return n


@lru_cache(maxsize=16)
def _spin_pattern(azimuth_resolution_deg: float, rate_hz: float) -> tuple[np.ndarray, ...]:
    # keyed by the two fields that matter, so configs differing elsewhere share one pattern
    n_az = _azimuth_steps(azimuth_resolution_deg)
    if rate_hz <= 0:
        raise GeoalignError(f"rate_hz must be positive, got {rate_hz}")
    az_index = np.repeat(np.arange(n_az), N_CHANNELS)  # azimuth-major: all channels fire together
    ring = np.tile(np.arange(N_CHANNELS, dtype=np.uint8), n_az)
    azimuth = az_index * (2.0 * np.pi / n_az)
    elev = np.deg2rad(PANDAR40P_ELEVATIONS_DEG)[ring]
    cos_el = np.cos(elev)
    dirs = np.column_stack([cos_el * np.cos(azimuth), cos_el * np.sin(azimuth), np.sin(elev)])
    t_offset = (az_index / (n_az * rate_hz)).astype(np.float32)
    out = (dirs, ring, azimuth, t_offset)
    for a in out:
        a.setflags(write=False)  # shared through the cache: nobody may modify it in place
    return out


def spin_ray_directions(cfg: LidarConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray pattern of one spin in the lidar frame, in firing order (azimuth-major).

    Returns ``dirs`` (R,3) float64 unit vectors, ``ring`` (R,) uint8, ``azimuth`` (R,) radians in
    [0, 2 pi), ``t_offset`` (R,) float32 seconds within the sweep, with R = 40 * 360 / az_res.
    The arrays are cached and read-only.
    """
    dirs, ring, azimuth, t_offset = _spin_pattern(float(cfg.azimuth_resolution_deg), float(cfg.rate_hz))
    return dirs, ring, azimuth, t_offset


class LidarSimulator:
    """Simulates spins of a Pandar40P-like sensor against the caster's mesh."""

    def __init__(self, caster: RayCaster, cfg: LidarConfig) -> None:
        self.caster = caster
        self.cfg = cfg
        self._dirs, self._ring, self._azimuth, self._t_offset = spin_ray_directions(cfg)
        # Embree casts in float32 anyway; rotating float32 rays skips a conversion per spin
        self._dirs32 = self._dirs.astype(np.float32)
        mesh = caster.mesh
        # per-triangle material, computed once: normals() is a full pass over the mesh
        self._normals = mesh.normals().astype(np.float32)
        self._reflectivity = np.asarray(mesh.tri_reflectivity, dtype=np.float32)

    @property
    def rays_per_spin(self) -> int:
        return int(len(self._dirs))

    def scan(self, T_world_lidar: np.ndarray, rng: np.random.Generator, traffic: TrafficBoxes | None = None) -> SimSpin:
        """One spin from the pose ``T_world_lidar`` (4,4); points in the lidar frame.

        Deterministic for a given ``rng`` state: exactly two float32 normal draws (range noise, then
        intensity noise), sized by the hits and by the returns that pass the range gate.
        """
        T = np.asarray(T_world_lidar, dtype=np.float64)
        if T.shape != (4, 4):
            raise GeoalignError(f"T_world_lidar must be (4,4), got {T.shape}")
        dirs_world = self._dirs32 @ T[:3, :3].T.astype(np.float32)
        origins = np.broadcast_to(T[:3, 3].astype(np.float32), dirs_world.shape)
        return self._returns(origins, dirs_world, rng, traffic)

    def scan_raw(
        self, T_world_lidar_steps: np.ndarray, rng: np.random.Generator, traffic: TrafficBoxes | None = None
    ) -> SimSpin:
        """One spin whose azimuth step k fires from ``T_world_lidar_steps[k]`` (n_steps,4,4), the
        sensor's pose at that step's ``t_offset``; each point in the lidar frame of its firing time.
        The same draws as ``scan``."""
        T = np.asarray(T_world_lidar_steps, dtype=np.float64)
        n_steps = len(self._dirs) // N_CHANNELS
        if T.shape != (n_steps, 4, 4):
            raise GeoalignError(f"T_world_lidar_steps must be ({n_steps},4,4), got {T.shape}")
        step = np.arange(len(self._dirs)) // N_CHANNELS
        R = T[:, :3, :3].astype(np.float32)[step]
        dirs_world = np.einsum("nij,nj->ni", R, self._dirs32)
        origins = T[:, :3, 3].astype(np.float32)[step]
        return self._returns(origins, dirs_world, rng, traffic)

    def _returns(
        self, origins: np.ndarray, dirs_world: np.ndarray, rng: np.random.Generator, traffic: TrafficBoxes | None
    ) -> SimSpin:
        cfg = self.cfg
        # cast a little past max range so noise can carry a true return either way across the gate
        max_distance = cfg.max_range_m + 5.0 * cfg.range_noise_m
        hits = self.caster.cast(origins, dirs_world, max_distance=max_distance)
        distance, triangle, hit = hits.distance, hits.triangle, hits.hit
        car = np.zeros(len(distance), dtype=bool)
        if traffic is not None and len(traffic):
            d_car, n_car = traffic.intersect(origins.astype(np.float64), dirs_world.astype(np.float64))
            car = (d_car < distance) & (d_car <= max_distance)
            distance = np.where(car, d_car, distance)
            triangle = np.where(car, -1, triangle)
            hit = hit | car
        idx = np.flatnonzero(hit)
        # float32 from here on: the output is float32 and Embree's distances are float32 anyway
        r_true = distance[idx].astype(np.float32)
        # range noise along the ray; the sensor's range gate applies to the measured range
        r = r_true + np.float32(cfg.range_noise_m) * rng.standard_normal(len(idx), dtype=np.float32)
        keep = (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
        idx, r, r_true = idx[keep], r[keep], r_true[keep]
        tri = triangle[idx].astype(np.int64, copy=False)
        normals, reflectivity = self._normals[tri], self._reflectivity[tri]
        if car.any():
            on_car = car[idx]
            normals[on_car] = n_car[idx[on_car]].astype(np.float32)
            reflectivity[on_car] = np.float32(CAR_REFLECTIVITY)
        return SimSpin(
            xyz=self._dirs32[idx] * r[:, None],
            intensity=self._intensity(dirs_world[idx], normals, reflectivity, r_true, rng),
            ring=self._ring[idx],
            t_offset=self._t_offset[idx],
            triangle=tri,
        )

    def scan_many(self, T_world_lidar: np.ndarray, rng: np.random.Generator) -> list[SimSpin]:
        """One spin per pose of ``T_world_lidar`` (K,4,4), drawing from ``rng`` in order."""
        T = np.asarray(T_world_lidar, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise GeoalignError(f"T_world_lidar must be (K,4,4), got {T.shape}")
        return [self.scan(Tk, rng) for Tk in T]

    def _intensity(
        self,
        dirs_world: np.ndarray,
        normals: np.ndarray,
        reflectivity: np.ndarray,
        r: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        # |cos| because mesh normals follow vertex order, not which side the sensor is on;
        # the square root keeps grazing returns from vanishing (a soft Lambertian)
        cos_inc = np.abs(np.einsum("ij,ij->i", dirs_world, normals))
        scaled = r * np.float32(1.0 / INTENSITY_FALLOFF_RANGE_M)
        falloff = np.float32(1.0) / (np.float32(1.0) + scaled * scaled)
        value = reflectivity * np.float32(255.0) * np.sqrt(cos_inc) * falloff
        value += np.float32(INTENSITY_NOISE_DN) * rng.standard_normal(len(r), dtype=np.float32)
        return np.clip(np.rint(value), 0, 255).astype(np.uint8)
