"""Submaps from the tiny simulated store: sharp with true poses, blurred with wrong ones."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from geoalign.errors import GeoalignError
from geoalign.registration import RegistrationConfig, prepare, register
from geoalign.registration.submaps import (
    accumulate_spins,
    poses_at,
    submap_at_time,
    voxel_downsample,
)
from geoalign.sim.truth import SimTruth


def wall_thickness(points: np.ndarray, n: int = 3000, k: int = 20, seed: int = 0) -> np.ndarray:
    """√(smallest eigenvalue) of k-neighbourhoods whose normal is horizontal (walls, poles, cars)."""
    tree = cKDTree(points)
    rng = np.random.default_rng(seed)
    q = points[rng.choice(len(points), min(n, len(points)), replace=False)]
    _, nb = tree.query(q, k)
    X = points[nb] - points[nb].mean(axis=1, keepdims=True)
    lam, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", X, X) / k)
    walls = np.abs(vec[:, 2, 0]) < 0.3
    return np.sqrt(np.maximum(lam[walls, 0], 0.0))


@pytest.fixture(scope="module")
def truth(tiny_store):
    sim = SimTruth.of(tiny_store)
    return {run: sim.world_poses(run) for run in tiny_store.run_names}


def test_submap_with_true_poses_is_sharp_and_wrong_poses_blur_it(tiny_store, truth):
    run = tiny_store.run_names[0]
    t, T = truth[run]
    reader = tiny_store.spins(run)
    ts = reader.timestamps
    idx = np.flatnonzero((ts >= t[300]) & (ts <= t[300] + 1.0))
    poses = poses_at(ts[idx], t, T)
    Tvl = tiny_store.meta.T_vehicle_lidar
    sharp = accumulate_spins(reader, idx, poses, Tvl, voxel=0.1)
    noisy = poses.copy()
    noisy[:, :2, 3] += np.random.default_rng(1).normal(0.0, 0.5, (len(idx), 2))
    blurred = accumulate_spins(reader, idx, noisy, Tvl, voxel=0.1)
    assert len(idx) >= 10
    sharp_walls, blurred_walls = wall_thickness(sharp), wall_thickness(blurred)
    assert len(sharp_walls) > 200
    assert np.median(sharp_walls) < 0.025  # ten spins of a wall stay as thin as one (2 cm range noise)
    assert np.median(blurred_walls) > 3 * np.median(sharp_walls)


def test_submaps_of_two_runs_at_the_same_place_agree(tiny_store, truth):
    """GICP between the two runs' submaps gives identity with true poses, the offset with wrong ones."""
    (ra, (ta, Ta)), (rb, (tb, Tb)) = list(truth.items())[:2]
    d, j = cKDTree(Tb[:, :2, 3]).query(Ta[:, :2, 3])
    i = int(np.argmin(d))  # where run b passes closest to run a
    Tvl = tiny_store.meta.T_vehicle_lidar
    cfg = RegistrationConfig(source_voxel_m=0.25, target_voxel_m=0.25, max_correspondence_distance_m=1.0)

    def submap(run, t, T, tc):
        return submap_at_time(tiny_store.spins(run), t, T, Tvl, tc - 0.5, tc + 0.5, voxel=0.1)

    target = prepare(submap(ra, ta, Ta, ta[i]), cfg, "target")
    same = register(prepare(submap(rb, tb, Tb, tb[j[i]]), cfg), target, np.eye(4), cfg)
    Tb_off = Tb.copy()
    Tb_off[:, 0, 3] += 0.5
    off = register(prepare(submap(rb, tb, Tb_off, tb[j[i]]), cfg), target, np.eye(4), cfg)
    assert d[i] < 3.0
    assert same.accepted and off.accepted, (same.reason, off.reason)
    assert np.linalg.norm(same.T_target_source[:3, 3]) < 0.03
    np.testing.assert_allclose(off.T_target_source[:3, 3], [-0.5, 0.0, 0.0], atol=0.03)


def test_range_filter_and_frames(tiny_store, truth):
    run = tiny_store.run_names[0]
    t, T = truth[run]
    reader = tiny_store.spins(run)
    Tvl = tiny_store.meta.T_vehicle_lidar
    pose = poses_at(reader.timestamps[[50]], t, T)
    pts = accumulate_spins(reader, [50], pose, Tvl, voxel=None, min_range=5.0, max_range=30.0)
    T_local_lidar = pose[0] @ Tvl
    r = np.linalg.norm(pts - T_local_lidar[:3, 3], axis=1)
    raw = reader[50].xyz.astype(np.float64)
    rr = np.linalg.norm(raw, axis=1)
    assert len(pts) == int(np.sum((rr >= 5.0) & (rr <= 30.0))) > 1000
    assert r.min() >= 5.0 - 1e-6 and r.max() <= 30.0 + 1e-6
    # the lidar-to-local chain: the nearest raw point maps to the nearest local point
    expect = raw[(rr >= 5.0) & (rr <= 30.0)][0] @ T_local_lidar[:3, :3].T + T_local_lidar[:3, 3]
    np.testing.assert_allclose(pts[0], expect, atol=1e-9)
    thin = accumulate_spins(reader, [50], pose, Tvl, voxel=0.5, min_range=5.0, max_range=30.0)
    assert len(thin) < len(pts) / 2
    assert np.all(thin.min(axis=0) >= pts.min(axis=0) - 1e-6) and np.all(thin.max(axis=0) <= pts.max(axis=0) + 1e-6)


def test_submap_at_time_errors(tiny_store, truth):
    run = tiny_store.run_names[0]
    t, T = truth[run]
    reader = tiny_store.spins(run)
    Tvl = tiny_store.meta.T_vehicle_lidar
    with pytest.raises(GeoalignError, match="no spins in"):
        submap_at_time(reader, t, T, Tvl, t[-1] + 10.0, t[-1] + 11.0, voxel=0.5)
    with pytest.raises(GeoalignError, match="outside the poses' span"):
        poses_at([t[0] - 1.0], t, T)
    with pytest.raises(GeoalignError, match="one pose"):
        accumulate_spins(reader, [1, 2], T[:1], Tvl, voxel=None)


def test_poses_at_and_voxel_downsample():
    t = np.array([0.0, 1.0, 2.0])
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0.0, 1.0, 4.0]
    np.testing.assert_allclose(poses_at([0.5, 1.5, 2.0], t, T)[:, 0, 3], [0.5, 2.5, 4.0])
    pts = np.array([[0.01, 0.01, 0.0], [0.02, 0.03, 0.0], [5.01, 0.0, 0.0]]) + 1000.0
    out = voxel_downsample(pts, 1.0)
    assert len(out) == 2
    assert np.allclose(np.sort(out[:, 0]), [1000.015, 1005.01])
