"""The synthetic world against its own truth: determinism, LiDAR on the mesh, DSM on roofs,
the misregistration field moving landmarks, GNSS outages, the split."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from scipy.ndimage import shift as ndi_shift
from scipy.optimize import minimize

from geoalign.config import load_sim_preset
from geoalign.displacement import DisplacementField
from geoalign.geometry import invert
from geoalign.io.store import DatasetStore
from geoalign.sim.aerial import MapGrid, render_dsm, render_rgb
from geoalign.sim.lidar import lidar_mount
from geoalign.sim.mesh import SurfaceClass
from geoalign.sim.raycast import RayCaster
from geoalign.sim.truth import SimTruth
from geoalign.sim.world import simulate


def _digests(root) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _micro(seed: int = 3):
    cfg = load_sim_preset("tiny", seed=seed)
    return dataclasses.replace(
        cfg,
        drives=dataclasses.replace(cfg.drives, runs=1, run_length_m=120.0),
        lidar=dataclasses.replace(cfg.lidar, azimuth_resolution_deg=2.0),
    )


def test_same_seed_gives_an_identical_store_and_another_seed_does_not(tmp_path):
    simulate(_micro(3), tmp_path / "a")
    simulate(_micro(3), tmp_path / "b")
    simulate(_micro(4), tmp_path / "c")
    a, b, c = _digests(tmp_path / "a"), _digests(tmp_path / "b"), _digests(tmp_path / "c")
    assert len(a) >= 14 and a == b  # every file: yaml, aerial x3, run x4, truth x6
    assert a["aerial/dsm.tif"] != c["aerial/dsm.tif"]


def test_store_has_every_product(tiny_store: DatasetStore):
    assert len(tiny_store.run_names) == 2
    dsm, rgb = tiny_store.read_dsm(), tiny_store.read_rgb()
    assert dsm.resolution == (0.5, 0.5) and rgb.resolution == (0.6, 0.6)
    assert np.isfinite(dsm.data).all()
    pts = tiny_store.read_dsm_points_local()
    area = (dsm.bounds()[2] - dsm.bounds()[0]) * (dsm.bounds()[3] - dsm.bounds()[1])
    assert 2.0 < len(pts) / area < 8.0  # airborne density, points per m2
    for run in tiny_store.run_names:
        spins = tiny_store.spins(run)
        assert len(spins) > 300 and len(spins[len(spins) // 2]) > 5000


def test_lidar_returns_off_walls_lie_on_the_scene_mesh(tiny_store: DatasetStore):
    """Every wall return, put in the world with the true pose, lies on its wall's plane."""
    truth = SimTruth.of(tiny_store)
    mesh = truth.scene("drive")
    caster, normals = RayCaster(mesh), mesh.normals()
    T_vl = tiny_store.meta.T_vehicle_lidar
    t_pose, T_wv = truth.world_poses(tiny_store.run_names[0])
    spins = tiny_store.spins(tiny_store.run_names[0])
    residuals = []
    for k in range(0, len(spins), 60):
        spin = spins[k]
        T_wl = T_wv[int(np.argmin(np.abs(t_pose - spin.t)))] @ T_vl
        p_world = spin.xyz.astype(float) @ T_wl[:3, :3].T + T_wl[:3, 3]
        ray = p_world - T_wl[:3, 3]
        hits = caster.cast(np.tile(T_wl[:3, 3], (len(ray), 1)), ray / np.linalg.norm(ray, axis=1, keepdims=True))
        tri = hits.triangle[hits.hit]
        wall = mesh.tri_class[tri] == SurfaceClass.WALL
        v0 = mesh.vertices[mesh.triangles[tri[wall], 0]]
        residuals.append(np.einsum("ij,ij->i", p_world[hits.hit][wall] - v0, normals[tri[wall]]))
    res = np.concatenate(residuals)
    sigma = tiny_store.meta.lidar.range_noise_m
    assert len(res) > 2000
    assert abs(np.median(res)) < 0.003
    mad_sigma = 1.4826 * np.median(np.abs(res - np.median(res)))
    assert 0.3 * sigma < mad_sigma < 1.1 * sigma  # noise present, never more than the range noise
    assert np.mean(np.abs(res) < 4 * sigma + 0.005) > 0.995


def _in_footprint(o, i: int, xy: np.ndarray, margin: float) -> np.ndarray:
    """Points (N,2) within ``margin`` of building i's (rotated) footprint."""
    c, s_ = np.cos(o["yaw"][i]), np.sin(o["yaw"][i])
    d = xy - np.array([o["x"][i], o["y"][i]])
    u, v = d[:, 0] * c + d[:, 1] * s_, -d[:, 0] * s_ + d[:, 1] * c
    return (np.abs(u) < o["length"][i] / 2 + margin) & (np.abs(v) < o["width"][i] / 2 + margin)


def _isolated_buildings(truth: SimTruth, min_height: float) -> np.ndarray:
    """Aerial-epoch buildings taller than ``min_height`` with no other building within 1.5 m."""
    o = truth.objects
    aerial_b = np.flatnonzero((o["kind_name"] == "building") & o["in_aerial"])
    keep = []
    for i in aerial_b[o["height"][aerial_b] > min_height]:
        others = [j for j in aerial_b if j != i]
        corners = []
        for j in others:  # corners and edge midpoints of every other footprint
            c, s_ = np.cos(o["yaw"][j]), np.sin(o["yaw"][j])
            for fu in (-0.5, 0.0, 0.5):
                for fv in (-0.5, 0.0, 0.5):
                    u, v = fu * o["length"][j], fv * o["width"][j]
                    corners.append([o["x"][j] + u * c - v * s_, o["y"][j] + u * s_ + v * c])
        if not np.any(_in_footprint(o, i, np.array(corners), 1.5)):
            keep.append(i)
    return np.array(keep, dtype=int)


def test_dsm_over_a_roof_equals_the_roof_height(tiny_store: DatasetStore):
    truth = SimTruth.of(tiny_store)
    o = truth.objects
    dsm = tiny_store.read_dsm()
    origin = tiny_store.meta.origin
    b = np.flatnonzero((o["kind_name"] == "building") & o["in_aerial"])
    centres = np.column_stack([o["x"][b], o["y"][b]])
    where = truth.field_dsm.apply(np.column_stack([centres, np.zeros(len(b))]))  # map position, with dz
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 5)), -1).reshape(-1, 2)
    measured = np.array(
        [np.median(dsm.sample(origin[0] + w[0] + grid[:, 0], origin[1] + w[1] + grid[:, 1])) for w in where]
    )
    expected = o["height"][b] + where[:, 2] + origin[2]
    assert len(b) >= 10
    np.testing.assert_allclose(measured, expected, atol=0.08)
    # and the misregistration matters: without it the same pixels miss by the vertical offset
    assert np.abs(measured - (o["height"][b] + origin[2])).mean() > 0.05


def _subpixel_shift(product: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(drow, dcol) that moves ``reference`` onto ``product`` (least squares, cubic resampling)."""
    p, r = gaussian_filter(product, 1.0), gaussian_filter(reference, 1.0)
    m = 6  # ignore the border, where the shifted reference has no data

    def cost(s: np.ndarray) -> float:
        return float(((ndi_shift(r, s, order=3, mode="nearest") - p)[m:-m, m:-m] ** 2).mean())

    return minimize(cost, np.zeros(2), method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-9}).x


@pytest.mark.parametrize("product", ["dsm", "rgb"])
def test_misregistration_field_moves_roofs_by_the_stored_amount(tiny_store: DatasetStore, product: str):
    """Around each isolated building, the stored product is the true world (rendered here with no
    misregistration on the same pixel grid) moved by the stored field at that place."""
    truth = SimTruth.of(tiny_store)
    o, origin = truth.objects, tiny_store.meta.origin
    caster = RayCaster(truth.scene("aerial"))
    raster = tiny_store.read_dsm() if product == "dsm" else tiny_store.read_rgb()
    field = truth.field_dsm if product == "dsm" else truth.field_rgb
    zero = DisplacementField(field.x0, field.y0, field.spacing, np.zeros_like(field.d))
    aerial_cfg = load_sim_preset("tiny").aerial
    res = raster.resolution[0]
    measured, stored = [], []
    for i in _isolated_buildings(truth, min_height=6.0):
        centre = np.array([o["x"][i], o["y"][i]])
        half = np.hypot(o["length"][i], o["width"][i]) / 2 + 4.0
        r0, c0 = (int(v) for v in raster.xy_to_rowcol(origin[0] + centre[0] - half, origin[1] + centre[1] + half))
        n = int(2 * half / res)
        patch = raster.data[:, r0 : r0 + n, c0 : c0 + n].astype(float).mean(axis=0)
        x_left, y_top = (v - o_ for v, o_ in zip(raster.rowcol_to_xy(r0 - 0.5, c0 - 0.5), origin[:2]))
        grid = MapGrid(float(x_left), float(y_top), res, n, n)
        rng = np.random.default_rng(0)
        if product == "dsm":
            reference = render_dsm(caster, zero, grid, 0.0, rng) + origin[2]
            patch = patch - field.displacement(centre[None])[0, 2]
        else:
            reference = render_rgb(caster, zero, grid, dataclasses.replace(aerial_cfg, rgb_noise_sigma=0.0), rng)
            reference = reference.astype(float).mean(axis=0)
        drow, dcol = _subpixel_shift(patch, reference)
        measured.append([dcol * res, -drow * res])  # rows grow southwards
        stored.append(field.displacement(centre[None])[0, :2])
    measured, stored = np.array(measured), np.array(stored)
    assert len(measured) >= 3
    assert np.abs(stored).max() > 0.3  # the field is not trivially small here
    np.testing.assert_allclose(measured, stored, atol=0.05)


def test_rgb_has_its_own_field_against_the_dsm(tiny_store: DatasetStore):
    truth = SimTruth.of(tiny_store)
    xy = tiny_store.read_gnss(tiny_store.run_names[0]).xyz_local[::20, :2]
    extra = truth.field_rgb.displacement(xy) - truth.field_dsm.displacement(xy)
    assert 0.1 < np.sqrt((extra[:, :2] ** 2).sum(1).mean()) < 1.5


def test_transform_poses_moves_vehicle_by_the_field(tiny_store: DatasetStore):
    truth = SimTruth.of(tiny_store)
    run = tiny_store.run_names[0]
    _, T_w = truth.world_poses(run)
    _, T_m = truth.map_poses(run)
    d = truth.field_dsm.displacement(T_w[:, :2, 3])
    np.testing.assert_allclose(T_m[:, :3, 3] - T_w[:, :3, 3], d, atol=1e-9)
    dyaw = np.arctan2(T_m[:, 1, 0], T_m[:, 0, 0]) - np.arctan2(T_w[:, 1, 0], T_w[:, 0, 0])
    assert 0 < np.abs(dyaw).max() < np.deg2rad(0.5)  # a small, non-zero rotation


def test_gnss_has_an_outage_under_the_overpass_and_a_bias(tiny_store: DatasetStore):
    truth = SimTruth.of(tiny_store)
    o = truth.objects
    k = int(np.flatnonzero(o["kind_name"] == "overpass")[0])
    centre, yaw = np.array([o["x"][k], o["y"][k]]), o["yaw"][k]
    R = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    under_seen = 0
    for run in tiny_store.run_names:
        g = tiny_store.read_gnss(run)
        t, T = truth.world_poses(run)
        local = (T[:, :2, 3] - centre) @ R.T
        under = (np.abs(local[:, 0]) < o["length"][k] / 2) & (np.abs(local[:, 1]) < o["width"][k] / 2)
        fixed = np.isin(np.round(t, 3), np.round(g.t, 3))
        assert not np.any(fixed & under), "a GNSS fix under the overpass deck"
        under_seen += under.sum()
        err = g.xyz_local[:, :2] - np.column_stack([np.interp(g.t, t, T[:, i, 3]) for i in range(2)])
        reported = np.hypot(g.sigma[:, 0], g.sigma[:, 1])
        assert np.sqrt((err**2).sum(1).mean()) > 2 * np.median(reported)  # the receiver is optimistic
    assert under_seen > 0


def test_eval_region_is_one_contiguous_tenth(tiny_store: DatasetStore):
    xy = np.vstack([tiny_store.read_truth_poses(r)[1][:, :2, 3] for r in tiny_store.run_names])
    share = tiny_store.in_eval_region(xy).mean()
    assert 0.05 < share < 0.2
    assert len(tiny_store.meta.split.eval_region) == 4


def test_moved_cars_and_changed_buildings_differ_between_epochs(tiny_store: DatasetStore):
    o = SimTruth.of(tiny_store).objects
    cars = o["kind_name"] == "car"
    buildings = o["kind_name"] == "building"
    assert np.sum(cars & (o["in_drive"] != o["in_aerial"])) >= 5
    assert np.sum(buildings & (o["in_drive"] != o["in_aerial"])) >= 1
    drive, aerial = SimTruth.of(tiny_store).scene("drive"), SimTruth.of(tiny_store).scene("aerial")
    assert drive.n_triangles != aerial.n_triangles


def test_lidar_extrinsic_in_the_store_is_the_simulated_mount(tiny_store: DatasetStore):
    cfg = load_sim_preset("tiny")
    np.testing.assert_allclose(tiny_store.meta.T_vehicle_lidar, lidar_mount(cfg.lidar), atol=1e-12)
    assert not np.allclose(invert(tiny_store.meta.T_vehicle_lidar)[:3, :3], np.eye(3))
