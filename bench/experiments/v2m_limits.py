"""What limits vehicle-to-map: submap range, and the degenerate places' floor (docs/vehicle-to-map.md).

    .venv/bin/python bench/experiments/v2m_limits.py STORE

STORE must hold `graphs/self_consistent/` and simulator truth. Node registrations at each single
submap range are cached in STORE/.v2m_limits_range{R}.pkl. Four parts, each judged against the
truth in the map frame:

1. the floor of any rigid registration: the best rigid 2-D fit of the true misregistration field
   over a submap's non-ground points, against the field at the car, by range cut;
2. range ladders: the first range whose registration is accepted and well constrained, else the
   longest accepted one (as the stage's register_node), then the map-consistent graph;
3. the degenerate registrations against an ideal 3-D target (the aerial-epoch scene mesh sampled,
   moved by the true field) instead of the DSM;
4. the degenerate registrations against the DSM target without walls where the aerial LiDAR says
   vegetation (class 5): do canopy edges bias them?
5. at the degenerate nodes, the true field at the car predicted from the true field at the
   submap's non-ground points: rigid fit, their mean (translation only), an affine fit (strain
   allowed), kriging (Gaussian process with the simulator's 300 m correlation): is the floor of
   part 1 the rigid model's, or the place's?
6. with the stage's ladder (30 m, then 60 m), graph variants not kept: degenerate unaries' covariance
   x2 / x4, tighter gyro odometry, a non-rigidity variance (g·d)² on every unary (d: RMS distance
   of the submap's non-ground points from the car), degenerate nodes re-registered with τ 2 / 3 s.
   Prints the map-consistent graph's RMS and how honest its sigmas are (error / sigma).
"""

from __future__ import annotations

import dataclasses
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import (
    VehicleToMapConfig,
    dsm_target_for,
    map_consistent_graph,
    node_submap,
    register_all,
    register_node,
)
from geoalign.evaluate.metrics import vehicle_frame_errors
from geoalign.evaluate.trajectory_metrics import rms
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report
from geoalign.graph.config import GraphConfig
from geoalign.graph.nodes import rigid_2d_fit
from geoalign.graph.stage import load_self_consistent
from geoalign.io.pointcloud import read_laz
from geoalign.io.store import AERIAL_FILES, DatasetStore
from geoalign.registration import prepare
from geoalign.registration.dsm_target import dsm_surface_points
from geoalign.sim.truth import SimTruth

RANGES = (20.0, 25.0, 30.0, 40.0, 60.0)
LADDERS = ((60.0,), (30.0,), (20.0, 30.0, 60.0), (25.0, 60.0), (30.0, 60.0), (40.0, 60.0), (30.0, 40.0, 60.0))


def show(name: str, t: dict[str, float]) -> None:
    print(
        f"{name:40s} RMS {t['map_consistent_rms_m']:.4f} m {t['map_consistent_rms_deg']:.4f} deg | degenerate "
        f"{t['map_consistent_rms_m_at_degenerate']:.4f} | neighbours {t['map_consistent_rms_m_near_degenerate']:.4f} "
        f"| elsewhere {t['map_consistent_rms_m_elsewhere']:.4f}",
        flush=True,
    )


def horizontal_errors(results, runs, truth) -> np.ndarray:
    """(K,2) along / lateral error of accepted registrations at their node, in the node's frame."""
    ok = [u for u in results if u.accepted]
    T_true = np.array([truth.map_poses_at(runs[u.run].run, runs[u.run].t[[u.node]])[0] for u in ok])
    return vehicle_frame_errors(T_true, np.array([u.T_map_vehicle for u in ok]))[:, :2]


def main(argv: list[str]) -> None:
    root = Path(argv[0])
    # the pose-prior unaries throughout: what this script measured (v2m_field.py compares the field)
    store, gcfg, cfg = DatasetStore.open(root), GraphConfig(), VehicleToMapConfig(unaries="pose")
    sc = load_self_consistent(store, gcfg)
    runs, T_sc = sc.runs, sc.T
    truth = SimTruth.of(store)
    single = {}
    for r_m in RANGES:
        cache = root / f".v2m_limits_range{int(r_m)}.pkl"
        if not cache.is_file():
            cache.write_bytes(pickle.dumps(register_all(store, sc, dataclasses.replace(cfg, submap_ranges_m=(r_m,)))))
        single[r_m] = pickle.loads(cache.read_bytes())
    base = single[60.0]  # judged at the nodes degenerate at 60 m throughout
    degenerate = [u for u in base if u.accepted and u.degenerate]

    print("1. rigid fit of the true field over the submap's non-ground points, vs the field at the car:")
    rng = np.random.default_rng(0)
    sample = [u for u in base if u.accepted and (u.degenerate or rng.random() < 0.25)]
    floor: dict[tuple[bool, float], list[float]] = {}
    for u in sample:
        run = runs[u.run]
        Tw = truth.world_poses_at(run.run, run.t[[u.node]])[0]
        Tm = truth.map_poses_at(run.run, run.t[[u.node]])[0]
        pts = node_submap(store, run.run, run.t, T_sc[u.run], u.node, cfg, 60.0)
        for cut in (15.0, 20.0, 30.0, 40.0, 60.0):
            ng = pts[(pts[:, 2] > 0.5) & (np.linalg.norm(pts[:, :2], axis=1) < cut)]
            if len(ng) < 10:
                continue
            pw = ng @ Tw[:3, :3].T + Tw[:3, 3]
            F = rigid_2d_fit(pw, truth.field_dsm.apply(pw))
            floor.setdefault((u.degenerate, cut), []).append(
                float(np.linalg.norm(F[:2, :2] @ Tw[:2, 3] + F[:2, 3] - Tm[:2, 3]))
            )
    for (deg, cut), e in sorted(floor.items()):
        print(
            f"   {'degenerate' if deg else 'well constrained':16s} points within {cut:4.0f} m: {rms(np.array(e)):.4f} m ({len(e)} nodes)"
        )

    print("2. range ladders, then the map-consistent graph:")
    for ladder in LADDERS:
        picked = []
        for i in range(len(base)):
            tries = [single[r][i] for r in ladder]
            good = [u for u in tries if u.accepted and not u.degenerate]
            picked.append(good[0] if good else ([u for u in tries if u.accepted] or tries)[-1])  # as register_node
        poses, _, _ = map_consistent_graph(sc, picked, gcfg, cfg)
        show(f"   ranges {ladder}", v2m_truth_report(store, runs, T_sc, poses, base, cfg.tau_s))

    print("3./4. the degenerate registrations (60 m) against other targets:")
    c60 = dataclasses.replace(cfg, submap_ranges_m=(60.0,))
    targets = {
        "DSM with walls (as built)": dsm_target_for(store, T_sc, c60),
        "ideal 3-D target": ideal_target(store, truth, T_sc, degenerate, c60),
        "DSM, no walls at vegetation": dsm_without_vegetation_walls(store, T_sc, c60),
    }
    for name, target in targets.items():
        redone = [register_node(store, sc, u.run, u.node, target, c60) for u in degenerate]
        e = horizontal_errors(redone, runs, truth)
        print(
            f"   {name:28s} accepted {len(e)}/{len(redone)}, still degenerate {sum(v.degenerate for v in redone)}: "
            f"along {rms(e[:, 0]):.3f} m, lateral {rms(e[:, 1]):.3f} m, horizontal {rms(np.linalg.norm(e, axis=1)):.3f} m"
        )

    print("5. at degenerate nodes, the field at the car from the true field at the non-ground points:")
    for name, e in field_at_car_oracles(store, runs, T_sc, truth, degenerate, cfg).items():
        print(f"   {name:32s} {rms(np.array(e)):.4f} m ({len(e)} nodes)")

    print("6. graph variants on the stage's ladder:")
    ladder_variants(store, sc, single, base, gcfg, cfg)


def ladder_variants(store, sc, single, base, gcfg: GraphConfig, cfg: VehicleToMapConfig) -> None:
    runs, T_sc = sc.runs, sc.T
    ladder = [
        a if (a.accepted and not a.degenerate) else (b if b.accepted or not a.accepted else a)
        for a, b in zip(single[30.0], single[60.0])
    ]  # as register_node with (30, 60)

    def solve(name: str, results, g: GraphConfig = gcfg, c: VehicleToMapConfig = cfg) -> None:
        poses, sigmas, _ = map_consistent_graph(sc, results, g, c)
        t = v2m_truth_report(store, runs, T_sc, poses, base, c.tau_s, sigmas)
        show(f"   {name} (error/sigma {t['map_consistent_error_over_sigma']:.2f})", t)

    def with_covariance(u, C):
        return dataclasses.replace(u, covariance=C)

    solve("ladder (30, 60) as built", ladder)
    for f in (2.0, 4.0):
        solve(
            f"degenerate unaries' covariance x{f:g}",
            [with_covariance(u, u.covariance * f) if u.degenerate else u for u in ladder],
        )
    for yaw in (0.01, 0.003):
        solve(
            f"gyro odometry {yaw} deg/s",
            ladder,
            dataclasses.replace(gcfg, odometry=dataclasses.replace(gcfg.odometry, yaw_deg_per_s=yaw)),
        )
    distance = []
    for u in ladder:
        run = runs[u.run]
        pts = node_submap(store, run.run, run.t, T_sc[u.run], u.node, cfg, u.range_m)
        ng = pts[pts[:, 2] > 0.5]
        distance.append(float(np.sqrt(np.mean(np.sum(ng[:, :2] ** 2, axis=1)))) if len(ng) else u.range_m)
    for g in (0.001, 0.002):
        out = []
        for u, d in zip(ladder, distance):
            C = u.covariance.copy()
            C[3, 3] += (g * d) ** 2
            C[4, 4] += (g * d) ** 2
            out.append(with_covariance(u, C))
        solve(f"non-rigidity variance g = {g}", out)
    target = dsm_target_for(store, T_sc, cfg)
    for tau in (2.0, 3.0):
        c = dataclasses.replace(cfg, tau_s=tau, submap_ranges_m=(60.0,))
        redone = [register_node(store, sc, u.run, u.node, target, c) if u.degenerate else u for u in ladder]
        solve(f"degenerate re-registered, tau {tau:g} s", [v if v.accepted else u for u, v in zip(ladder, redone)])


def field_at_car_oracles(
    store, runs, T_sc, truth: SimTruth, nodes, cfg: VehicleToMapConfig, length_m: float = 300.0
) -> dict[str, list[float]]:
    """Horizontal error at the car of four predictions of the true field from its values at (up to
    300 of) each submap's non-ground points."""
    rng = np.random.default_rng(0)
    out: dict[str, list[float]] = {"rigid fit": [], "mean (translation only)": [], "affine fit": [], "kriging": []}
    for u in nodes:
        run = runs[u.run]
        Tw = truth.world_poses_at(run.run, run.t[[u.node]])[0]
        car = Tw[:2, 3]
        at_car = truth.field_dsm.displacement(car[None])[0, :2]
        pts = node_submap(store, run.run, run.t, T_sc[u.run], u.node, cfg, 60.0)
        ng = pts[pts[:, 2] > 0.5]
        if len(ng) < 20:
            continue
        pw = ng @ Tw[:3, :3].T + Tw[:3, 3]
        pw = pw[rng.choice(len(pw), min(300, len(pw)), replace=False)]
        xy, E = pw[:, :2], truth.field_dsm.displacement(pw[:, :2])[:, :2]
        F = rigid_2d_fit(pw, truth.field_dsm.apply(pw))
        out["rigid fit"].append(float(np.linalg.norm(F[:2, :2] @ car + F[:2, 3] - car - at_car)))
        out["mean (translation only)"].append(float(np.linalg.norm(E.mean(0) - at_car)))
        coef = np.linalg.lstsq(np.column_stack([np.ones(len(xy)), xy - car]), E, rcond=None)[0]
        out["affine fit"].append(float(np.linalg.norm(coef[0] - at_car)))
        K = np.exp(-np.sum((xy[:, None] - xy[None]) ** 2, -1) / (2 * length_m**2)) + 1e-4 * np.eye(len(xy))
        k = np.exp(-np.sum((xy - car) ** 2, -1) / (2 * length_m**2))
        m = E.mean(0)
        out["kriging"].append(float(np.linalg.norm(m + k @ np.linalg.solve(K, E - m) - at_car)))
    return out


def ideal_target(store: DatasetStore, truth: SimTruth, T_sc, near, cfg: VehicleToMapConfig):
    """The aerial-epoch mesh around the given nodes, sampled at ~6 points/m², moved by the true field."""
    xy = np.array([T_sc[u.run][u.node][:2, 3] for u in near])
    lo, hi = xy.min(0) - cfg.target_margin_m, xy.max(0) + cfg.target_margin_m
    mesh = truth.scene("aerial")
    tri = mesh.vertices[mesh.triangles]
    c = tri.mean(1)
    tri = tri[(c[:, 0] > lo[0]) & (c[:, 0] < hi[0]) & (c[:, 1] > lo[1]) & (c[:, 1] < hi[1])]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(0)
    idx = np.repeat(np.arange(len(tri)), rng.poisson(area * 6.0) + 1)
    u, v = np.sqrt(rng.random(len(idx))), rng.random(len(idx))
    P = (1 - u)[:, None] * tri[idx, 0] + (u * (1 - v))[:, None] * tri[idx, 1] + (u * v)[:, None] * tri[idx, 2]
    return prepare(truth.field_dsm.apply(P), cfg.registration, role="target")


def dsm_without_vegetation_walls(store: DatasetStore, T_sc, cfg: VehicleToMapConfig):
    """The DSM target, without the wall points next to a pixel holding class-5 aerial LiDAR points."""
    from scipy.ndimage import binary_dilation

    origin = store.meta.origin
    xy = np.vstack([T[:, :2, 3] for T in T_sc])
    lo, hi = xy.min(0) - cfg.target_margin_m, xy.max(0) + cfg.target_margin_m
    r = store.read_dsm().crop(lo[0] + origin[0], lo[1] + origin[1], hi[0] + origin[0], hi[1] + origin[1])
    pts, _, extra = read_laz(store.root / AERIAL_FILES["dsm_points"])  # CRS coordinates, as the raster
    veg_pts = pts[extra["classification"] == 5]
    H, W = r.data.shape[1:]
    row, col = (np.floor(a + 0.5).astype(int) for a in r.xy_to_rowcol(veg_pts[:, 0], veg_pts[:, 1]))
    inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
    vegetation = np.zeros((H, W), dtype=bool)
    vegetation[row[inside], col[inside]] = True
    vegetation = binary_dilation(vegetation)
    P = dsm_surface_points(r, origin, None)
    n_surface = int(np.isfinite(r.data[0]).sum())  # surface points come first, then the walls
    walls = P[n_surface:]
    wr, wc = (np.floor(a + 0.5).astype(int) for a in r.xy_to_rowcol(walls[:, 0] + origin[0], walls[:, 1] + origin[1]))
    keep = ~vegetation[np.clip(wr, 0, H - 1), np.clip(wc, 0, W - 1)]
    return prepare(np.vstack([P[:n_surface], walls[keep]]), cfg.registration, role="target")


if __name__ == "__main__":
    main(sys.argv[1:])
