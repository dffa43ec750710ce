"""Simulator speed: Embree ray casting and full Pandar40P spins on a small city-like mesh.

Run: ``python bench/bench_sim.py``. Prints a table and one JSON line. Numbers are medians over
repetitions; the Open3D row (when open3d is importable) is a peer measured in the same run, so
compare the ratio, not the absolute figure (these machines' throughput varies).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

# a plain checkout (no `pip install -e .`) should still run this script
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoalign.config import LidarConfig  # noqa: E402
from geoalign.geometry import pose_from_xyz_rpy  # noqa: E402
from geoalign.sim.lidar import LidarSimulator, spin_ray_directions  # noqa: E402
from geoalign.sim.mesh import MeshBuilder, SceneMesh, SurfaceClass  # noqa: E402
from geoalign.sim.raycast import RayCaster  # noqa: E402

BLOCK_M = 80.0  # street-centre spacing of the benchmark city
N_BLOCKS = 5
STREET_M = 14.0


def build_city_mesh(seed: int = 0) -> SceneMesh:
    """Ground, streets with lane paint, ~300 buildings, ~300 trees, poles: about 20k triangles."""
    rng = np.random.default_rng(seed)
    b = MeshBuilder()
    half = N_BLOCKS * BLOCK_M / 2 + 100.0
    b.quad(
        [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]],
        SurfaceClass.GROUND,
        -1,
        (90, 110, 70),
        0.25,
    )
    streets = (np.arange(N_BLOCKS + 1) - N_BLOCKS / 2) * BLOCK_M
    for s in streets:  # roads slightly above ground, paint slightly above roads
        for line in ([[-half, s], [half, s]], [[s, -half], [s, half]]):
            b.strip(line, STREET_M, 0.02, SurfaceClass.ROAD, -1, (60, 60, 60), 0.1)
            b.strip(line, 0.15, 0.03, SurfaceClass.LANE_PAINT, -1, (230, 230, 230), 0.8)
    obj = 0
    block_lo = streets[:-1] + STREET_M / 2 + 4.0  # 4 m sidewalk / front yard
    inner = BLOCK_M - STREET_M - 8.0
    for bx in block_lo:
        for by in block_lo:
            for _ in range(12):  # 25 blocks x 12 = 300 buildings
                size = rng.uniform(6.0, 18.0, 2)
                c = np.array([bx, by]) + rng.uniform(size / 2, inner - size / 2)
                b.box(
                    c,
                    size,
                    rng.uniform(-0.1, 0.1),
                    0.0,
                    rng.uniform(4.0, 40.0),
                    SurfaceClass.WALL,
                    SurfaceClass.ROOF,
                    obj,
                    (170, 160, 150),
                    0.5,
                )
                obj += 1
    along = rng.uniform(-half + 20, half - 20, 450)
    which = rng.integers(0, len(streets), 450)
    side = rng.choice([-1.0, 1.0], 450) * (STREET_M / 2 + 1.5)
    for k in range(450):
        p = np.array([along[k], streets[which[k]] + side[k]])
        if k % 2:
            p = p[::-1]  # half on the x streets, half on the y streets
        if k < 300:  # trees: trunk + canopy
            h = rng.uniform(3.0, 6.0)
            b.cylinder(p, 0.2, 0.0, h, SurfaceClass.TRUNK, obj, (90, 70, 50), 0.3, sides=6)
            r = rng.uniform(2.0, 4.0)
            b.ellipsoid(
                (p[0], p[1], h + r * 0.6),
                (r, r, r * 0.8),
                SurfaceClass.CANOPY,
                obj,
                (60, 120, 50),
                0.4,
                n_lat=3,
                n_lon=6,
            )
        else:  # poles
            b.cylinder(p, 0.12, 0.0, rng.uniform(6.0, 9.0), SurfaceClass.POLE, obj, (140, 140, 140), 0.6, sides=6)
        obj += 1
    return b.build()


def street_poses(n: int, seed: int = 1) -> np.ndarray:
    """``n`` sensor poses T_world_lidar (n,4,4) at 1.9 m on street centre lines, random heading."""
    rng = np.random.default_rng(seed)
    streets = (np.arange(N_BLOCKS + 1) - N_BLOCKS / 2) * BLOCK_M
    a = rng.uniform(streets[0], streets[-1], n)
    s = streets[rng.integers(0, len(streets), n)]
    xy = np.where(rng.random(n)[:, None] < 0.5, np.column_stack([a, s]), np.column_stack([s, a]))
    xyz = np.column_stack([xy, np.full(n, 1.9)])
    rpy = np.column_stack([rng.normal(0, 0.01, n), rng.normal(0, 0.01, n), rng.uniform(-np.pi, np.pi, n)])
    return pose_from_xyz_rpy(xyz, rpy)


def _median_time(fn: Callable[[int], Any], reps: int) -> float:
    fn(0)  # warm-up: first-touch allocations, Embree's lazy build
    times = []
    for i in range(reps):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _spin_rays(cfg: LidarConfig, poses: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    dirs = spin_ray_directions(cfg)[0]
    return [
        (np.broadcast_to(T[:3, 3], dirs.shape).astype(np.float32), (dirs @ T[:3, :3].T).astype(np.float32))
        for T in poses
    ]


def bench_caster(caster: RayCaster, poses: np.ndarray, cfg: LidarConfig, reps: int = 30) -> dict[str, Any]:
    """Rays per second of RayCaster.cast for whole spins (rays prepared outside the timing)."""
    rays = _spin_rays(cfg, poses)
    n = len(rays[0][0])
    t = _median_time(lambda i: caster.cast(*rays[i % len(rays)], max_distance=cfg.max_range_m), reps)
    hit = np.mean([caster.cast(o, d, cfg.max_range_m).hit.mean() for o, d in rays])
    # the bare embreex call, to show what the RayCaster wrapper (dtype casts, masking) costs
    scene = caster.scene
    t_raw = _median_time(lambda i: scene.run(*rays[i % len(rays)], output=1), reps)
    return {
        "rays_per_spin": n,
        "median_s": t,
        "rays_per_s": n / t,
        "hit_fraction": float(hit),
        "raw_embreex_rays_per_s": n / t_raw,
    }


def bench_lidar(sim: LidarSimulator, poses: np.ndarray, reps: int = 30) -> dict[str, Any]:
    """End-to-end LidarSimulator.scan spins per second (cast, noise, intensity, output arrays)."""
    rng = np.random.default_rng(0)
    t = _median_time(lambda i: sim.scan(poses[i % len(poses)], rng), reps)
    points = np.mean([len(sim.scan(T, rng)) for T in poses])
    return {"median_s": t, "spins_per_s": 1.0 / t, "points_per_spin": float(points)}


def bench_open3d(mesh: SceneMesh, poses: np.ndarray, cfg: LidarConfig, reps: int = 30) -> dict[str, Any] | None:
    """The same spins through Open3D's RaycastingScene, or None when open3d is not importable."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
    )
    rays = [o3d.core.Tensor(np.hstack([o, d])) for o, d in _spin_rays(cfg, poses)]

    def cast(i: int) -> None:
        ans = scene.cast_rays(rays[i % len(rays)])
        ans["t_hit"].numpy(), ans["primitive_ids"].numpy()  # include the copy back, as RayCaster does

    t = _median_time(cast, reps)
    n = int(rays[0].shape[0])
    return {"median_s": t, "rays_per_s": n / t, "version": o3d.__version__}


def bench_tiny_preset() -> dict[str, Any]:
    """The whole simulator on the ``tiny`` preset: wall time and spins per second end to end."""
    import tempfile

    from geoalign.config import load_sim_preset
    from geoalign.sim.world import simulate

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = simulate(load_sim_preset("tiny"), Path(tmp) / "tiny")
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "spins": summary.spins, "spins_per_s": summary.spins / wall, "km": summary.length_km}


def _print_table(rows: list[tuple[str, str, str]]) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        for name, value, note in rows:
            print(f"{name:<38} {value:>14}  {note}")
        return
    table = Table(title="geoalign simulator benchmark")
    for col, justify in (("measurement", "left"), ("value", "right"), ("note", "left")):
        table.add_column(col, justify=justify)
    for row in rows:
        table.add_row(*row)
    Console().print(table)


def main() -> None:
    t_start = time.perf_counter()
    cfg = LidarConfig()
    mesh = build_city_mesh()
    t0 = time.perf_counter()
    caster = RayCaster(mesh)
    t_build = time.perf_counter() - t0
    sim = LidarSimulator(caster, cfg)
    poses = street_poses(10)

    caster_res = bench_caster(caster, poses, cfg)
    lidar_res = bench_lidar(sim, poses)
    o3d_res = bench_open3d(mesh, poses, cfg)
    tiny_res = bench_tiny_preset()

    rows = [
        ("mesh triangles", f"{mesh.n_triangles:,}", f"RayCaster build {t_build * 1e3:.1f} ms"),
        (
            "RayCaster.cast rays/s",
            f"{caster_res['rays_per_s'] / 1e6:.2f} M",
            f"{caster_res['rays_per_spin']:,} rays/spin, {caster_res['hit_fraction']:.0%} hit",
        ),
        (
            "embreex scene.run rays/s (raw)",
            f"{caster_res['raw_embreex_rays_per_s'] / 1e6:.2f} M",
            "no wrapper conversions",
        ),
        (
            "LidarSimulator.scan spins/s",
            f"{lidar_res['spins_per_s']:.1f}",
            f"{lidar_res['median_s'] * 1e3:.1f} ms/spin, {lidar_res['points_per_spin']:,.0f} pts",
        ),
        (
            "simulate --preset tiny",
            f"{tiny_res['wall_s']:.1f} s",
            f"{tiny_res['spins']} spins ({tiny_res['spins_per_s']:.0f} spins/s end to end incl. aerial + writing)",
        ),
    ]
    if o3d_res is None:
        rows.append(("Open3D RaycastingScene rays/s", "-", "open3d is not installed (peer skipped)"))
    else:
        ratio = caster_res["rays_per_s"] / o3d_res["rays_per_s"]
        rows.append(
            (
                "Open3D RaycastingScene rays/s",
                f"{o3d_res['rays_per_s'] / 1e6:.2f} M",
                f"open3d {o3d_res['version']}; embreex/open3d = {ratio:.2f}",
            )
        )
    _print_table(rows)
    if o3d_res is None:
        print("open3d is not installed: no peer ratio in this run")

    record = {
        "bench": "sim",
        "cpu_count": os.cpu_count(),
        "triangles": mesh.n_triangles,
        "caster": caster_res,
        "lidar": lidar_res,
        "open3d": o3d_res,
        "tiny_preset": tiny_res,
        "embreex_over_open3d": None if o3d_res is None else caster_res["rays_per_s"] / o3d_res["rays_per_s"],
        "total_s": time.perf_counter() - t_start,
    }
    print(json.dumps(record))


if __name__ == "__main__":
    main()
