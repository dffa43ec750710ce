"""The simulator's knobs for what real data does (datum shift, seams, sparse airborne LiDAR with
holes, traffic, hills, raw spins) and the ``hard`` variant: each knob against the truth, and the
default world unchanged, byte for byte."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from geoalign.config import LidarConfig, OdometryConfig, SimConfig, load_sim_preset, to_dict
from geoalign.errors import GeoalignError
from geoalign.geometry import pose_from_xyz_rpy
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore
from geoalign.sim.aerial import make_no_return
from geoalign.sim.drives import Drive
from geoalign.sim.lidar import LidarSimulator, lidar_mount
from geoalign.sim.mesh import MeshBuilder
from geoalign.sim.mesh import SurfaceClass as C
from geoalign.sim.misregistration import datum_shift
from geoalign.sim.odometry import simulate_odometry
from geoalign.sim.raycast import RayCaster
from geoalign.sim.roads import build_road_network
from geoalign.sim.seams import SeamedField
from geoalign.sim.terrain import make_terrain
from geoalign.sim.traffic import CAR_BOTTOM_M, CAR_TOP_M
from geoalign.sim.truth import SimTruth
from geoalign.sim.world import _SpinCapture, simulate

# Every file of the small default world below, as the simulator at 72f5d6d (before these knobs
# existed) wrote it; dataset.yaml is compared without its provenance config, which now lists the
# new knobs at their defaults. (Digests of the same code differ across library builds, e.g. another
# Embree or numpy: regenerate them then with the code before the knobs, as tests/test_sim_world.py
# checks determinism within one build.) Parquet tables are digested by their content (columns,
# types, values, schema metadata), not their bytes: the file records the writer's pyarrow version
# (26.0.1 -> 27.0.0 changed every file's bytes and no value). Their digests were taken with
# pyarrow 26.0.1, whose files were byte-identical to 72f5d6d's.
REFERENCE_DIGESTS = {
    "aerial/dsm.laz": "fbde0d8e1af31112",
    "aerial/dsm.tif": "aee7a4160ff95474",
    "aerial/rgb.tif": "5e554e355073d149",
    "runs/run_00/gnss.parquet": "3cbeeae83452983f",
    "runs/run_00/odometry.parquet": "df4f189bf4b737c3",
    "runs/run_00/spins/index.parquet": "eae6eac727cb335e",
    "runs/run_00/spins/points.bin": "f089e6f95d9a3de9",
    "truth/misregistration_dsm.tif": "0838b731d509676f",
    "truth/misregistration_rgb.tif": "0bad346100172fc7",
    "truth/objects.parquet": "d927b5c201cad6d3",
    "truth/runs/run_00/poses.parquet": "c63193421055c309",
    "truth/scene_aerial.npz": "c09ad1bc35bbdc99",
    "truth/scene_drive.npz": "2e79ea9b7013914b",
}


def file_digest(path: Path) -> str:
    """16 hex digits of the file's bytes, or of a Parquet table's content."""
    h = hashlib.sha256()
    if path.suffix != ".parquet":
        h.update(path.read_bytes())
        return h.hexdigest()[:16]
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    for name in table.column_names:
        h.update(f"{name}:{table.schema.field(name).type}".encode())
        h.update(repr(table.column(name).to_pylist()).encode())
    meta = table.schema.metadata or {}
    for key in sorted(meta):
        h.update(key + b"=" + meta[key])
    return h.hexdigest()[:16]


REFERENCE_META_DIGEST = "0fc09e8cfdc07614"  # dataset.yaml less provenance.config


def small(cfg: SimConfig) -> SimConfig:
    """``cfg`` cut to one 200 m run and every 10th spin: a world in seconds."""
    return dataclasses.replace(
        cfg,
        drives=dataclasses.replace(cfg.drives, runs=1, run_length_m=200.0),
        lidar=dataclasses.replace(cfg.lidar, spin_every=10),
    )


def hard_cfg() -> SimConfig:
    cfg = small(load_sim_preset("tiny", variant="hard"))
    # denser no-return patches than the variant's, so this small world surely has some
    return dataclasses.replace(cfg, aerial=dataclasses.replace(cfg.aerial, no_return_patches_per_km2=40.0))


def streams(cfg: SimConfig) -> list[np.random.Generator]:
    """The simulator's random streams for ``cfg`` (world.py: 8 = terrain, 9 = datum and seams,
    10 = no-return areas, 11 = traffic)."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(12)]


@pytest.fixture(scope="module")
def default_store(tmp_path_factory) -> DatasetStore:
    path = tmp_path_factory.mktemp("default") / "world"
    simulate(small(load_sim_preset("tiny")), path)
    return DatasetStore.open(path)


@pytest.fixture(scope="module")
def hard_store(tmp_path_factory) -> DatasetStore:
    path = tmp_path_factory.mktemp("hard") / "world"
    simulate(hard_cfg(), path)
    return DatasetStore.open(path)


def sample_raster(r: Raster, origin: np.ndarray, xy_local: np.ndarray) -> np.ndarray:
    """Band 0 of ``r`` at local map positions (nearest cell; NaN outside)."""
    t = r.transform
    col = np.floor((xy_local[:, 0] + origin[0] - t.c) / t.a).astype(np.int64)
    row = np.floor((xy_local[:, 1] + origin[1] - t.f) / t.e).astype(np.int64)
    h, w = r.data.shape[1:]
    ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    out = np.full(len(xy_local), np.nan)
    out[ok] = r.data[0, row[ok], col[ok]]
    return out


def test_default_world_is_byte_identical(default_store):
    root = default_store.root
    got = {k: file_digest(root / k) for k in REFERENCE_DIGESTS}
    assert got == REFERENCE_DIGESTS
    assert not (root / "truth" / "traffic.parquet").exists()
    assert not list((root / "truth").glob("*_seams.json"))
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    config = meta["provenance"].pop("config")
    assert hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:16] == REFERENCE_META_DIGEST
    assert config == to_dict(small(load_sim_preset("tiny")))


def test_hard_variant_is_an_overlay():
    base, hard = load_sim_preset("demo"), load_sim_preset("demo", variant="hard")
    assert hard.name == "demo-hard" and hard.seed == base.seed and hard.world.blocks_x == base.world.blocks_x
    assert hard.aerial.dsm_point_density_per_m2 == 2.0 and hard.lidar.motion_compensation == "odometry"
    assert hard.lidar.azimuth_resolution_deg == base.lidar.azimuth_resolution_deg  # the preset's own value kept
    with pytest.raises(GeoalignError, match="unknown variant"):
        load_sim_preset("tiny", variant="harder")
    bad = dataclasses.replace(small(load_sim_preset("tiny")), lidar=LidarConfig(motion_compensation="wobbly"))
    with pytest.raises(GeoalignError, match="motion_compensation"):
        simulate(bad, Path("/tmp/never-written-geoalign-test"))


def test_datum_shift_is_in_the_truth(default_store, hard_store):
    cfg = hard_cfg()
    shift = datum_shift(cfg.misregistration, streams(cfg)[9])
    assert 1.5 <= np.hypot(*shift[:2]) <= 2.0 and shift[2] == pytest.approx(0.2)
    hard, default = SimTruth.of(hard_store).field_dsm, SimTruth.of(default_store).field_dsm
    # same seed, same smooth field: the hard world's smooth part is the default's plus the shift
    assert isinstance(hard, SeamedField) and hard.smooth is not None
    # (the hard variant also drops the default's fixed offset, so the constant part is the datum's)
    base = np.array([*load_sim_preset("tiny").misregistration.offset_m, 0.0])
    assert cfg.misregistration.offset_m == (0.0, 0.0)
    assert np.allclose(hard.smooth.d - default.d, (shift - base)[:, None, None], atol=1e-5)
    # at the drive poses the mean truth displacement moves by the shift (give or take the seams)
    xy = SimTruth.of(hard_store).world_poses("run_00")[1][:, :2, 3]
    moved = hard.displacement(xy).mean(0) - default.displacement(xy).mean(0)
    assert np.abs(moved - (shift - base)).max() < 0.6


def test_seams_are_jumps_of_the_truth_at_tile_and_strip_edges(hard_store):
    truth = SimTruth.of(hard_store)
    field = truth.field_dsm
    assert isinstance(field, SeamedField)
    pieces = field.pieces
    assert pieces is not None and pieces.tile_size == 200.0 and pieces.strip_width == 150.0
    assert pieces.strip_normal == pytest.approx((1.0, 0.0))  # north-south strips: seams at constant x

    def d_at(q: np.ndarray) -> np.ndarray:  # the truth displacement at map positions q: q - invert(q)
        return q - field.invert(q)

    ys = np.linspace(-120.0, 120.0, 50)
    tile_seams = pieces.tile_x0 + pieces.tile_size * np.arange(1, pieces.tile_offsets.shape[1])
    strip_seams = pieces.strip_c0 + pieces.strip_width * np.arange(1, len(pieces.strip_offsets))
    seams = [x for x in np.concatenate([tile_seams, strip_seams]) if -150 < x < 150]
    assert len(seams) >= 2
    jumps = []
    for x in seams:
        left = np.column_stack([np.full_like(ys, x - 1e-3), ys])
        right = left + [2e-3, 0.0]
        expected = (pieces.at(right) - pieces.at(left))[:, :2]
        # the smooth part adds its own change over the jump (a slope of ~1e-3 times ~0.3 m)
        assert np.allclose(d_at(right) - d_at(left), expected, atol=1e-3)
        jumps.append(np.abs(expected).max())
    assert min(jumps) > 0.01 and max(jumps) > 0.1
    # away from the seams the truth is smooth: 2 mm apart, the same to 0.1 mm
    q = np.random.default_rng(0).uniform(-150, 150, (5000, 2))
    same_piece = np.all(pieces.at(q) == pieces.at(q + [2e-3, 0.0]), axis=1)
    assert np.abs(d_at(q + [2e-3, 0.0]) - d_at(q))[same_piece].max() < 1e-4
    # forward and inverse agree except within an offset of a seam, where a mosaic shows a world
    # point twice or not at all (the module's documented ambiguity)
    p = field.invert(q)
    off = np.abs(field.apply(np.column_stack([p, np.zeros(len(p))]))[:, :2] - q).max(1)
    near_seam = np.min(np.abs(q[:, :1] - np.array(seams)[None, :]), axis=1) < 0.6
    tile_rows = pieces.tile_y0 + pieces.tile_size * np.arange(1, pieces.tile_offsets.shape[0])
    near_seam |= np.min(np.abs(q[:, 1:] - tile_rows[None, :]), axis=1) < 0.6
    assert off[~near_seam].max() < 1e-6 and (off > 1e-6).mean() < 0.01
    # the raster a reader of truth/ alone sees is the total, seams included; the RGB has the same seams
    assert np.allclose(field.d, truth._raster_field("misregistration_dsm").d, atol=1e-5)
    rgb = truth.field_rgb
    assert isinstance(rgb, SeamedField) and rgb.pieces is not None
    assert np.array_equal(rgb.pieces.tile_offsets, pieces.tile_offsets)


def test_airborne_points_sit_where_the_truth_says(hard_store):
    """Every airborne point is the aerial-epoch surface at invert(q), displaced by dz, plus noise:
    exact with the seamed truth; without the seams, points at building edges land off."""
    truth = SimTruth.of(hard_store)
    pts = hard_store.read_dsm_points_local()[::3]
    caster = RayCaster(truth.scene("aerial"))

    def residual(field) -> np.ndarray:
        p = field.invert(pts[:, :2])
        z, _ = caster.surface_height_from_above(p)
        return pts[:, 2] - (z + field.displacement(p)[:, 2])

    exact = residual(truth.field_dsm)
    assert np.nanmax(np.abs(exact)) < 0.7  # 7 sigma of the 0.1 m noise
    seamed = truth.field_dsm
    assert isinstance(seamed, SeamedField) and seamed.smooth is not None
    smooth_only = residual(seamed.smooth)
    assert np.sum(np.abs(smooth_only) > 1.0) > 100


def test_sparse_points_and_no_return_holes(hard_store):
    cfg = hard_cfg()
    pts = hard_store.read_dsm_points_local()
    dsm = hard_store.read_dsm()
    area = dsm.data.shape[1] * dsm.data.shape[2] * dsm.transform.a**2
    assert dsm.transform.a == 1.0
    assert 1.8 < len(pts) / area < 2.05  # 2 per m², less the no-return areas
    roads = build_road_network(cfg.world)
    truth = SimTruth.of(hard_store)
    obj = truth.objects
    buildings = obj["id"][obj["kind_name"] == "building"]
    holes = make_no_return(buildings, roads.bounds(margin=cfg.aerial.margin_m), cfg.aerial, streams(cfg)[10])
    assert holes is not None and len(holes.radii) >= 2 and len(holes.roof_objects) >= 1
    field, origin = truth.field_dsm, hard_store.origin
    for c, r in zip(holes.centres, holes.radii):
        q = field.apply(np.array([[c[0], c[1], 0.0]]))[0, :2]
        ring = q + (r - 4.0) * np.random.default_rng(1).uniform(-0.7, 0.7, (200, 2))
        assert np.all(np.isnan(sample_raster(dsm, origin, ring)))  # in the patch, filling aside: NaN
        assert np.all(np.hypot(*(pts[:, :2] - q).T) > r - 1.0)  # and no airborne point
    dark = [i for i in holes.roof_objects if obj["in_aerial"][i] and obj["length"][i] > 8 and obj["width"][i] > 8]
    centres = np.column_stack([obj["x"][dark], obj["y"][dark], np.zeros(len(dark))])
    assert np.isnan(sample_raster(dsm, origin, field.apply(centres)[:, :2])).mean() >= 0.5
    assert np.isnan(dsm.data).mean() > 0.005


def _world_points(store: DatasetStore, run: str) -> tuple[np.ndarray, np.ndarray]:
    """All spin points of ``run`` in the world frame (true pose at the spin time), and the times."""
    truth = SimTruth.of(store)
    T_vl = store.meta.T_vehicle_lidar
    reader = store.spins(run)
    out, times = [], []
    for k in range(len(reader)):
        spin = reader[k]
        T = truth.world_poses_at(run, np.array([spin.t]))[0] @ T_vl
        out.append(spin.xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3])
        times.append(np.full(len(spin.xyz), spin.t))
    return np.vstack(out), np.concatenate(times)


def test_traffic_is_seen_by_the_car_and_absent_from_the_dsm(hard_store):
    from geoalign.io.tables import read_table

    truth = SimTruth.of(hard_store)
    cars = read_table(hard_store.truth_path("traffic.parquet"))
    pts, t = _world_points(hard_store, "run_00")
    on_car = np.zeros(len(pts), dtype=bool)
    for car in np.unique(cars["car"]):
        m = cars["car"] == car
        tc = t + 0.05  # the traffic as it stood at mid-sweep
        x, y, z, yaw = (
            np.interp(tc, cars["t"][m], cars[k][m], left=np.nan, right=np.nan) for k in ("x", "y", "z", "yaw")
        )
        d = pts[:, :2] - np.column_stack([x, y])
        along = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        across = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        up = pts[:, 2] - z
        on_car |= (
            (np.abs(along) < cars["length"][m][0] / 2 + 0.15)
            & (np.abs(across) < cars["width"][m][0] / 2 + 0.15)
            & (up > CAR_BOTTOM_M - 0.1)
            & (up < CAR_TOP_M + 0.1)
        )
    assert on_car.sum() > 100
    q = truth.field_dsm.apply(pts[on_car])
    above_dsm = q[:, 2] - (sample_raster(hard_store.read_dsm(), hard_store.origin, q[:, :2]) - hard_store.origin[2])
    assert np.nanmedian(above_dsm) > 0.5  # the DSM shows the road under them, not a car


def test_hills_the_drives_gnss_and_dsm_follow(hard_store):
    cfg = hard_cfg()
    terrain = make_terrain(cfg.world, streams(cfg)[8])
    assert terrain is not None
    truth = SimTruth.of(hard_store)
    t, T = truth.world_poses("run_00")
    xy, z = T[:, :2, 3], T[:, 2, 3]
    assert np.ptp(z) > 1.0
    assert np.allclose(z, terrain.height(xy), atol=1e-9)
    # the car stands on the road surface of the drive-epoch mesh
    road, _ = RayCaster(truth.scene("drive")).surface_height_from_above(xy)
    assert np.nanmedian(np.abs(road - z)) < 0.01
    # GNSS heights follow the hills (bias and noise of a few decimetres on top)
    gnss = hard_store.read_gnss("run_00")
    z_true = np.interp(gnss.t, t, z)
    assert np.corrcoef(gnss.xyz_local[:, 2], z_true)[0, 1] > 0.9
    # and the DSM: on the road, the DSM is the terrain height (plus the misregistration's dz)
    q = truth.field_dsm.apply(T[:, :3, 3])
    dsm_z = sample_raster(hard_store.read_dsm(), hard_store.origin, q[:, :2]) - hard_store.origin[2]
    assert np.nanmedian(np.abs(dsm_z - q[:, 2])) < 0.2


def _room_and_drive(speed: float) -> tuple[RayCaster, Drive]:
    """A 60 x 40 m walled yard and a straight drive along x through it at ``speed``."""
    b = MeshBuilder()
    b.quad([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]], C.GROUND, -1, (90, 90, 90), 0.3)
    for centre, size in (((30, 0), (1, 40)), ((-30, 0), (1, 40)), ((0, 20), (60, 1)), ((0, -20), (60, 1))):
        b.box(centre, size, 0.0, 0.0, 6.0, C.WALL, C.ROOF, 0, (120, 120, 120), 0.5)
    t = np.arange(0.0, 3.0, 0.1)
    xyz = np.column_stack([-10.0 + speed * t, np.zeros_like(t), np.zeros_like(t)])
    T = pose_from_xyz_rpy(xyz, np.zeros((len(t), 3)))
    return RayCaster(b.build()), Drive("run", t, T, np.full(len(t), speed))


@pytest.mark.parametrize("speed", [10.0])
def test_raw_spins_are_skewed_by_the_motion_and_odometry_deskew_removes_most(speed):
    caster, drive = _room_and_drive(speed)
    lidar_cfg = LidarConfig(azimuth_resolution_deg=1.0, range_noise_m=0.0)
    T_vl = lidar_mount(lidar_cfg)
    odo = simulate_odometry(drive.t, drive.T_world_vehicle, OdometryConfig(), np.random.default_rng(4))
    k = 10
    T_spin = drive.T_world_vehicle[k] @ T_vl

    def wall_x_error(mode: str) -> tuple[np.ndarray, np.ndarray]:
        cfg = dataclasses.replace(
            load_sim_preset("tiny"), lidar=dataclasses.replace(lidar_cfg, motion_compensation=mode)
        )
        capture = _SpinCapture(LidarSimulator(caster, lidar_cfg), cfg, drive, T_vl, odo.t, odo.T_odom_vehicle, None, [])
        xyz, spin = capture.spin(k, np.random.default_rng(0))
        world = xyz.astype(np.float64) @ T_spin[:3, :3].T + T_spin[:3, 3]
        # returns from the two walls across the motion (x = +-29.5): their x error is the skew
        near = (np.abs(np.abs(world[:, 0]) - 29.5) < 2.0) & (np.abs(world[:, 1]) < 15) & (world[:, 2] > 0.5)
        return (np.abs(world[near, 0]) - 29.5) * np.sign(world[near, 0]), spin.t_offset[near].astype(np.float64)

    exact, _ = wall_x_error("exact")
    raw, t_off = wall_x_error("raw")
    deskewed, _ = wall_x_error("odometry")
    assert np.abs(exact).max() < 0.02  # cast from one pose: on the wall
    # raw: a point measured t_off after the stamp was measured from v * t_off further along x;
    # seen from the stamp's pose both walls come out v * t_off short in x
    late = t_off > 0.01
    assert np.median(-raw[late] / t_off[late]) == pytest.approx(speed, rel=0.05)
    assert np.sqrt(np.mean(raw**2)) > 0.3
    # de-skewed with the noisy odometry, as an import does: millimetres remain
    assert np.sqrt(np.mean(deskewed**2)) < 0.02
