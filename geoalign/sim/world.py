"""``simulate``: the whole synthetic world, written as one dataset store.

Order: roads -> scene (two epochs) -> misregistration fields -> aerial DSM/points/RGB ->
drives -> per run GNSS, odometry and LiDAR spins -> split -> truth. The store is written into a
temporary sibling directory and renamed at the end, so a failure leaves nothing behind.

The knobs of what real data does (hills, datum shift, seams, no-return areas, traffic, raw spins;
docs/simulator.md) draw from random streams of their own and only when they are on, so a config
without them gives the same world, byte for byte, as before they existed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from affine import Affine

import geoalign
from geoalign.config import SimConfig, to_dict
from geoalign.displacement import DisplacementField
from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses
from geoalign.ingest.deskew import se3_exp, sensor_twist
from geoalign.ingest.drive import Odometry
from geoalign.io.atomic import atomic_dir, check_writable
from geoalign.io.raster import Raster
from geoalign.io.store import SCHEMA_VERSION, DatasetMeta, LidarInfo, RunInfo, Split, StoreWriter
from geoalign.progress import NullProgress, Progress
from geoalign.sim.aerial import (
    MapGrid,
    NoReturn,
    dsm_from_points,
    make_no_return,
    render_dsm,
    render_rgb,
    sample_dsm_points,
)
from geoalign.sim.drives import Drive, plan_routes, simulate_drive
from geoalign.sim.gnss import simulate_gnss, sky_mask_directions
from geoalign.sim.lidar import (
    N_CHANNELS,
    PANDAR40P_ELEVATIONS_DEG,
    LidarSimulator,
    SimSpin,
    lidar_mount,
    spin_ray_directions,
)
from geoalign.sim.mesh import SurfaceClass
from geoalign.sim.misregistration import add_datum_and_seams, make_misregistration
from geoalign.sim.odometry import simulate_odometry
from geoalign.sim.raycast import RayCaster
from geoalign.sim.roads import build_road_network
from geoalign.sim.scene import Scene, build_scene
from geoalign.sim.seams import SeamedField
from geoalign.sim.split import choose_eval_region
from geoalign.sim.terrain import Terrain, drape, make_terrain
from geoalign.sim.traffic import TrafficBoxes, TrafficCar, plan_traffic

_RUN_START_EPOCH = 1_780_000_000.0  # seconds; runs start an hour apart
_GNSS_REACQUIRE_S = 2.0  # after an outage the receiver needs a moment to fix again
MOTION_COMPENSATION = ("exact", "raw", "odometry")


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
    if cfg.lidar.motion_compensation not in MOTION_COMPENSATION:
        raise GeoalignError(
            f"lidar.motion_compensation must be one of {', '.join(MOTION_COMPENSATION)}, "
            f"got {cfg.lidar.motion_compensation!r}"
        )
    # streams 0-7 as ever; 8-11 (terrain, datum and seams, no-return areas, traffic) are new, and
    # spawned children do not depend on how many are spawned, so 0-7 are what they always were
    seeds = np.random.SeedSequence(cfg.seed).spawn(12)
    rng = [np.random.default_rng(s) for s in seeds]
    with atomic_dir(out, overwrite=overwrite) as tmp:
        writer = StoreWriter(tmp)
        roads = build_road_network(cfg.world)
        scene = build_scene(cfg.world, roads, rng[0])
        terrain = make_terrain(cfg.world, rng[8])
        if terrain is not None:
            centres = np.array([[o.x, o.y] for o in scene.objects]).reshape(-1, 2)
            scene = Scene(drape(scene.mesh, centres, terrain), scene.objects)
        drive_mesh, aerial_mesh = scene.epoch_mesh("drive"), scene.epoch_mesh("aerial")
        bounds = roads.bounds(margin=cfg.aerial.margin_m)
        field_dsm, field_rgb = add_datum_and_seams(
            make_misregistration(roads.bounds(margin=cfg.aerial.margin_m + 100.0), cfg.misregistration, rng[1]),
            cfg.misregistration,
            cfg.origin_en,
            rng[9],
        )
        buildings = np.array([o.id for o in scene.objects if o.kind == "building"], dtype=np.int64)
        no_return = make_no_return(buildings, bounds, cfg.aerial, rng[10])
        dsm_shape, n_points = _write_aerial(
            writer, cfg, RayCaster(aerial_mesh), field_dsm, field_rgb, bounds, rng[2], progress, no_return
        )
        drives = [
            simulate_drive(f"run_{i:02d}", roads, route, _RUN_START_EPOCH + 3600.0 * i, cfg.drives, rng[3], terrain)
            for i, route in enumerate(plan_routes(roads, cfg.drives, rng[3]))
        ]
        traffic = [plan_traffic(roads, cfg.drives, float(d.t[0]), float(d.t[-1] - d.t[0]), rng[11]) for d in drives]
        caster = RayCaster(drive_mesh)
        runs = [_write_run(writer, cfg, caster, d, rng[4], progress, terrain, cars) for d, cars in zip(drives, traffic)]
        region = choose_eval_region(np.vstack([d.T_world_vehicle[:, :2, 3] for d in drives]), cfg.eval_fraction)
        writer.write_meta(_meta(cfg, runs, region))
        _write_truth(writer, cfg, scene, drives, field_dsm, field_rgb)
        _write_traffic_truth(writer, drives, traffic, terrain)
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


def _write_aerial(
    writer, cfg, caster, field_dsm, field_rgb, bounds, rng, progress, no_return: NoReturn | None = None
) -> tuple[tuple[int, int], int]:
    with progress.stage("aerial DSM, points, RGB", 3) as stage:
        grid = MapGrid.covering(bounds, cfg.aerial.dsm_resolution_m)
        if not cfg.aerial.dsm_from_points:
            dsm = render_dsm(caster, field_dsm, grid, cfg.aerial.dsm_sigma_z_m, rng, no_return) + cfg.origin_height_m
            writer.write_dsm(_raster(dsm[None].astype(np.float32), grid, cfg, float("nan"), ["height"]))
        stage.advance()
        pts, cls = sample_dsm_points(caster, field_dsm, grid, cfg.aerial, rng, no_return)
        pts_map = pts + np.array([cfg.origin_en[0], cfg.origin_en[1], cfg.origin_height_m])
        writer.write_dsm_points(pts_map, cfg.crs, classification=cls)
        if cfg.aerial.dsm_from_points:
            dsm = dsm_from_points(pts, grid) + np.float32(cfg.origin_height_m)
            writer.write_dsm(_raster(dsm[None].astype(np.float32), grid, cfg, float("nan"), ["height"]))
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


def _write_run(
    writer,
    cfg: SimConfig,
    caster: RayCaster,
    drive: Drive,
    rng,
    progress,
    terrain: Terrain | None = None,
    traffic: list[TrafficCar] | None = None,
) -> RunInfo:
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
    capture = _SpinCapture(lidar, cfg, drive, T_vehicle_lidar, odo.t, odo.T_odom_vehicle, terrain, traffic or [])
    with progress.stage(f"LiDAR {drive.name}", len(keep)) as stage, writer.spin_writer(drive.name) as spins:
        for k in keep:
            xyz, spin = capture.spin(int(k), rng)
            spins.append(float(drive.t[k]), xyz, spin.intensity, spin.ring, spin.t_offset)
            stage.advance()
    return RunInfo(drive.name, float(drive.t[0]), float(drive.t[-1]), int(len(keep)), drive.length_m)


class _SpinCapture:
    """The spins of one run as ``cfg.lidar.motion_compensation`` says: "exact" (one pose per
    spin), "raw" (each azimuth step from its pose, points in the frame of their firing time) or
    "odometry" (raw, then de-skewed with the run's simulated odometry the way an import de-skews:
    ``geoalign.ingest.deskew``, its twist over the sweep from the odometry poses)."""

    def __init__(
        self,
        lidar: LidarSimulator,
        cfg: SimConfig,
        drive: Drive,
        T_vehicle_lidar: np.ndarray,
        odo_t: np.ndarray,
        odo_T: np.ndarray,
        terrain: Terrain | None,
        traffic: list[TrafficCar],
    ) -> None:
        self.lidar, self.drive, self.T_vl = lidar, drive, T_vehicle_lidar
        self.mode = cfg.lidar.motion_compensation
        self.period = 1.0 / cfg.lidar.rate_hz
        self.max_range = cfg.lidar.max_range_m
        self.terrain, self.traffic = terrain, traffic
        n_steps = len(spin_ray_directions(cfg.lidar)[0]) // N_CHANNELS
        self.step_t = np.arange(n_steps) / (n_steps * cfg.lidar.rate_hz)  # the sweep starts at the stamp
        self.odometry = Odometry(odo_t, odo_T, "simulated") if self.mode == "odometry" else None

    def spin(self, k: int, rng: np.random.Generator) -> tuple[np.ndarray, SimSpin]:
        """The points (lidar frame, float32) to store for spin ``k``, and the simulated spin."""
        t = float(self.drive.t[k])
        T = self.drive.T_world_vehicle[k] @ self.T_vl
        t_cars = t if self.mode == "exact" else t + self.period / 2  # the traffic at mid-sweep
        boxes = TrafficBoxes.at(self.traffic, t_cars, self.terrain, T[:3, 3], self.max_range) if self.traffic else None
        if self.mode == "exact":
            spin = self.lidar.scan(T, rng, boxes)
            return spin.xyz, spin
        near = slice(min(k, len(self.drive.t) - 2), k + 3)  # the sweep lies between this pose and the next
        T_steps = interpolate_poses(t + self.step_t, self.drive.t[near], self.drive.T_world_vehicle[near]) @ self.T_vl
        spin = self.lidar.scan_raw(T_steps, rng, boxes)
        if self.odometry is None:
            return spin.xyz, spin
        twist = sensor_twist(self.odometry, t + self.period / 2, self.T_vl, span_s=self.period)
        # ``deskew``'s transform exp(t xi) once per azimuth step, not per point: the same numbers
        step_t, step = np.unique(spin.t_offset, return_inverse=True)
        T_step = se3_exp(step_t.astype(np.float64)[:, None] * twist[None, :])
        xyz = np.einsum("nij,nj->ni", T_step[step, :3, :3], spin.xyz.astype(np.float64)) + T_step[step, :3, 3]
        return xyz.astype(np.float32), spin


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
        # the total field on the grid nodes (seams included, smeared over a cell between nodes) ...
        _write_field(writer, name, f, cfg)
        if isinstance(f, SeamedField):
            # ... and, exact, its smooth part plus the seams, which SimTruth puts back together
            assert f.smooth is not None and f.pieces is not None
            _write_field(writer, f"{name}_smooth", f.smooth, cfg)
            (writer.truth_file(f"{name}_seams.json")).write_text(f.pieces.to_json())
    scene.epoch_mesh("drive").save_npz(writer.truth_file("scene_drive.npz"))
    scene.epoch_mesh("aerial").save_npz(writer.truth_file("scene_aerial.npz"))
    writer.write_truth_table("objects", scene.object_columns())


def _write_field(writer, name: str, f: DisplacementField, cfg: SimConfig) -> None:
    grid = MapGrid(f.x0 - f.spacing / 2, f.y0 + (f.d.shape[1] - 0.5) * f.spacing, f.spacing, f.d.shape[2], f.d.shape[1])
    writer.write_truth_raster(name, _raster(f.d[:, ::-1].astype(np.float32), grid, cfg, None, ["dx", "dy", "dz"]))


def _write_traffic_truth(writer, drives: list[Drive], traffic: list[list[TrafficCar]], terrain: Terrain | None) -> None:
    """truth/traffic.parquet: every traffic car's track at the 10 Hz pose times (x, y, yaw, the
    road height z under it, its size; the box spans z + 0.25 to z + 1.5)."""
    if not any(traffic):
        return
    cols: dict[str, list] = {k: [] for k in ("run", "car", "t", "x", "y", "z", "yaw", "length", "width")}
    for d, cars in zip(drives, traffic):
        for i, c in enumerate(cars):
            for t in d.t:
                st = c.state(float(t))
                if st is None:
                    continue
                z = float(terrain.height(st[0])[0]) if terrain is not None else 0.0
                for k, v in zip(cols, (d.name, i, float(t), st[0][0], st[0][1], z, st[1], c.length, c.width)):
                    cols[k].append(v)
    writer.write_truth_table("traffic", {k: np.asarray(v) for k, v in cols.items()})
