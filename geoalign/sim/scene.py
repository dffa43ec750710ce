"""The synthetic city: streets, paint, kerbs, buildings, trees, poles, cars and an overpass.

One mesh holds every object of both epochs; the objects table says which epoch (the drives or
the aerial survey) each object exists in, so moved cars and changed buildings are exact truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoalign.config import WorldConfig
from geoalign.geometry import arc_length, rotz
from geoalign.sim.mesh import MeshBuilder, SceneMesh
from geoalign.sim.mesh import SurfaceClass as C
from geoalign.sim.roads import RoadNetwork, arterial_city_polyline, grid_node_city_xy

ASPHALT = ((68, 68, 72), 0.10)
PAINT = ((235, 235, 225), 0.80)
CONCRETE = ((165, 162, 155), 0.35)
GRASS = ((88, 118, 62), 0.45)
BARK = ((90, 70, 50), 0.30)
LEAVES = ((52, 96, 44), 0.50)
METAL = ((140, 140, 145), 0.60)
KINDS = ("building", "tree", "pole", "car", "overpass")


@dataclass(frozen=True)
class SceneObject:
    id: int
    kind: str
    x: float  # world frame centre
    y: float
    yaw: float
    length: float
    width: float
    height: float  # top above ground (roof height for buildings, deck top for the overpass)
    in_drive: bool
    in_aerial: bool


@dataclass(frozen=True)
class Scene:
    mesh: SceneMesh  # both epochs
    objects: tuple[SceneObject, ...]

    def epoch_mesh(self, epoch: str) -> SceneMesh:
        """The mesh as it stood at ``epoch`` ("drive" or "aerial")."""
        present = np.array([o.in_drive if epoch == "drive" else o.in_aerial for o in self.objects])
        keep = (self.mesh.tri_object < 0) | present[np.maximum(self.mesh.tri_object, 0)]
        return self.mesh.subset(keep)

    def object_columns(self) -> dict[str, np.ndarray]:
        cols = {k: np.array([getattr(o, k) for o in self.objects]) for k in SceneObject.__dataclass_fields__}
        cols["kind"] = np.array([KINDS.index(o.kind) for o in self.objects], dtype=np.int8)
        return cols


class _CityBuilder:
    """Builds everything in the city frame; ``finish`` rotates into the world frame."""

    def __init__(self, cfg: WorldConfig, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        self.mesh = MeshBuilder()
        self.objects: list[dict] = []

    def new_object(self, kind, x, y, yaw, length, width, height, in_drive=True, in_aerial=True) -> int:
        self.objects.append(
            dict(
                kind=kind,
                x=x,
                y=y,
                yaw=yaw,
                length=length,
                width=width,
                height=height,
                in_drive=in_drive,
                in_aerial=in_aerial,
            )
        )
        return len(self.objects) - 1

    def finish(self, rotation: float) -> Scene:
        mesh = self.mesh.build()
        R = rotz(rotation)
        v = mesh.vertices.copy()
        v[:, :2] = v[:, :2] @ R.T
        mesh = SceneMesh(v, mesh.triangles, mesh.tri_class, mesh.tri_object, mesh.tri_albedo, mesh.tri_reflectivity)
        objs = []
        for i, o in enumerate(self.objects):
            xy = R @ np.array([o["x"], o["y"]])
            objs.append(
                SceneObject(
                    i,
                    o["kind"],
                    float(xy[0]),
                    float(xy[1]),
                    float(o["yaw"] + rotation),
                    float(o["length"]),
                    float(o["width"]),
                    float(o["height"]),
                    bool(o["in_drive"]),
                    bool(o["in_aerial"]),
                )
            )
        return Scene(mesh, tuple(objs))


def build_scene(cfg: WorldConfig, roads: RoadNetwork, rng: np.random.Generator) -> Scene:
    b = _CityBuilder(cfg, rng)
    lo = np.array(roads.bounds(margin=150.0))
    _ground(b, lo)
    _streets(b)
    if cfg.arterial:
        _arterial(b)
    _blocks(b)
    return b.finish(roads.rotation_rad)


def _ground(b: _CityBuilder, bounds: np.ndarray) -> None:
    # generous square in the city frame so that the rotated world extent is covered
    r = float(np.abs(bounds).max()) * 1.5
    b.mesh.quad([[-r, -r, -0.05], [r, -r, -0.05], [r, r, -0.05], [-r, r, -0.05]], C.GROUND, -1, *GRASS)


def _streets(b: _CityBuilder) -> None:
    cfg = b.cfg
    half = cfg.street_width_m / 2
    inner = half + cfg.sidewalk_width_m
    for i in range(cfg.blocks_x + 1):
        for j in range(cfg.blocks_y + 1):
            p = grid_node_city_xy(cfg, i, j)
            for di, dj in ((1, 0), (0, 1)):
                if i + di > cfg.blocks_x or j + dj > cfg.blocks_y:
                    continue
                q = grid_node_city_xy(cfg, i + di, j + dj)
                _street_segment(b, p, q, half, inner)


def _street_segment(b: _CityBuilder, p: np.ndarray, q: np.ndarray, half: float, inner: float) -> None:
    cfg = b.cfg
    d = (q - p) / np.linalg.norm(q - p)
    n = np.array([-d[1], d[0]])
    yaw = float(np.arctan2(d[1], d[0]))
    length = float(np.linalg.norm(q - p))
    # road surface runs through the intersection squares; everything else stops short of them
    b.mesh.strip(np.vstack([p - d * half, q + d * half]), cfg.street_width_m, 0.0, C.ROAD, -1, *ASPHALT)
    s0, s1 = inner, length - inner
    mid = p + d * (s0 + s1) / 2
    for side in (-1, 1):
        centre = mid + n * side * (half + cfg.sidewalk_width_m / 2)
        b.mesh.box(
            centre, (s1 - s0, cfg.sidewalk_width_m), yaw, -0.05, cfg.curb_height_m, C.CURB, C.SIDEWALK, -1, *CONCRETE
        )
    for s in np.arange(s0 + 2.0, s1 - 3.0, 9.0):  # dashed centre line: 3 m dash, 6 m gap
        _paint(b, p + d * s, p + d * (s + 3.0), 0.15)
    for s_cross in (s0 - 4.0, s1 + 1.0):  # zebra crossings at both ends
        for off in np.arange(-half + 0.7, half - 0.5, 1.0):
            a = p + d * s_cross + n * off
            _paint(b, a, a + d * 3.0, 0.5)
    _street_furniture(b, p, d, n, s0, s1, half)
    _parked_cars(b, p, d, n, s0, s1, half, yaw)


def _paint(b: _CityBuilder, a: np.ndarray, c: np.ndarray, width: float) -> None:
    b.mesh.strip(np.vstack([a, c]), width, 0.004, C.LANE_PAINT, -1, *PAINT)


def _street_furniture(b, p, d, n, s0, s1, half) -> None:
    cfg, rng = b.cfg, b.rng
    for side in (-1, 1):
        for s in np.arange(s0 + 5.0, s1 - 4.0, cfg.street_tree_spacing_m):
            if rng.random() < 0.25:
                continue  # gaps in the tree rows
            xy = p + d * (s + rng.uniform(-1.5, 1.5)) + n * side * (half + cfg.sidewalk_width_m * 0.6)
            _tree(b, xy, rng.uniform(2.2, 4.0), rng.uniform(2.5, 3.8), base_z=cfg.curb_height_m)
        for s in np.arange(s0 + 12.0, s1 - 2.0, cfg.pole_spacing_m):
            xy = p + d * s + n * side * (half + 0.4)
            oid = b.new_object("pole", xy[0], xy[1], 0.0, 0.24, 0.24, 7.0)
            b.mesh.cylinder(xy, 0.12, cfg.curb_height_m, 7.0, C.POLE, oid, *METAL, sides=6)


def _tree(b: _CityBuilder, xy, trunk_h: float, crown_r: float, base_z: float = 0.0) -> None:
    rng = b.rng
    top = base_z + trunk_h + 1.6 * crown_r
    oid = b.new_object("tree", xy[0], xy[1], 0.0, 2 * crown_r, 2 * crown_r, top)
    b.mesh.cylinder(xy, rng.uniform(0.15, 0.3), base_z, base_z + trunk_h + 0.8 * crown_r, C.TRUNK, oid, *BARK)
    green = np.clip(np.array(LEAVES[0]) * rng.uniform(0.8, 1.2, 3), 0, 255)
    b.mesh.ellipsoid(
        (xy[0], xy[1], base_z + trunk_h + 0.8 * crown_r),
        (crown_r, crown_r, 0.8 * crown_r),
        C.CANOPY,
        oid,
        green,
        LEAVES[1],
    )


def _parked_cars(b, p, d, n, s0, s1, half, yaw) -> None:
    cfg, rng = b.cfg, b.rng
    for side in (-1, 1):
        for s in np.arange(s0 + 3.0, s1 - 3.0, 6.5):
            drive = rng.random() < cfg.parked_car_probability
            aerial = rng.random() < cfg.parked_car_probability if rng.random() < cfg.moved_car_fraction else drive
            if not (drive or aerial):
                continue
            xy = p + d * s + n * side * (half - 1.2)
            _car(b, xy, yaw, drive, aerial)


def _car(b: _CityBuilder, xy, yaw: float, in_drive: bool, in_aerial: bool) -> None:
    rng = b.rng
    length, width = rng.uniform(4.0, 4.9), rng.uniform(1.7, 1.9)
    oid = b.new_object("car", xy[0], xy[1], yaw, length, width, 1.5, in_drive, in_aerial)
    paint = tuple(int(c) for c in rng.integers(20, 235, 3))
    refl = float(rng.uniform(0.2, 0.7))
    b.mesh.box(xy, (length, width), yaw, 0.25, 0.95, C.CAR, C.CAR, oid, paint, refl)
    cabin = np.asarray(xy) - 0.2 * np.array([np.cos(yaw), np.sin(yaw)])
    b.mesh.box(cabin, (0.55 * length, 0.92 * width), yaw, 0.95, 1.5, C.CAR, C.CAR, oid, paint, refl)


def _blocks(b: _CityBuilder) -> None:
    cfg = b.cfg
    inner = cfg.street_width_m / 2 + cfg.sidewalk_width_m
    for i in range(cfg.blocks_x):
        for j in range(cfg.blocks_y):
            lo = grid_node_city_xy(cfg, i, j) + inner
            hi = grid_node_city_xy(cfg, i + 1, j + 1) - inner
            shade = np.clip(np.array(GRASS[0]) * b.rng.uniform(0.8, 1.25), 0, 255)
            b.mesh.quad(
                [[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0], [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]],
                C.GROUND,
                -1,
                shade,
                GRASS[1],
            )
            _lots(
                b,
                lo,
                hi,
                centrality=1.0 - np.hypot(*(lo + hi) / 2) / (cfg.block_size_m * max(cfg.blocks_x, cfg.blocks_y)),
            )


def _lots(b: _CityBuilder, lo: np.ndarray, hi: np.ndarray, centrality: float) -> None:
    cfg, rng = b.cfg, b.rng
    cols, rows = int(rng.integers(2, 4)), 2
    xs, ys = np.linspace(lo[0], hi[0], cols + 1), np.linspace(lo[1], hi[1], rows + 1)
    for c in range(cols):
        for r in range(rows):
            l0, l1 = np.array([xs[c], ys[r]]), np.array([xs[c + 1], ys[r + 1]])
            u = rng.random()
            if u < cfg.park_fraction:
                for _ in range(int(rng.integers(3, 8))):
                    _tree(b, rng.uniform(l0 + 3, l1 - 3), rng.uniform(2.0, 3.5), rng.uniform(2.5, 4.5))
            elif u < cfg.park_fraction + cfg.building_fill:
                _building(b, l0, l1, centrality)


def _building(b: _CityBuilder, l0: np.ndarray, l1: np.ndarray, centrality: float) -> None:
    cfg, rng = b.cfg, b.rng
    hmin, hmax = cfg.building_height_m
    # taller towards the centre: log-uniform, skewed by centrality in [0, 1]
    u = rng.random() ** (1.5 - max(0.0, min(1.0, centrality)))
    height = float(np.exp(np.log(hmin) + u * (np.log(hmax) - np.log(hmin))))
    setback = rng.uniform(1.0, 5.0, 4)
    a, c = l0 + setback[:2], l1 - setback[2:]
    if np.any(c - a < 6.0):
        return
    change = rng.random() < cfg.changed_building_fraction
    mode = rng.choice(["demolished", "new", "taller"]) if change else "same"
    roof = tuple(
        int(v) for v in rng.choice([[150, 150, 150], [170, 95, 75], [120, 105, 95], [200, 200, 195], [95, 95, 100]])
    )
    parts = [(a, c)]
    if rng.random() < 0.35:  # L-shape: cut one quadrant back by a second, lower wing
        mid = (a + c) / 2
        parts = [(a, np.array([mid[0], c[1]])), (np.array([mid[0], a[1]]), np.array([c[0], mid[1]]))]
    for k, (p0, p1) in enumerate(parts):
        h = height if k == 0 else max(hmin, height * rng.uniform(0.4, 0.9))
        versions = {
            "same": [(h, True, True)],
            "demolished": [(h, True, False)],
            "new": [(h, False, True)],
            "taller": [(h, True, False), (h + rng.uniform(4.0, 10.0), False, True)],
        }[mode]
        for hv, in_drive, in_aerial in versions:
            centre, size = (p0 + p1) / 2, p1 - p0
            oid = b.new_object("building", centre[0], centre[1], 0.0, size[0], size[1], hv, in_drive, in_aerial)
            wall = tuple(int(v) for v in np.array(roof) * 0.8)
            b.mesh.box(centre, size, 0.0, 0.0, hv, C.WALL, C.ROOF, oid, wall, 0.5, top_albedo=roof)


def _arterial(b: _CityBuilder) -> None:
    """Wide road through open land: solid lines only (few longitudinal features), an overpass."""
    cfg, rng = b.cfg, b.rng
    line = arterial_city_polyline(cfg)
    w = cfg.arterial_width_m
    b.mesh.strip(line, w, 0.0, C.ROAD, -1, *ASPHALT)
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    for off in (-(w / 2 - 0.4), -0.15, 0.15, w / 2 - 0.4):  # edge lines and a solid double centre line
        b.mesh.strip(line + normal * off, 0.15, 0.004, C.LANE_PAINT, -1, *PAINT)
    s = arc_length(line)
    for sk in np.arange(60.0, s[-1] - 60.0, 90.0):  # sparse trees well away from the road
        k = int(np.searchsorted(s, sk))
        side = rng.choice([-1, 1])
        _tree(
            b,
            line[k] + normal[k] * side * rng.uniform(w / 2 + 12, w / 2 + 25),
            rng.uniform(2.5, 4),
            rng.uniform(3, 4.5),
        )
    if cfg.overpass:
        k = int(np.searchsorted(s, 0.3 * s[-1]))
        _overpass(b, line[k], tangent[k], normal[k], w)


def _overpass(b: _CityBuilder, centre, tangent, normal, road_width: float) -> None:
    """A 30 m wide deck crossing the arterial at 6 m: seen from the car, hiding the road from above."""
    span, deck_w, z0, z1 = road_width + 30.0, 30.0, 5.5, 6.6
    yaw = float(np.arctan2(normal[1], normal[0]))  # the deck runs across the arterial
    oid = b.new_object("overpass", centre[0], centre[1], yaw, span, deck_w, z1)
    b.mesh.box(centre, (span, deck_w), yaw, z0, z1, C.OVERPASS, C.OVERPASS, oid, (110, 110, 112), 0.3)
    corners = _rect(centre, span, deck_w, yaw)
    b.mesh.add(np.column_stack([corners, np.full(4, z0)]), [[0, 2, 1], [0, 3, 2]], C.OVERPASS, oid, (90, 90, 92), 0.3)
    for side in (-1, 1):  # abutment walls either side, and piers beside the carriageway
        b.mesh.box(
            centre + normal * side * (span / 2 + 4.0),
            (8.0, deck_w),
            yaw,
            0.0,
            z1,
            C.OVERPASS,
            C.OVERPASS,
            oid,
            (150, 148, 140),
            0.35,
        )
        for t in (-deck_w / 3, 0.0, deck_w / 3):
            b.mesh.cylinder(
                centre + normal * side * (road_width / 2 + 2.5) + tangent * t,
                0.6,
                0.0,
                z0,
                C.OVERPASS,
                oid,
                (150, 148, 140),
                0.35,
            )


def _rect(centre, length, width, yaw) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array(
        [[-length / 2, -width / 2], [length / 2, -width / 2], [length / 2, width / 2], [-length / 2, width / 2]]
    )
    return local @ np.array([[c, s], [-s, c]]) + centre
