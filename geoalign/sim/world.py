"""``simulate``: the whole synthetic world, written as one dataset store.

Order: roads -> scene (two epochs) -> misregistration fields -> aerial DSM/points/RGB ->
drives -> per run GNSS, odometry and LiDAR spins -> split -> truth. The store is written into a
temporary sibling directory and renamed at the end, so a failure leaves nothing behind.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from affine import Affine

import geoalign
from geoalign.config import SimConfig, to_dict
from geoalign.displacement import DisplacementField
from geoalign.io.atomic import atomic_dir, check_writable
from geoalign.io.raster import Raster
from geoalign.io.store import SCHEMA_VERSION, DatasetMeta, LidarInfo, RunInfo, Split, StoreWriter
from geoalign.progress import NullProgress, Progress
from geoalign.sim.aerial import MapGrid, render_dsm, render_rgb, sample_dsm_points
from geoalign.sim.drives import Drive, plan_routes, simulate_drive
from geoalign.sim.gnss import simulate_gnss, sky_mask_directions
from geoalign.sim.lidar import PANDAR40P_ELEVATIONS_DEG, LidarSimulator, lidar_mount
from geoalign.sim.mesh import SurfaceClass
from geoalign.sim.misregistration import make_misregistration
from geoalign.sim.odometry import simulate_odometry
from geoalign.sim.raycast import RayCaster
from geoalign.sim.roads import build_road_network
from geoalign.sim.scene import build_scene
from geoalign.sim.split import choose_eval_region

_RUN_START_EPOCH = 1_780_000_000.0  # seconds; runs start an hour apart
_GNSS_REACQUIRE_S = 2.0  # after an outage the receiver needs a moment to fix again


@dataclass(frozen=True)
class SimSummary:
    path: Path
    runs: int
    spins: int
    length_km: float
    triangles: int
    dsm_shape: tuple[int, int]
    dsm_points: int


def simulate(cfg: SimConfig, out: Path, progress: Progress | None = None, overwrite: bool = False) -> SimSummary:
    """Simulate the world of ``cfg`` into the dataset store ``out``."""
    progress = progress or NullProgress()
    out = Path(out)
    check_writable(out.parent if out.parent != Path("") else Path("."))
    seeds = np.random.SeedSequence(cfg.seed).spawn(8)
    rng = [np.random.default_rng(s) for s in seeds]
    with atomic_dir(out, overwrite=overwrite) as tmp:
        writer = StoreWriter(tmp)
        roads = build_road_network(cfg.world)
        scene = build_scene(cfg.world, roads, rng[0])
        drive_mesh, aerial_mesh = scene.epoch_mesh("drive"), scene.epoch_mesh("aerial")
        bounds = roads.bounds(margin=cfg.aerial.margin_m)
        field_dsm, field_rgb = make_misregistration(
            roads.bounds(margin=cfg.aerial.margin_m + 100.0), cfg.misregistration, rng[1]
        )
        dsm_shape, n_points = _write_aerial(
            writer, cfg, RayCaster(aerial_mesh), field_dsm, field_rgb, bounds, rng[2], progress
        )
        drives = [
            simulate_drive(f"run_{i:02d}", roads, route, _RUN_START_EPOCH + 3600.0 * i, cfg.drives, rng[3])
            for i, route in enumerate(plan_routes(roads, cfg.drives, rng[3]))
        ]
        caster = RayCaster(drive_mesh)
        runs = [_write_run(writer, cfg, caster, d, rng[4], progress) for d in drives]
        region = choose_eval_region(np.vstack([d.T_world_vehicle[:, :2, 3] for d in drives]), cfg.eval_fraction)
        writer.write_meta(_meta(cfg, runs, region))
        _write_truth(writer, cfg, scene, drives, field_dsm, field_rgb)
    return SimSummary(
        out,
        len(runs),
        sum(r.spins for r in runs),
        sum(r.length_m for r in runs) / 1000.0,
        scene.mesh.n_triangles,
        dsm_shape,
        n_points,
    )


def _raster(data: np.ndarray, grid: MapGrid, cfg: SimConfig, nodata, names) -> Raster:
    e0, n0 = cfg.origin_en
    transform = Affine(grid.resolution, 0.0, e0 + grid.xmin, 0.0, -grid.resolution, n0 + grid.ymax)
    return Raster(data, transform, cfg.crs, nodata, tuple(names))


def _write_aerial(writer, cfg, caster, field_dsm, field_rgb, bounds, rng, progress) -> tuple[tuple[int, int], int]:
    with progress.stage("aerial DSM, points, RGB", 3) as stage:
        grid = MapGrid.covering(bounds, cfg.aerial.dsm_resolution_m)
        dsm = render_dsm(caster, field_dsm, grid, cfg.aerial.dsm_sigma_z_m, rng) + cfg.origin_height_m
        writer.write_dsm(_raster(dsm[None].astype(np.float32), grid, cfg, float("nan"), ["height"]))
        stage.advance()
        pts, cls = sample_dsm_points(caster, field_dsm, grid, cfg.aerial, rng)
        pts_map = pts + np.array([cfg.origin_en[0], cfg.origin_en[1], cfg.origin_height_m])
        writer.write_dsm_points(pts_map, cfg.crs, classification=cls)
        stage.advance()
        rgb_grid = MapGrid.covering(bounds, cfg.aerial.rgb_gsd_m)
        rgb = render_rgb(caster, field_rgb, rgb_grid, cfg.aerial, rng)
        writer.write_rgb(_raster(rgb, rgb_grid, cfg, None, ["red", "green", "blue"]))
        stage.advance()
    return (grid.height, grid.width), len(pts)


def _sky_visibility(caster: RayCaster, drive: Drive, antenna_height: float = 1.8) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of the sky mask blocked, and whether an overpass is overhead, at every pose."""
    step = 5  # every 0.5 s is plenty: buildings change slowly along the road
    pos = drive.T_world_vehicle[::step, :3, 3] + np.array([0.0, 0.0, antenna_height])
    dirs = sky_mask_directions()
    origins = np.repeat(pos, len(dirs), axis=0)
    hits = caster.cast(origins, np.tile(dirs, (len(pos), 1)), max_distance=300.0)
    blocked = hits.hit.reshape(len(pos), len(dirs)).mean(axis=1)
    antenna = drive.T_world_vehicle[:, :3, 3] + np.array([0.0, 0.0, antenna_height])
    up = caster.cast(antenna, np.tile([0.0, 0.0, 1.0], (len(antenna), 1)), max_distance=50.0)
    cover = up.hit & (caster.mesh.tri_class[np.maximum(up.triangle, 0)] == SurfaceClass.OVERPASS)
    idx = np.minimum(np.arange(len(drive.t)) // step, len(pos) - 1)
    cover_t = drive.t[cover]
    # dilate the outage forward in time: fixes come back a moment after leaving the cover
    under = np.zeros(len(drive.t), dtype=bool)
    for tc in cover_t:
        under |= (drive.t >= tc) & (drive.t <= tc + _GNSS_REACQUIRE_S)
    return blocked[idx], under


def _write_run(writer, cfg: SimConfig, caster: RayCaster, drive: Drive, rng, progress) -> RunInfo:
    blocked, under = _sky_visibility(caster, drive)
    gnss = simulate_gnss(drive.t, drive.T_world_vehicle, blocked, under, cfg.gnss, rng)
    e0, n0 = cfg.origin_en
    writer.write_gnss(
        drive.name,
        gnss.t,
        gnss.xyz_world[:, 0] + e0,
        gnss.xyz_world[:, 1] + n0,
        gnss.xyz_world[:, 2] + cfg.origin_height_m,
        gnss.sigma,
    )
    odo = simulate_odometry(drive.t, drive.T_world_vehicle, cfg.odometry, rng)
    writer.write_odometry(drive.name, odo.t, odo.T_odom_vehicle)
    T_vehicle_lidar = lidar_mount(cfg.lidar)
    lidar = LidarSimulator(caster, cfg.lidar)
    keep = np.arange(0, len(drive.t), cfg.lidar.spin_every)
    with progress.stage(f"LiDAR {drive.name}", len(keep)) as stage, writer.spin_writer(drive.name) as spins:
        for k in keep:
            spin = lidar.scan(drive.T_world_vehicle[k] @ T_vehicle_lidar, rng)
            spins.append(float(drive.t[k]), spin.xyz, spin.intensity, spin.ring, spin.t_offset)
            stage.advance()
    return RunInfo(drive.name, float(drive.t[0]), float(drive.t[-1]), int(len(keep)), drive.length_m)


def _meta(cfg: SimConfig, runs: list[RunInfo], region: np.ndarray) -> DatasetMeta:
    lc = cfg.lidar
    lidar = LidarInfo(
        model="Pandar40P-like (simulated)",
        channels=len(PANDAR40P_ELEVATIONS_DEG),
        elevations_deg=tuple(float(e) for e in PANDAR40P_ELEVATIONS_DEG),
        rate_hz=lc.rate_hz,
        azimuth_resolution_deg=lc.azimuth_resolution_deg,
        max_range_m=lc.max_range_m,
        range_noise_m=lc.range_noise_m,
    )
    return DatasetMeta(
        schema_version=SCHEMA_VERSION,
        name=cfg.name,
        crs=cfg.crs,
        origin=(cfg.origin_en[0], cfg.origin_en[1], cfg.origin_height_m),
        T_vehicle_lidar=lidar_mount(lc),
        lidar=lidar,
        runs=tuple(runs),
        split=Split(eval_region=tuple(map(tuple, region.tolist())), buffer_m=30.0),
        provenance={
            "generator": "geoalign.sim",
            "version": geoalign.__version__,
            "preset": cfg.name,
            "seed": cfg.seed,
            "config": to_dict(cfg),
        },
    )


def _write_truth(
    writer, cfg: SimConfig, scene, drives: list[Drive], field_dsm: DisplacementField, field_rgb: DisplacementField
) -> None:
    for d in drives:
        writer.write_truth_poses(d.name, d.t, d.T_world_vehicle)
    for name, f in (("misregistration_dsm", field_dsm), ("misregistration_rgb", field_rgb)):
        grid = MapGrid(
            f.x0 - f.spacing / 2, f.y0 + (f.d.shape[1] - 0.5) * f.spacing, f.spacing, f.d.shape[2], f.d.shape[1]
        )
        writer.write_truth_raster(name, _raster(f.d[:, ::-1].astype(np.float32), grid, cfg, None, ["dx", "dy", "dz"]))
    scene.epoch_mesh("drive").save_npz(writer.truth_file("scene_drive.npz"))
    scene.epoch_mesh("aerial").save_npz(writer.truth_file("scene_aerial.npz"))
    writer.write_truth_table("objects", scene.object_columns())
