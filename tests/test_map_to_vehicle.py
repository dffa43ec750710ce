"""Map-to-vehicle alignment on the tiny world: known offsets and the simulator's misregistration
field are recovered, tiles without data are filled, the warp has no seams, bad input is refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rasterio.transform import Affine

from geoalign.align.map_to_vehicle import (
    MapToVehicleConfig,
    TileGrid,
    TileResult,
    blended_displacement,
    register_tiles,
    solve_tile_graph,
    tile_grid_over,
    warp_field,
)
from geoalign.align.map_to_vehicle_stage import read_warp_field, run_map_to_vehicle_stage
from geoalign.align.vehicle_map import VehicleMapConfig, build_vehicle_map
from geoalign.align.warp import warp_raster
from geoalign.errors import GeoalignError
from geoalign.evaluate.trajectory_metrics import absolute_errors, rms
from geoalign.evaluate.truth import truth_judge
from geoalign.graph.stage import read_trajectories
from geoalign.io.raster import Raster, read_raster
from geoalign.io.tables import read_table
from geoalign.progress import NullProgress
from geoalign.registration.dsm_target import dsm_surface_points
from geoalign.sim.truth import SimTruth

CFG = MapToVehicleConfig()


def _truth_poses(store, frame: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    truth = SimTruth.of(store)
    out = {}
    for run in store.run_names:
        t, T = truth.world_poses(run)
        t, T = t[::5], T[::5]
        out[run] = (t, truth.field_dsm.transform_poses(T) if frame == "map" else T)
    return out


def _solve(store, dsm: Raster, poses) -> tuple[TileGrid, list[TileResult], np.ndarray]:
    vehicle = build_vehicle_map(store, poses, CFG.vehicle_map)
    grid = tile_grid_over(dsm, store.origin, vehicle[:, :2], CFG.tile_m)
    tiles = register_tiles(dsm, store.origin, vehicle, grid, CFG)
    return grid, tiles, solve_tile_graph(grid, tiles, CFG)


def test_a_known_constant_offset_of_the_dsm_is_recovered(tiny_store):
    # vehicle map in the map frame: it agrees with the DSM as stored; then move the DSM by a known offset
    poses = _truth_poses(tiny_store, "map")
    dsm = tiny_store.read_dsm()
    offset = np.array([0.8, -0.6, 0.3])
    moved = Raster(
        dsm.data + np.float32(offset[2]),
        Affine.translation(offset[0], offset[1]) @ dsm.transform,
        dsm.crs,
        dsm.nodata,
        dsm.band_names,
    )
    grid, tiles, K = _solve(tiny_store, moved, poses)
    assert sum(t.status == "accepted" for t in tiles) >= 20
    xyz = np.vstack([T[:, :3, 3] for _, T in poses.values()]) + offset  # where the moved DSM shows them
    d = blended_displacement(grid, K, xyz)
    err = np.linalg.norm(d[:, :2] + offset[:2], axis=1)
    assert rms(err) < 0.08, rms(err)
    assert abs(np.median(d[:, 2]) + offset[2]) < 0.05


def test_the_simulated_misregistration_field_is_recovered(tiny_store):
    # vehicle map in the world frame: the warp must undo the misregistration E, W ∘ E ≈ identity
    poses = _truth_poses(tiny_store, "world")
    dsm = tiny_store.read_dsm()
    grid, tiles, K = _solve(tiny_store, dsm, poses)
    field = warp_field(grid, K, dsm, tiny_store.origin, CFG.field_spacing_m)
    E = SimTruth.of(tiny_store).field_dsm
    T_world = np.vstack([T for _, T in poses.values()])
    before, _ = absolute_errors(T_world, E.transform_poses(T_world))
    after, yaw = absolute_errors(T_world, field.transform_poses(E.transform_poses(T_world)))
    assert rms(before) > 0.25
    assert rms(after) < min(0.1, 0.3 * rms(before)), rms(after)
    assert rms(yaw) < 0.1


def _tile(k: int, center: np.ndarray, t: np.ndarray | None) -> TileResult:
    K = np.eye(4)
    if t is not None:
        K[:3, 3] = t
    cov = np.diag([1e-6] * 3 + [0.05**2] * 3)
    status = "no data" if t is None else "accepted"
    return TileResult(k, center, 1000, 1000, status, "", False, "", 1.0, 0.1, K, cov if t is not None else np.eye(6))


def test_tiles_without_data_are_filled_from_their_neighbours():
    grid = TileGrid(0.0, 0.0, 32.0, 6, 6)
    centers = np.column_stack([grid.centers(), np.zeros(len(grid))])
    hole = {(2, 2), (2, 3), (3, 2), (3, 3)}

    def true_t(c: np.ndarray) -> np.ndarray:  # a smooth (linear) field across the grid
        return np.array([0.5 + 0.002 * c[0], -0.3 + 0.001 * c[1], 0.1])

    tiles = [
        _tile(k, centers[k], None if divmod(k, grid.cols) in hole else true_t(centers[k])) for k in range(len(grid))
    ]
    K = solve_tile_graph(grid, tiles, CFG)
    for k in range(len(grid)):
        if divmod(k, grid.cols) in hole:
            got = K[k][:3, :3] @ centers[k] + K[k][:3, 3] - centers[k]
            assert np.linalg.norm(got - true_t(centers[k])) < 0.03, (k, got, true_t(centers[k]))


def _block_world() -> tuple[Raster, np.ndarray]:
    """A 128 m flat DSM (0.5 m pixels) with one 10 x 16 m, 8 m high block at x 70-80, y 40-56:
    tile (1, 1) of a 32 m grid (x and y 32-64) holds only ground, its 64 m window the block."""
    h = np.zeros((256, 256), np.float32)
    rows, cols = np.mgrid[0:256, 0:256]
    x, y = (cols + 0.5) * 0.5, 128.0 - (rows + 0.5) * 0.5
    h[(x > 70) & (x < 80) & (y > 40) & (y < 56)] = 8.0
    dsm = Raster(h[None], Affine(0.5, 0.0, 0.0, 0.0, -0.5, 128.0), "EPSG:32632")
    return dsm, np.zeros(3)


def test_a_bare_tile_is_registered_over_its_window():
    # the vehicle map is the DSM surface moved by a known offset; the bare tile alone cannot see
    # it (x and y weak), its window with the block can (only its yaw, 27 m from the block, is weak)
    dsm, origin = _block_world()
    offset = np.array([0.3, -0.2, 0.1])
    vehicle = dsm_surface_points(dsm, origin, with_walls=True) + offset
    grid = tile_grid_over(dsm, origin, vehicle[:, :2], 32.0)
    k = 1 * grid.cols + 1
    alone = register_tiles(dsm, origin, vehicle, grid, dataclasses.replace(CFG, window_tiles=1.0))[k]
    assert alone.degenerate and {"tx", "ty"} <= set(alone.weak_axes.split(","))
    windowed = register_tiles(dsm, origin, vehicle, grid, CFG)[k]
    assert windowed.status == "accepted" and not {"tx", "ty"} & set(windowed.weak_axes.split(",")), windowed
    assert windowed.n_source > 2 * alone.n_source  # the window's DSM points, not the tile's
    moved = windowed.K_local @ np.r_[windowed.center, 1.0]
    assert np.linalg.norm(moved[:3] - windowed.center - offset) < 0.05, moved[:3] - windowed.center


@pytest.fixture(scope="module")
def staged(tiny_staged, tmp_path_factory, copy_store):
    """The stage as the shared staged store ran it (found current here: its report as written)."""
    store = copy_store(tiny_staged, tmp_path_factory.mktemp("m2v") / "world", stages=True)
    return store, run_map_to_vehicle_stage(
        store, CFG, NullProgress(), judge=truth_judge("map-to-vehicle", store)
    ).report


def test_the_warped_map_agrees_with_the_vehicle_frame(staged):
    store, report = staged
    for key in ("residual_rms_m", "unaligned_rms_m", "tiles", "tiles_with_data", "max_border_step_m"):
        assert key in report
    assert report["tiles_with_data"] >= 20 and report["tiles"] > report["tiles_with_data"]
    assert report["residual_rms_m"] < 0.15, report
    assert report["residual_rms_m"] < 0.3 * report["unaligned_rms_m"]
    # the orthophoto by its own warp (align/orthophoto.py), not the DSM's alone: tiny seed 3 0.736 -> 0.118 m
    assert report["orthophoto_aligned"]
    assert report["residual_rgb_rms_m"] < min(0.25, 0.4 * report["unaligned_rgb_rms_m"])
    # no seams: the warp changes by far less than the DSM's 0.1 m noise from one pixel to the next,
    # where warping each tile on its own would step
    assert report["max_border_step_m"] < 0.05
    assert report["per_tile_warp_border_step_m"] > 3 * report["max_border_step_m"]
    sweep = {round(r["smoothness_sigma_m"], 3): r["residual_rms_m"] for r in report["smoothness_sweep"]}
    assert sweep[CFG.smoothness_sigma_m] <= min(sweep.values()) + 0.03


def test_outputs_are_warped_consistently(staged):
    store, _ = staged
    out = store.stage_dir("aligned", "map_to_vehicle")
    dsm, warped = store.read_dsm(), read_raster(out / "dsm.tif")
    assert warped.shape == dsm.shape and warped.transform == dsm.transform
    field = read_warp_field(store)
    # a DSM pixel at a shows up at a + d(a) in the warped DSM, with its height moved by d_z
    rng = np.random.default_rng(0)
    h, w = dsm.shape
    r, c = rng.integers(20, h - 20, 200), rng.integers(20, w - 20, 200)
    x, y = dsm.rowcol_to_xy(r.astype(float), c.astype(float))
    a = np.column_stack([x, y]) - store.origin[:2]
    d = field.displacement(a)
    before = dsm.sample(x, y)
    after = warped.sample(a[:, 0] + d[:, 0] + store.origin[0], a[:, 1] + d[:, 1] + store.origin[1]) - d[:, 2]
    flat = np.isfinite(before) & np.isfinite(after)
    assert np.median(np.abs(after - before)[flat]) < 0.05
    rgb = read_raster(out / "rgb.tif")
    assert rgb.data.dtype == np.uint8 and rgb.shape == store.read_rgb().shape
    tiles = read_table(out / "tiles.parquet")
    assert set(tiles["status"]) <= {"accepted", "rejected", "no data"}
    residuals = read_table(out / "tile_residuals.parquet")  # the truth evaluation's, beside the tiles
    assert len(residuals["tile"]) == len(tiles["tile"])
    assert np.isfinite(np.asarray(residuals["residual_rms_m"], dtype=float)).sum() >= 10
    for name in (
        "dsm.laz",
        "warp_field.tif",
        "correction_field.png",
        "overlay.png",
        "truth_field.png",
        "meta.json",
        "config.yaml",
    ):
        assert (out / name).is_file(), name
    # the same inputs again: nothing recomputed
    mtime = (out / "meta.json").stat().st_mtime_ns
    assert run_map_to_vehicle_stage(store, CFG, NullProgress()).reused
    assert (out / "meta.json").stat().st_mtime_ns == mtime


def test_warp_keeps_nodata_and_integer_types():
    data = np.full((1, 10, 10), 5.0, dtype=np.float32)
    data[0, 4, 4] = np.nan
    r = Raster(data, Affine(1.0, 0, 0, 0, -1.0, 10.0), "EPSG:32631", float("nan"))
    from geoalign.displacement import DisplacementField

    zero = DisplacementField(-5.0, -5.0, 5.0, np.zeros((3, 5, 5)))
    out = warp_raster(r, zero, np.zeros(3), add_dz=True)
    assert np.isnan(out.data[0, 4, 4]) and np.allclose(out.data[0, 0], 5.0)
    rgb = Raster(np.full((3, 10, 10), 200, dtype=np.uint8), r.transform, r.crs)
    shifted = DisplacementField(-5.0, -5.0, 5.0, np.stack([np.full((5, 5), 3.0), np.zeros((5, 5)), np.zeros((5, 5))]))
    out = warp_raster(rgb, shifted, np.zeros(3), add_dz=False)
    assert out.data.dtype == np.uint8
    assert (out.data[:, :, :3] == 0).all() and (out.data[:, :, 4:] == 200).all()  # pulled from off the map: empty


def test_a_tile_grid_off_the_vehicle_map_is_a_clear_error(tiny_store):
    far = np.array([[1e5, 1e5], [1e5 + 10, 1e5 + 10]])
    with pytest.raises(GeoalignError, match="does not overlap the vehicle map"):
        tile_grid_over(tiny_store.read_dsm(), tiny_store.origin, far, 32.0)


def test_an_empty_vehicle_map_is_a_clear_error(tiny_store):
    run = tiny_store.run_names[0]
    t, T = SimTruth.of(tiny_store).world_poses(run)
    cfg = dataclasses.replace(VehicleMapConfig(), min_chunks=10_000)
    with pytest.raises(GeoalignError, match="vehicle map is empty"):
        build_vehicle_map(tiny_store, {run: (t, T)}, cfg)
    before = {run: (t[:1] - 1e6, T[:1])}  # a pose span with no spin in it
    with pytest.raises(GeoalignError, match="vehicle map is empty"):
        build_vehicle_map(tiny_store, before, VehicleMapConfig())


def test_bad_config_is_refused():
    with pytest.raises(GeoalignError, match="invalid MapToVehicleConfig: sizes must be positive"):
        MapToVehicleConfig(tile_m=0)
    with pytest.raises(GeoalignError, match="map-to-vehicle sigmas must be positive"):
        MapToVehicleConfig(smoothness_sigma_m=-1)
    with pytest.raises(GeoalignError, match="invalid MapToVehicleConfig"):
        MapToVehicleConfig(window_tiles=0.5)  # a window smaller than its tile would leave gaps


def test_map_to_vehicle_labels_pair_the_graph_poses_with_the_warped_rasters(staged):
    from geoalign.api import resolve_labels

    store, _ = staged
    source = resolve_labels(store, "map-to-vehicle", "rgb+dsm")
    out = store.stage_dir("aligned", "map_to_vehicle")
    assert np.array_equal(source.dsm.data, read_raster(out / "dsm.tif").data, equal_nan=True)
    assert source.rgb is not None and source.truth_frame == "self-consistent"
    run = store.run_names[0]
    assert np.allclose(source.run(run).T_map_vehicle, read_trajectories(store)[run].T)


def test_missing_graph_is_a_clear_error(tiny_store, tmp_path, copy_store):
    store = copy_store(tiny_store, tmp_path / "copy")
    with pytest.raises(GeoalignError, match="geoalign graph"):
        run_map_to_vehicle_stage(store, CFG, NullProgress())
