"""Coarse x, y, yaw search (registration/coarse.py): known offsets of 0-5 m and ±3° recovered on
the tiny world's submaps, and honest declines (corridor, all-NaN DSM, empty source)."""

from __future__ import annotations

import numpy as np
import pytest
from affine import Affine

from geoalign.align.vehicle_to_map import VehicleToMapConfig, node_submap
from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster
from geoalign.registration import RegistrationConfig, prepare, register
from geoalign.registration.coarse import CoarseConfig, coarse_search, correction_matrix
from geoalign.registration.dsm_target import build_dsm_target

CFG = CoarseConfig()
NODES = 8  # nodes per run spread over the drive


def _residual(T_applied: np.ndarray, T_found: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """How far ``T_found @ T_applied`` is from identity at ``centre``: metres and degrees."""
    E = T_found @ T_applied
    moved = E[:2, :2] @ centre[:2] + E[:2, 3] - centre[:2]
    return float(np.hypot(*moved)), float(abs(np.degrees(np.arctan2(E[1, 0], E[0, 0]))))


@pytest.fixture(scope="module")
def aligned_submaps(tiny_store):
    """60 m node submaps at the true poses, then moved onto the (misregistered) DSM by GICP: the
    reference each known offset is applied to. Only accepted, well-constrained references."""
    store = tiny_store
    reg = RegistrationConfig(max_jump_m=3.0)
    v2m = VehicleToMapConfig()
    dsm, origin = store.read_dsm(), store.origin
    out = []
    for run in store.run_names:
        t, T = store.read_truth_poses(run)
        xy = T[:, :2, 3]
        lo, hi = xy.min(0) - 80, xy.max(0) + 80
        target = build_dsm_target(dsm, origin, (lo[0], lo[1], hi[0], hi[1]), reg)
        for k in np.linspace(0, len(t) - 20, NODES).astype(int):
            pts = node_submap(store, run, t, T, int(k), v2m, 60.0)
            pts = pts @ T[k][:3, :3].T + T[k][:3, 3]
            ref = register(prepare(pts, reg), target, np.eye(4), reg)
            if ref.accepted and not ref.degenerate:
                out.append(pts @ ref.T_target_source[:3, :3].T + ref.T_target_source[:3, 3])
    return dsm, origin, out


def test_known_offsets_are_recovered_on_the_tiny_world(aligned_submaps):
    dsm, origin, submaps = aligned_submaps
    assert len(submaps) >= 8
    rng = np.random.default_rng(3)
    results = []
    for pts in submaps:
        centre = np.r_[pts[:, :2].mean(0), 0.0]
        for offset_m in (0.0, 2.5, 5.0):
            direction = rng.uniform(0, 2 * np.pi)
            yaw = rng.uniform(-3.0, 3.0)
            P = correction_matrix(offset_m * np.cos(direction), offset_m * np.sin(direction), np.radians(yaw), centre)
            res = coarse_search(pts @ P[:3, :3].T + P[:3, 3], dsm, origin, CFG)
            err_m, err_deg = _residual(P, res.T_correction, centre)
            results.append((res.accepted, err_m, err_deg, res.reason))
    accepted = [r for r in results if r[0]]
    assert len(accepted) >= 0.6 * len(results), [r[3] for r in results if not r[0]]
    # about a cell: 0.59 m / 0.40° worst when written; the references are rigid fits to a map
    # whose misregistration is not rigid, so part of this is the reference's
    assert max(r[1] for r in accepted) < 0.75
    assert max(r[2] for r in accepted) < 0.6
    assert np.median([r[1] for r in accepted]) < 0.5
    # and no wrong basin is accepted: every accepted result is inside GICP's 1.5 m reach
    assert all(r[1] < 1.5 for r in accepted)


def test_the_correction_rotates_about_the_source_centroid(aligned_submaps):
    dsm, origin, submaps = aligned_submaps
    pts = submaps[0]
    P = correction_matrix(1.0, -2.0, np.radians(2.0), np.r_[pts[:, :2].mean(0), 0.0])
    moved = pts @ P[:3, :3].T + P[:3, 3]
    res = coarse_search(moved, dsm, origin, CFG)
    assert res.accepted, res.reason
    assert np.allclose(res.centre[:2], moved[:, :2].mean(0))
    # the reported dx, dy move the centroid (rotation about it moves it not at all)
    fixed = moved @ res.T_correction[:3, :3].T + res.T_correction[:3, 3]
    assert np.allclose(fixed[:, :2].mean(0) - moved[:, :2].mean(0), [res.dx_m, res.dy_m], atol=1e-6)
    assert abs(res.dx_m + 1.0) < 0.6 and abs(res.dy_m - 2.0) < 0.6 and abs(res.dyaw_deg + 2.0) < 0.6


def _street_world(cross: bool) -> tuple[Raster, np.ndarray]:
    """A 200 m DSM: a 16 m wide street along x between 12 m blocks; ``cross`` adds a cross street."""
    n, x0, y0 = 400, 1000.0, 2000.0
    c = (np.arange(n) + 0.5) * 0.5 - 100.0
    X, Y = np.meshgrid(c, -c)
    h = np.where(np.abs(Y) > 8, 12.0, 0.0)
    if cross:
        h = np.where(np.abs(X - 5) < 6, 0.0, h)
    raster = Raster(h.astype(np.float32)[None], Affine(0.5, 0, x0, 0, -0.5, y0 + 200), "EPSG:32632", float("nan"))
    return raster, np.array([x0 + 100, y0 + 100, 0.0])


def _street_scan(cross: bool, rng: np.random.Generator) -> np.ndarray:
    """What a car sees there (local frame): the street's ground and the facades up to 8 m."""
    ground = rng.uniform([-30, -8], [30, 8], (20000, 2))
    parts = [np.c_[ground, rng.normal(0, 0.02, len(ground))]]
    for side in (-1, 1):
        x, z = rng.uniform(-30, 30, 8000), rng.uniform(0, 8, 8000)
        keep = ~(cross & (np.abs(x - 5) < 6))
        parts.append(np.c_[x[keep], np.full(keep.sum(), side * 8.0), z[keep]])
    if cross:
        ground = rng.uniform([-1, -30], [11, 30], (8000, 2))
        parts.append(np.c_[ground, np.zeros(len(ground))])
        for side in (-1, 1):
            y, z = rng.uniform(-30, 30, 4000), rng.uniform(0, 8, 4000)
            keep = np.abs(y) > 8
            parts.append(np.c_[np.full(keep.sum(), 5 + side * 6.0), y[keep], z[keep]])
    return np.vstack(parts)


@pytest.mark.parametrize("cross", [False, True])
def test_a_straight_corridor_is_declined_and_a_crossing_is_recovered(cross):
    dsm, origin = _street_world(cross)
    scan = _street_scan(cross, np.random.default_rng(1))
    centre = np.r_[scan[:, :2].mean(0), 0.0]
    P = correction_matrix(2.0, -1.5, np.radians(1.5), centre)
    res = coarse_search(scan @ P[:3, :3].T + P[:3, 3], dsm, origin, CFG)
    if cross:
        assert res.accepted, res.reason
        assert _residual(P, res.T_correction, centre)[0] < 0.5
        assert res.peak_ratio > 1.3
    else:
        assert not res.accepted
        assert "not distinctive" in res.reason and res.peak_ratio < 1.05


def test_all_nan_dsm_empty_source_and_bad_input_are_declined():
    dsm, origin = _street_world(True)
    scan = _street_scan(True, np.random.default_rng(2))
    nan_dsm = Raster(np.full_like(dsm.data, np.nan), dsm.transform, dsm.crs, float("nan"))
    res = coarse_search(scan, nan_dsm, origin, CFG)
    assert not res.accepted and "no data" in res.reason
    far = coarse_search(scan + [5000.0, 0.0, 0.0], dsm, origin, CFG)  # off the DSM altogether
    assert not far.accepted and "no data" in far.reason
    empty = coarse_search(np.zeros((0, 3)), dsm, origin, CFG)
    assert not empty.accepted and "too few source points" in empty.reason
    assert np.array_equal(empty.T_correction, np.eye(4))
    with pytest.raises(GeoalignError):
        coarse_search(np.zeros((10, 2)), dsm, origin, CFG)
    with pytest.raises(GeoalignError):
        CoarseConfig(yaw_step_deg=0.0)
