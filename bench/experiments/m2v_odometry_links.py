"""Does the drive's odometry carry map-to-vehicle's correction across the tiles that cannot
measure it (docs/notes/map-to-vehicle-seeds.md, "11. Odometry between tiles")?

    .venv/bin/python bench/experiments/m2v_odometry_links.py [--oracle] [--smoothness-m M] STORE [STORE ...]

STORE must hold `graphs/self_consistent/` and simulator truth. The stage's tile registrations run
once per store (default config); then the tile graph is solved without and with links between
the tiles each run drives through in turn, at three link sigmas, and each warp's label residual
is printed (the stage judge's ``residual_rms_m``).

A link ties tiles A and B at nodes a (in A) and b (in B) of one run: the pose as the aerial map
shows it, ``M = K⁻¹ S`` (K the tile's transform, S the self-consistent pose), must move by the
run's odometry ``O`` from a to b. Its error is ``Log(O⁻¹ S_a⁻¹ K_A K_B⁻¹ S_b)`` in b's frame. The
odometry's scale and constant yaw-rate bias are first fitted to the self-consistent poses, or,
with ``--oracle``, to the true poses as the aerial map shows them (what no pipeline has: the
upper bound of the idea). ``--smoothness-m`` replaces the tile graph's smoothness sigma (m).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.map_to_vehicle import (  # noqa: E402
    MapToVehicleConfig,
    TileGrid,
    TileResult,
    _translation,
    solve_tile_graph,
    tile_key,
    warp_field,
)
from geoalign.align.map_to_vehicle_stage import align_map_to_vehicle  # noqa: E402
from geoalign.evaluate.truth.map_to_vehicle import truth_errors, truth_pose_pairs  # noqa: E402
from geoalign.geometry import invert  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.nodes import refined_odometry  # noqa: E402
from geoalign.graph.stage import load_self_consistent  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.progress import RichProgress  # noqa: E402


def link_pairs(grid: TileGrid, S: np.ndarray) -> list[tuple[int, int, int, int]]:
    """(tile A, node a, tile B, node b) for each pair of consecutive passes of one run through two
    tiles; each pass is represented by its node nearest the tile's centre."""
    tile = grid.index_of(S[:, :2, 3])
    centers = grid.centers()
    passes = []
    start = 0
    for k in range(1, len(tile) + 1):
        if k == len(tile) or tile[k] != tile[start]:
            if tile[start] >= 0:
                seg = np.arange(start, k)
                d = np.linalg.norm(S[seg, :2, 3] - centers[tile[start]], axis=1)
                passes.append((int(tile[start]), int(seg[np.argmin(d)])))
            start = k
    return [(A, a, B, b) for (A, a), (B, b) in zip(passes[:-1], passes[1:]) if A != B]


def link_factor(kA: int, kB: int, P: np.ndarray, Q: np.ndarray, R: np.ndarray, sigmas: np.ndarray):
    """error = Log(P · Y_A · Q · Y_B⁻¹ · R), numerical Jacobians (a few hundred factors)."""
    model = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    P3, Q3, R3 = gtsam.Pose3(P), gtsam.Pose3(Q), gtsam.Pose3(R)

    def err(YA: gtsam.Pose3, YB: gtsam.Pose3) -> np.ndarray:
        return gtsam.Pose3.Logmap(P3.compose(YA).compose(Q3).compose(YB.inverse()).compose(R3))

    def error(this, values, H):
        YA, YB = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
        e = err(YA, YB)
        if H is not None:
            eps = 1e-6
            for i, (which, Y) in enumerate(((0, YA), (1, YB))):
                J = np.zeros((6, 6))
                for d in range(6):
                    xi = np.zeros(6)
                    xi[d] = eps
                    Yp = Y.retract(xi)
                    J[:, d] = ((err(Yp, YB) if which == 0 else err(YA, Yp)) - e) / eps
                H[i] = J
        return e

    return gtsam.CustomFactor(model, [kA, kB], error)


def solve(grid: TileGrid, tiles: list[TileResult], cfg: MapToVehicleConfig, links: list) -> np.ndarray:
    extra = gtsam.NonlinearFactorGraph()
    for A, B, P, Q, R, sig in links:
        extra.add(link_factor(tile_key(A), tile_key(B), P, Q, R, sig))
    return solve_tile_graph(grid, tiles, cfg, extra)


def links_of(grid, tiles, sc, runs, along_per_m, lateral_per_m, yaw_deg, floor_m):
    C = np.array([_translation(t.center) for t in tiles])
    out = []
    for run, S in zip(runs, sc.T):
        for A, a, B, b in link_pairs(grid, S):
            odo = invert(run.T_odom[a]) @ run.T_odom[b]
            d = float(np.linalg.norm(odo[:2, 3]))
            dt = float(run.t[b] - run.t[a])
            sig = np.array(
                [
                    np.deg2rad(0.5),
                    np.deg2rad(0.5),
                    np.deg2rad(yaw_deg[0] + yaw_deg[1] * dt),
                    floor_m + along_per_m * d,
                    floor_m + lateral_per_m * d,
                    1.0,
                ]
            )
            out.append((A, B, invert(odo) @ invert(S[a]), invert(C[A]) @ C[B], S[b], sig))
    return out


def main(roots: list[Path], oracle: bool, smoothness_m: float | None) -> None:
    cfg = MapToVehicleConfig()
    if smoothness_m is not None:
        cfg = dataclasses.replace(cfg, smoothness_sigma_m=smoothness_m)
    variants = {
        "very tight": dict(along_per_m=0.0005, lateral_per_m=0.001, yaw_deg=(0.005, 0.005), floor_m=0.01),
        "tight": dict(along_per_m=0.002, lateral_per_m=0.002, yaw_deg=(0.01, 0.01), floor_m=0.02),
        "loose": dict(along_per_m=0.01, lateral_per_m=0.005, yaw_deg=(0.03, 0.03), floor_m=0.05),
    }
    rows = []
    for root in roots:
        store = DatasetStore.open(root)
        with RichProgress().running() as progress:
            result = align_map_to_vehicle(store, MapToVehicleConfig(), progress)
        truth = truth_pose_pairs(store, result.poses)
        sc = load_self_consistent(store, GraphConfig())
        reference = [T_map for _, T_map in truth["dsm"]] if oracle else sc.T
        runs = [refined_odometry(run, T, yaw_rate=True) for run, T in zip(sc.runs, reference)]
        row = {"no links": residual(result.grid, result.tiles, cfg, [], result, store, truth)}
        for name, v in variants.items():
            links = links_of(result.grid, result.tiles, sc, runs, **v)
            row[name] = residual(result.grid, result.tiles, cfg, links, result, store, truth)
        rows.append(row)
        print(root.name, len(links), "links", {k: round(v, 3) for k, v in row.items()}, flush=True)
    for name in rows[0]:
        c = np.array([r[name] for r in rows])
        print(f"{name}: median {np.median(c):.3f} worst {c.max():.3f}")


def residual(grid, tiles, cfg, links, result, store, truth) -> float:
    K = solve(grid, tiles, cfg, links)
    field = warp_field(grid, K, result.dsm, store.origin, cfg.field_spacing_m)
    return truth_errors(field, truth)["residual_rms_m"]


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--smoothness-m", type=float, default=None)
    a = ap.parse_args()
    main(a.stores, a.oracle, a.smoothness_m)
