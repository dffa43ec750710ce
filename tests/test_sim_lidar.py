"""The Pandar40P-like LiDAR simulator against tiny hand-built meshes with known geometry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geoalign.config import LidarConfig
from geoalign.geometry import invert, pose_from_xyz_rpy, transform_points
from geoalign.sim.lidar import (
    PANDAR40P_ELEVATIONS_DEG,
    LidarSimulator,
    lidar_mount,
    spin_ray_directions,
)
from geoalign.sim.mesh import MeshBuilder, SceneMesh, SurfaceClass
from geoalign.sim.raycast import RayCaster

GREY = (120, 120, 120)


def _ground(b: MeshBuilder, half: float = 400.0, cls: SurfaceClass = SurfaceClass.GROUND, refl: float = 0.3) -> None:
    b.quad([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]], cls, -1, GREY, refl)


def _sim(mesh: SceneMesh, **cfg_overrides) -> LidarSimulator:
    cfg = dataclasses.replace(LidarConfig(azimuth_resolution_deg=1.0), **cfg_overrides)
    return LidarSimulator(RayCaster(mesh), cfg)


def _plane_residual(mesh: SceneMesh, tri: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """Signed distance of each world point to the plane of the triangle it claims to hit."""
    n = mesh.normals()[tri]
    v0 = mesh.vertices[mesh.triangles[tri, 0]]
    return np.einsum("ij,ij->i", p_world - v0, n)


def _pose(xyz, rpy_deg) -> np.ndarray:
    return pose_from_xyz_rpy(np.asarray(xyz, float), np.deg2rad(np.asarray(rpy_deg, float)))[0]


# --- channel layout -------------------------------------------------------------------------------


def test_channel_elevations() -> None:
    e = PANDAR40P_ELEVATIONS_DEG
    assert len(e) == 40
    assert e[0] == pytest.approx(15.0) and e[-1] == pytest.approx(-25.0)
    assert np.all(np.diff(e) < 0)  # strictly decreasing: ring 0 is the highest
    # dense near the horizon: 1/3 deg spacing between +5/3 and -6 deg
    fine = e[(e <= 5 / 3 + 1e-9) & (e >= -6 - 1e-9)]
    assert len(fine) == 24 and np.allclose(np.diff(fine), -1 / 3)


@pytest.mark.parametrize("az_res", [0.2, 1.0])
def test_spin_pattern(az_res: float) -> None:
    cfg = LidarConfig(azimuth_resolution_deg=az_res)
    dirs, ring, azimuth, t_offset = spin_ray_directions(cfg)
    n = 40 * round(360 / az_res)
    assert dirs.shape == (n, 3) and ring.shape == azimuth.shape == t_offset.shape == (n,)
    assert ring.dtype == np.uint8 and t_offset.dtype == np.float32
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.bincount(ring).tolist() == [n // 40] * 40
    elev = np.rad2deg(np.arcsin(dirs[:, 2]))
    assert np.allclose(elev, PANDAR40P_ELEVATIONS_DEG[ring])
    # azimuth counter-clockwise from +x: +90 deg points along +y (left)
    assert np.allclose(np.arctan2(dirs[:, 1], dirs[:, 0]) % (2 * np.pi), azimuth % (2 * np.pi), atol=1e-9)
    left = np.isclose(azimuth, np.pi / 2) & (ring == 11)  # ring 11 is 0 deg elevation
    assert np.allclose(dirs[left], [[0.0, 1.0, 0.0]], atol=1e-12)
    # one sweep per 1/rate_hz starting at azimuth 0
    assert t_offset.min() == 0.0 and t_offset.max() < 1 / cfg.rate_hz
    assert np.allclose(t_offset, azimuth / (2 * np.pi) / cfg.rate_hz, atol=1e-6)
    assert np.all(np.diff(t_offset) >= 0)
    assert spin_ray_directions(cfg)[0] is dirs  # cached


def test_lidar_mount() -> None:
    cfg = LidarConfig(mount_xyz_m=(1.2, -0.1, 1.9), mount_rpy_deg=(0.4, -0.6, 90.0))
    T = lidar_mount(cfg)
    assert T.shape == (4, 4)
    assert np.allclose(T[:3, 3], [1.2, -0.1, 1.9])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    # yaw 90 deg: the lidar's x axis points to the vehicle's left (+y)
    assert np.allclose(T[:3, 0], [0.0, 1.0, 0.0], atol=0.02)


# --- geometry of returns --------------------------------------------------------------------------


def _wall_mesh() -> SceneMesh:
    b = MeshBuilder()
    # a 40 m wide, 1 m thick wall whose near face is the plane x = 19.5
    b.box((20.0, 0.0), (1.0, 40.0), 0.0, -5.0, 10.0, SurfaceClass.WALL, SurfaceClass.ROOF, 1, GREY, 0.5)
    return b.build()


def test_wall_returns_lie_on_the_wall() -> None:
    mesh = _wall_mesh()
    T_world_lidar = _pose([0.0, 0.0, 1.5], [0.0, 0.0, 0.0])
    sigma = 0.02
    spin = _sim(mesh, range_noise_m=sigma).scan(T_world_lidar, np.random.default_rng(1))
    on_wall = mesh.tri_class[spin.triangle] == SurfaceClass.WALL
    assert on_wall.sum() > 1000
    p = transform_points(T_world_lidar, spin.xyz[on_wall].astype(np.float64))
    res = _plane_residual(mesh, spin.triangle[on_wall], p)
    assert np.abs(res).max() < 4 * sigma
    # the noise is really there: along the ray, so slightly less than sigma across the plane
    assert 0.5 * sigma < res.std() < 1.1 * sigma
    # nearly all returns come from the near face x = 19.5
    assert np.mean(np.abs(p[:, 0] - 19.5) < 4 * sigma) > 0.95

    exact = _sim(mesh, range_noise_m=0.0).scan(T_world_lidar, np.random.default_rng(1))
    on_wall = mesh.tri_class[exact.triangle] == SurfaceClass.WALL
    p = transform_points(T_world_lidar, exact.xyz[on_wall].astype(np.float64))
    assert np.abs(_plane_residual(mesh, exact.triangle[on_wall], p)).max() < 1e-3


def test_ground_ring_ranges() -> None:
    b = MeshBuilder()
    _ground(b)
    h = 2.0
    sim = _sim(b.build(), range_noise_m=0.0)
    spin = sim.scan(_pose([5.0, -3.0, h], [0.0, 0.0, 30.0]), np.random.default_rng(0))
    r = np.linalg.norm(spin.xyz.astype(np.float64), axis=1)
    n_az = 360
    for ring, elev in enumerate(PANDAR40P_ELEVATIONS_DEG):
        got = r[spin.ring == ring]
        expected = h / np.sin(np.deg2rad(-elev)) if elev < 0 else np.inf
        if sim.cfg.min_range_m <= expected <= sim.cfg.max_range_m:
            assert len(got) == n_az, ring  # every azimuth of a downward ring hits the ground
            assert np.abs(got - expected).max() < 1e-3, ring
        else:  # upward, horizontal and the -1/3 deg ring (343 m) see nothing
            assert len(got) == 0, ring
    assert np.all((r >= sim.cfg.min_range_m) & (r <= sim.cfg.max_range_m))


def test_range_gate() -> None:
    b = MeshBuilder()
    _ground(b)
    sim = _sim(b.build(), range_noise_m=0.0, max_range_m=30.0, min_range_m=9.0)
    spin = sim.scan(_pose([0.0, 0.0, 2.0], [0.0, 0.0, 0.0]), np.random.default_rng(0))
    r = np.linalg.norm(spin.xyz.astype(np.float64), axis=1)
    assert len(r) > 0 and r.min() >= 9.0 and r.max() <= 30.0
    # kept: -4 deg (ring 23, 28.7 m) .. -12 deg (ring 35, 9.62 m); dropped: ring 22 at 31.3 m,
    # ring 36 at 8.89 m
    assert set(np.unique(spin.ring).tolist()) == set(range(23, 36))


def _clutter_mesh() -> SceneMesh:
    b = MeshBuilder()
    _ground(b, half=150.0)
    rng = np.random.default_rng(7)
    for k in range(40):
        c = rng.uniform(-60, 60, 2)
        if np.linalg.norm(c) < 8:
            continue
        b.box(
            c,
            rng.uniform(2, 10, 2),
            rng.uniform(0, np.pi),
            0.0,
            rng.uniform(3, 20),
            SurfaceClass.WALL,
            SurfaceClass.ROOF,
            k,
            GREY,
            0.5,
        )
    b.ellipsoid((12.0, 5.0, 5.0), (3.0, 3.0, 2.5), SurfaceClass.CANOPY, 99, GREY, 0.4)
    return b.build()


def test_mounted_pose_puts_returns_on_the_mesh() -> None:
    mesh = _clutter_mesh()
    T_world_vehicle = _pose([3.0, -4.0, 0.0], [2.0, -3.0, 117.0])
    cfg = LidarConfig(azimuth_resolution_deg=1.0, range_noise_m=0.0, mount_rpy_deg=(4.0, -6.0, 25.0))
    T_world_lidar = T_world_vehicle @ lidar_mount(cfg)
    spin = LidarSimulator(RayCaster(mesh), cfg).scan(T_world_lidar, np.random.default_rng(0))
    assert len(spin) > 5000
    assert len(np.unique(mesh.tri_object[spin.triangle])) > 10  # many objects, not just the ground
    p = transform_points(T_world_lidar, spin.xyz.astype(np.float64))
    assert np.abs(_plane_residual(mesh, spin.triangle, p)).max() < 2e-3
    # negative controls: the inverse transform or a missing mount rotation put points off the mesh
    wrong = transform_points(invert(T_world_lidar), spin.xyz.astype(np.float64))
    assert np.median(np.abs(_plane_residual(mesh, spin.triangle, wrong))) > 0.5
    no_mount_rot = T_world_lidar.copy()
    no_mount_rot[:3, :3] = T_world_vehicle[:3, :3]
    wrong = transform_points(no_mount_rot, spin.xyz.astype(np.float64))
    assert np.median(np.abs(_plane_residual(mesh, spin.triangle, wrong))) > 0.05


# --- intensity and determinism --------------------------------------------------------------------


def test_lane_paint_is_brighter_than_asphalt() -> None:
    b = MeshBuilder()
    _ground(b, cls=SurfaceClass.ROAD, refl=0.1)
    b.strip([[-60.0, -3.0], [60.0, -3.0]], 0.3, 0.005, SurfaceClass.LANE_PAINT, -1, (240, 240, 240), 0.8)
    mesh = b.build()
    sim = _sim(mesh, azimuth_resolution_deg=0.2)
    spin = sim.scan(_pose([0.0, 0.0, 1.9], [0, 0, 0]), np.random.default_rng(3))
    r = np.linalg.norm(spin.xyz.astype(np.float64), axis=1)
    cls = mesh.tri_class[spin.triangle]
    band = (r > 5.0) & (r < 15.0)
    paint = spin.intensity[band & (cls == SurfaceClass.LANE_PAINT)].astype(float)
    road = spin.intensity[band & (cls == SurfaceClass.ROAD)].astype(float)
    assert len(paint) > 20 and len(road) > 1000
    assert np.median(paint) > 3 * np.median(road)
    assert spin.intensity.dtype == np.uint8


def test_intensity_falls_with_incidence() -> None:
    mesh = _wall_mesh()
    spin = _sim(mesh, azimuth_resolution_deg=0.2).scan(_pose([0, 0, 1.5], [0, 0, 0]), np.random.default_rng(0))
    p = spin.xyz.astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    face_on = np.abs(p[:, 1]) < 3.0  # ~ normal incidence on the x = 19.5 face
    oblique = np.abs(p[:, 1]) > 15.0  # incidence ~ 40-45 deg, 25-28 m away
    i_on, i_ob = spin.intensity[face_on].astype(float), spin.intensity[oblique].astype(float)
    assert len(i_on) > 100 and len(i_ob) > 100
    assert np.median(i_on) > np.median(i_ob) + 5  # 255 * 0.5 * (1 - sqrt(cos 42 deg)) ~ 18 DN
    assert r.min() > 19.0


def test_deterministic_for_the_same_seed() -> None:
    sim = _sim(_clutter_mesh())
    T = _pose([1.0, 2.0, 1.9], [0.0, 0.0, 45.0])
    a = sim.scan(T, np.random.default_rng(42))
    b = sim.scan(T, np.random.default_rng(42))
    c = sim.scan(T, np.random.default_rng(43))
    for f in dataclasses.fields(a):
        assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name
    assert a.xyz.dtype == np.float32 and a.triangle.dtype == np.int64 and a.ring.dtype == np.uint8
    assert not np.array_equal(a.xyz, c.xyz)  # the seed matters: noise is drawn from rng


def test_scan_many() -> None:
    sim = _sim(_clutter_mesh())
    T = np.stack([_pose([x, 0.0, 1.9], [0, 0, 0]) for x in (0.0, 2.0, 4.0)])
    spins = sim.scan_many(T, np.random.default_rng(0))
    assert len(spins) == 3
    again = np.random.default_rng(0)
    for k, s in enumerate(spins):
        assert np.array_equal(s.xyz, sim.scan(T[k], again).xyz)
