"""Typed configuration: one frozen dataclass per stage, presets in ``geoalign/presets/*.yaml``.

A preset file only lists what differs from the defaults below; unknown keys are an error so a
typo never silently falls back to a default. Library code receives these objects explicitly and
never reads global state.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from typing import TYPE_CHECKING, Any, TypeVar

import yaml

from geoalign.errors import GeoalignError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


@dataclass(frozen=True)
class WorldConfig:
    """The scene: a street grid plus a curved arterial, buildings, trees, poles, cars."""

    blocks_x: int = 4  # street grid: number of blocks along each axis
    blocks_y: int = 3
    block_size_m: float = 110.0  # street-centre to street-centre spacing
    street_width_m: float = 12.0  # kerb to kerb, parking lanes included
    sidewalk_width_m: float = 3.0
    curb_height_m: float = 0.15
    arterial: bool = True  # a curved, feature-poor road around one side of the grid
    arterial_width_m: float = 15.0
    arterial_bulge_m: float = 160.0  # how far the arterial bows away from the grid
    overpass: bool = True
    building_height_m: tuple[float, float] = (4.0, 40.0)
    building_fill: float = 0.8  # probability that a lot holds a building
    park_fraction: float = 0.12  # lots that are parks with trees
    street_tree_spacing_m: float = 14.0
    pole_spacing_m: float = 30.0
    parked_car_probability: float = 0.45  # per parking slot
    grid_rotation_deg: float = 17.0  # the city is not axis-aligned with the map grid
    # aerial-epoch changes against the drive epoch
    moved_car_fraction: float = 0.35
    changed_building_fraction: float = 0.04
    # hills: a smooth random height field the ground, the roads and every object sit on (0: flat)
    hill_sigma_m: float = 0.0  # std of the terrain height over the plane
    hill_wavelength_m: float = 400.0  # typical distance between a hilltop and the next valley, x2


@dataclass(frozen=True)
class AerialConfig:
    """Airborne LiDAR DSM and orthophoto, captured at another epoch than the drives."""

    dsm_resolution_m: float = 0.5
    dsm_point_density_per_m2: float = 4.0
    dsm_sigma_z_m: float = 0.10
    rgb_gsd_m: float = 0.6
    rgb_noise_sigma: float = 6.0  # digital numbers, 0-255 scale
    sun_azimuth_deg: float = 135.0  # clockwise from north (map +y)
    sun_elevation_deg: float = 45.0
    shadow_darkening: float = 0.45  # fraction of direct light that remains in shadow
    margin_m: float = 60.0  # raster extent beyond the road network
    # the DSM raster: False casts one ray per pixel; True grids the airborne points the way an
    # import does (highest return per cell, then the import's small-gap filling)
    dsm_from_points: bool = False
    # no-return areas (dark roofs, water): no airborne points and NaN in the DSM
    dark_roof_fraction: float = 0.0  # buildings whose roof returns nothing
    no_return_patches_per_km2: float = 0.0  # round no-return patches anywhere
    no_return_patch_radius_m: tuple[float, float] = (4.0, 12.0)


@dataclass(frozen=True)
class MisregistrationConfig:
    """Smooth field that shifts the aerial products against the true world."""

    offset_m: tuple[float, float] = (0.6, -0.5)  # constant horizontal part (x east, y north)
    field_sigma_m: float = 0.5  # std of the random smooth part, per horizontal axis
    correlation_length_m: float = 300.0
    rotation_deg: float = 0.03  # rigid rotation about the area centre
    vertical_offset_m: float = 0.15
    vertical_sigma_m: float = 0.05
    rgb_extra_sigma_m: float = 0.35  # RGB's own extra field against the DSM
    rgb_extra_offset_m: tuple[float, float] = (-0.25, 0.2)
    grid_spacing_m: float = 8.0  # sampling of the stored field
    # a datum shift: constant, on top of everything above (map realisations differ by ~1-2 m)
    datum_shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fixed part, x, y, z
    datum_shift_random_m: tuple[float, float] = (0.0, 0.0)  # plus this horizontal size, random direction
    # seams: per-tile and per-flight-strip constant offsets (map-frame areas), size uniform in the
    # range, random direction; tile_size_m / strip_width_m 0 turn them off
    tile_size_m: float = 0.0  # square tiles on the map CRS's grid
    tile_offset_m: tuple[float, float] = (0.0, 0.0)
    strip_width_m: float = 0.0  # parallel flight strips
    strip_azimuth_deg: float = 0.0  # flight direction, clockwise from north
    strip_offset_m: tuple[float, float] = (0.0, 0.0)
    seam_offset_sigma_z_m: float = 0.0  # vertical std of each tile's and strip's offset


@dataclass(frozen=True)
class DriveConfig:
    runs: int = 3
    run_length_m: float = 1500.0
    street_speed_mps: float = 10.0
    arterial_speed_mps: float = 15.0
    max_lateral_accel_mps2: float = 2.0
    max_accel_mps2: float = 1.5
    stop_probability: float = 0.15  # per intersection: a stop at a traffic light
    stop_duration_s: tuple[float, float] = (2.0, 8.0)
    lane_offset_m: float = 2.0  # right of the centre line on streets
    arterial_lane_offset_m: float = 2.0
    pose_rate_hz: float = 10.0
    # moving traffic in the drive epoch (seen by the car's LiDAR, never in the aerial data)
    traffic_per_km: float = 0.0  # other cars per km of road network
    traffic_speed_factor: tuple[float, float] = (0.5, 1.0)  # of the road's speed limit


@dataclass(frozen=True)
class GnssConfig:
    """Post-processed GNSS: Gauss-Markov bias + white noise + multipath + dropouts."""

    rate_hz: float = 10.0
    bias_sigma_m: tuple[float, float, float] = (0.5, 0.5, 0.8)  # stationary std, east/north/up
    bias_time_constant_s: float = 300.0
    white_sigma_m: tuple[float, float, float] = (0.03, 0.03, 0.06)
    multipath_sigma_m: float = 1.5  # extra error during a burst, horizontal
    multipath_time_constant_s: float = 3.0
    multipath_sky_block_threshold: float = 0.4  # fraction of the sky mask blocked
    multipath_burst_rate_hz: float = 0.1  # bursts start at this rate where blocked
    multipath_burst_duration_s: tuple[float, float] = (2.0, 10.0)
    reported_sigma_factor: float = 0.5  # reported sigma = factor * true white+multipath sigma
    reported_sigma_floor_m: float = 0.02


@dataclass(frozen=True)
class OdometryConfig:
    """Wheel/IMU odometry increments with scale and yaw-rate bias."""

    scale_error_sigma: float = 0.005  # per-run scale factor = 1 + N(0, sigma)
    yaw_rate_bias_sigma_dps: float = 0.02  # per-run constant yaw-rate bias, deg/s
    translation_noise_m_per_sqrt_m: float = 0.002  # random walk per sqrt(distance)
    yaw_noise_deg_per_sqrt_s: float = 0.005
    roll_pitch_noise_deg: float = 0.01  # per step, white (tilt is observed by the IMU)
    z_noise_m_per_sqrt_m: float = 0.002


@dataclass(frozen=True)
class LidarConfig:
    """A Hesai Pandar40P-like spinning LiDAR."""

    rate_hz: float = 10.0
    azimuth_resolution_deg: float = 0.2
    max_range_m: float = 200.0
    min_range_m: float = 0.3
    range_noise_m: float = 0.02
    mount_xyz_m: tuple[float, float, float] = (1.2, 0.0, 1.9)  # T_vehicle_lidar translation
    mount_rpy_deg: tuple[float, float, float] = (0.4, -0.6, 1.0)  # small, known mounting rotation
    spin_every: int = 1  # keep every n-th spin of the 10 Hz stream (1: all)
    # "exact": every spin cast from one pose (motion-compensated); "raw": each ray from the pose
    # at its firing time, points in the sensor frame of that time (a raw log); "odometry": raw,
    # then de-skewed with the simulated (noisy) odometry as an import does
    motion_compensation: str = "exact"


@dataclass(frozen=True)
class SimConfig:
    name: str = "custom"
    seed: int = 0
    crs: str = "EPSG:32632"  # UTM 32N
    origin_en: tuple[float, float] = (691000.0, 5334000.0)  # map coordinates of world (0, 0)
    origin_height_m: float = 520.0
    eval_fraction: float = 0.10  # geographic hold-out, one contiguous region
    world: WorldConfig = field(default_factory=WorldConfig)
    aerial: AerialConfig = field(default_factory=AerialConfig)
    misregistration: MisregistrationConfig = field(default_factory=MisregistrationConfig)
    drives: DriveConfig = field(default_factory=DriveConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)


def from_dict(cls: type[T], data: dict[str, Any] | None, where: str = "", base: T | None = None) -> T:
    """Build a (nested) frozen dataclass from a dict over ``base`` (default: the class defaults),
    rejecting unknown keys. A nested section starts from ``base``'s value of it, so a field whose
    default differs from its class's defaults (e.g. a stage's own registration settings) keeps it."""
    if data is not None and not isinstance(data, dict):
        raise GeoalignError(f"{where or cls.__name__}: expected a mapping of keys, got {type(data).__name__}")
    data = dict(data or {})
    base = base if base is not None else cls()
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise GeoalignError(f"unknown config key(s) {unknown} in {where or cls.__name__}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        default = getattr(base, name)
        if dataclasses.is_dataclass(default) and not isinstance(default, type):
            kwargs[name] = from_dict(type(default), value, f"{where}.{name}".lstrip("."), base=default)
        elif isinstance(default, tuple) and isinstance(value, list):
            kwargs[name] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        else:
            kwargs[name] = coerce_scalar(value, default, f"{where}.{name}".lstrip("."))
    return dataclasses.replace(base, **kwargs)


def coerce_scalar(value: Any, default: Any, where: str) -> Any:
    """``value`` as the type of a numeric or boolean ``default``; anything else unchanged.

    YAML 1.1 reads ``2e-3`` (no dot) as a string: a number written so is taken as the number;
    a value that is no number where one is expected is a GeoalignError naming the key."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise GeoalignError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, (int, float)) and not isinstance(value, bool):
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise GeoalignError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, (int, float)):
            if isinstance(default, int) and not float(value).is_integer():
                raise GeoalignError(f"{where}: expected a whole number, got {value!r}")
            return type(default)(value)
        raise GeoalignError(f"{where}: expected a number, got {value!r}")
    return value


def to_dict(obj: Any) -> dict[str, Any]:
    """A plain, YAML-friendly dict of a config dataclass (tuples become lists)."""

    def plain(v: Any) -> Any:
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v.item() if hasattr(v, "item") and hasattr(v, "dtype") else v  # numpy scalars: Python numbers

    return plain(dataclasses.asdict(obj))


PRESETS = ("tiny", "demo", "city")
VARIANTS = ("default", "hard")  # "hard": sim_hard.yaml over the preset (docs/simulator.md)


def load_sim_preset(name: str, seed: int | None = None, variant: str = "default") -> SimConfig:
    """The simulator preset ``name`` (tiny, demo, city), optionally with another seed; ``variant``
    "hard" lays ``sim_hard.yaml`` over it (datum shift, seams, sparse airborne LiDAR with holes,
    changed parked cars, traffic, hills, raw spins) and names the world ``<name>-hard``."""
    if name not in PRESETS:
        raise GeoalignError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    if variant not in VARIANTS:
        raise GeoalignError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    text = resources.files("geoalign.presets").joinpath(f"sim_{name}.yaml").read_text()
    data = yaml.safe_load(text) or {}
    data["name"] = name
    if seed is not None:
        data["seed"] = int(seed)
    cfg = from_dict(SimConfig, data, f"preset {name}")
    if variant == "default":
        return cfg
    overlay = yaml.safe_load(resources.files("geoalign.presets").joinpath(f"sim_{variant}.yaml").read_text()) or {}
    overlay["name"] = f"{name}-{variant}"
    return from_dict(SimConfig, overlay, f"variant {variant}", base=cfg)
