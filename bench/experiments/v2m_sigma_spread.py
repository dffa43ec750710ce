"""Would honest sigmas pass "error/sigma RMS inside 0.7-1.5 at every kind of node on every seed"?
(docs/notes/vehicle-to-map.md, *How far honest sigmas spread from seed to seed*).

    .venv/bin/python bench/experiments/v2m_sigma_spread.py STORE [STORE ...] [--length-m 45]

Each STORE holds a vehicle-to-map stage (`aligned/vehicle_to_map/poses.parquet`, `nodes.parquet`)
and simulator truth: `bench/bench_seeds.py --out DIR` leaves one per seed. For each store it
recomputes the stage judge's error/sigma per kind of node (degenerate, their neighbours within
100 m, elsewhere; body-frame x and y), then prints the pooled along-track autocorrelation of
error/sigma, and a Monte Carlo of a calibrated estimator on the same nodes: z ~ N(0, 1) per axis
with correlation exp(-|s_i - s_j| / L) along each run. It gives each kind's chance to fall outside
the band on a seed, and the chance that every seed passes. Last, the observed values per seed and
pooled over all nodes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import degenerate_nodes  # noqa: E402
from geoalign.align.vehicle_to_map_stage import read_first_pass  # noqa: E402
from geoalign.configs import read_config_file  # noqa: E402
from geoalign.evaluate.metrics import vehicle_frame_errors  # noqa: E402
from geoalign.evaluate.trajectory_metrics import rms  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import KIND_SUFFIX, NEIGHBOURS_M, near_flagged, node_kinds  # noqa: E402
from geoalign.geometry import arc_length  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402

KINDS = tuple(KIND_SUFFIX)  # degenerate, near, elsewhere
BAND = (0.7, 1.5)
DRAWS = 300


def stage_runs(store_dir: Path) -> list[dict[str, np.ndarray]]:
    """Per run: arc length ``s`` (m), error / marginal sigma ``z`` (N,2) and the kind masks, found
    as the stage's judge finds them (its config, its first pass, ``degenerate_nodes``, ``node_kinds``)."""
    store = DatasetStore.open(store_dir)
    folder = store.stage_dir("aligned", "vehicle_to_map")
    cfg = read_config_file(folder / "config.yaml")
    sc, first_pass = read_first_pass(store, cfg.graph)
    degenerate = degenerate_nodes(sc.runs, first_pass, cfg.vehicle_to_map.tau_s)
    poses = pq.read_table(folder / "poses.parquet").to_pydict()
    truth = SimTruth.of(store)
    out = []
    for run, deg in zip(sc.runs, degenerate):
        idx = sorted((i for i, r in enumerate(poses["run"]) if r == run.run), key=lambda i: poses["node"][i])
        T = np.tile(np.eye(4), (len(idx), 1, 1))
        T[:, :3, 3] = [[poses[k][i] for k in ("x", "y", "z")] for i in idx]
        T[:, :3, :3] = Rotation.from_quat([[poses[k][i] for k in ("qx", "qy", "qz", "qw")] for i in idx]).as_matrix()
        sigma = np.array([[poses["sigma_tx"][i], poses["sigma_ty"][i]] for i in idx])
        error = vehicle_frame_errors(truth.map_poses_at(run.run, run.t), T)[:, :2]
        near = near_flagged(sc.T[len(out)][:, :3, 3], deg, NEIGHBOURS_M)
        out.append({"s": arc_length(T[:, :3, 3]), "z": error / sigma, **node_kinds(deg, near)})
    return out


def per_kind(runs: list[dict[str, np.ndarray]], z: list[np.ndarray] | None = None) -> dict[str, float]:
    zs = [r["z"] for r in runs] if z is None else z
    return {k: rms(np.concatenate([zi[r[k]] for r, zi in zip(runs, zs)])) for k in KINDS}


def autocorrelation(stores: list[list[dict[str, np.ndarray]]], bins: np.ndarray) -> np.ndarray:
    """Pooled E[z_i z_j] by along-track distance (same run, same axis; each run's z at unit RMS)."""
    num, cnt = np.zeros(len(bins) - 1), np.zeros(len(bins) - 1)
    for runs in stores:
        for r in runs:
            z = r["z"] / np.sqrt(np.mean(r["z"] ** 2, axis=0))
            b = np.digitize(np.abs(r["s"][:, None] - r["s"][None, :]), bins) - 1
            ok = (b >= 0) & (b < len(bins) - 1)
            for a in range(2):
                np.add.at(num, b[ok], np.outer(z[:, a], z[:, a])[ok])
                np.add.at(cnt, b[ok], 1)
    return num / np.maximum(cnt, 1)


def calibrated_outside(
    runs: list[dict[str, np.ndarray]], length_m: float, rng: np.random.Generator
) -> dict[str, float]:
    """Each kind's chance that a calibrated estimator with this correlation falls outside BAND."""
    chol = [
        np.linalg.cholesky(np.exp(-np.abs(r["s"][:, None] - r["s"][None, :]) / length_m) + 1e-9 * np.eye(len(r["s"])))
        for r in runs
    ]
    draws = {k: [] for k in KINDS}
    for _ in range(DRAWS):
        z = [c @ rng.standard_normal((len(c), 2)) for c in chol]
        for k, v in per_kind(runs, z).items():
            draws[k].append(v)
    out = {}
    for k, v in draws.items():
        v = np.array(v)
        out[k] = float(np.mean((v < BAND[0]) | (v > BAND[1]))) if np.isfinite(v).all() else float("nan")
    return out


def predictors(store_dir: Path, pair_m: float = 4.0) -> dict[str, float]:
    """What might predict a world's error/sigma, from its accepted well-constrained registrations:
    their median point-to-plane RMSE and reported sigma, and how two runs' registrations of one
    place (nodes within ``pair_m``) agree: RMS of |correction a - correction b| / hypot(sigma a, b)."""
    folder = store_dir / "aligned" / "vehicle_to_map"
    n = pq.read_table(folder / "nodes.parquet").to_pydict()
    p = pq.read_table(folder / "poses.parquet").to_pydict()
    where = {(r, k): (x, y) for r, k, x, y in zip(p["run"], p["node"], p["x"], p["y"])}
    ok = [i for i, st in enumerate(n["status"]) if st == "accepted" and not n["degenerate"][i]]
    xy = np.array([where[(n["run"][i], n["node"][i])] for i in ok])
    sigma = np.array([n["sigma_xy_m"][i] for i in ok])
    corr = np.array([[n["correction_dx_m"][i], n["correction_dy_m"][i]] for i in ok])
    ratios = [
        np.linalg.norm(corr[a] - corr[b]) / np.hypot(sigma[a], sigma[b])
        for a, b in cKDTree(xy).query_pairs(pair_m)
        if n["run"][ok[a]] != n["run"][ok[b]]
    ]
    return {
        "plane_rmse_m": float(np.median([n["residual_plane_rmse_m"][i] for i in ok])),
        "sigma_xy_m": float(np.median(sigma)),
        "cross_run_pairs": float(len(ratios)),
        "cross_run_ratio": rms(np.array(ratios)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stores", type=Path, nargs="+")
    ap.add_argument("--length-m", type=float, nargs="+", default=[45.0])
    args = ap.parse_args()
    stores = [stage_runs(s) for s in args.stores]
    bins = np.array([0, 2.5, 7.5, 15, 25, 40, 60, 100, 150])
    ac = autocorrelation(stores, bins)
    print(
        "autocorrelation of error/sigma by distance (m):",
        {f"{a:g}-{b:g}": round(float(c), 2) for a, b, c in zip(bins[:-1], bins[1:], ac)},
    )
    rng = np.random.default_rng(0)
    for length in args.length_m:
        outside = [calibrated_outside(runs, length, rng) for runs in stores]
        for k in KINDS:
            p = np.array([o[k] for o in outside])
            p = p[np.isfinite(p)]
            print(
                f"L {length:g} m, {k}: a calibrated estimator outside {BAND} on a seed {p.mean():.3f} "
                f"(expected {p.sum():.1f} of {len(p)} seeds); every seed inside {np.prod(1 - p):.3f}"
            )
    observed = [per_kind(runs) for runs in stores]
    for k in KINDS:
        v = np.array([o[k] for o in observed])
        v = v[np.isfinite(v)]
        pooled = np.concatenate([r["z"][r[k]] for runs in stores for r in runs])
        n_out = int(np.sum((v < BAND[0]) | (v > BAND[1])))
        print(
            f"{k}: observed per seed {np.round(v, 2).tolist()}, outside on {n_out} of {len(v)}; pooled {rms(pooled):.2f} over {len(pooled)} nodes"
        )
    elsewhere = np.array([o["elsewhere"] for o in observed])
    found = [predictors(s) for s in args.stores]
    for key in ("plane_rmse_m", "sigma_xy_m"):
        values = np.array([f[key] for f in found])
        r = np.corrcoef(values, elsewhere)[0, 1]
        print(f"{key}: per seed {np.round(values, 3).tolist()}; correlation with error/sigma elsewhere {r:+.2f}")
    pairs = [int(f["cross_run_pairs"]) for f in found]
    ratios = [round(f["cross_run_ratio"], 2) for f in found]
    print(f"two runs' registrations of one place: pairs per seed {pairs}, |difference| / combined sigma RMS {ratios}")


if __name__ == "__main__":
    main()
