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
import yaml
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.evaluate.metrics import vehicle_frame_errors  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import NEIGHBOURS_M, near_flagged  # noqa: E402
from geoalign.geometry import arc_length  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402

KINDS = ("degenerate", "near", "elsewhere")
BAND = (0.7, 1.5)
DRAWS = 300


def stage_runs(store_dir: Path) -> list[dict[str, np.ndarray]]:
    """Per run: arc length ``s`` (m), error / marginal sigma ``z`` (N,2) and the kind masks."""
    folder = store_dir / "aligned" / "vehicle_to_map"
    poses = pq.read_table(folder / "poses.parquet").to_pydict()
    nodes = pq.read_table(folder / "nodes.parquet").to_pydict()
    tau_s = float(yaml.safe_load((folder / "config.yaml").read_text())["vehicle_to_map"]["tau_s"])
    truth = SimTruth.of(DatasetStore.open(store_dir))
    out = []
    for run in sorted(set(poses["run"])):
        idx = sorted((i for i, r in enumerate(poses["run"]) if r == run), key=lambda i: poses["node"][i])
        t = np.array([poses["t"][i] for i in idx])
        T = np.tile(np.eye(4), (len(idx), 1, 1))
        T[:, :3, 3] = [[poses[k][i] for k in ("x", "y", "z")] for i in idx]
        T[:, :3, :3] = Rotation.from_quat([[poses[k][i] for k in ("qx", "qy", "qz", "qw")] for i in idx]).as_matrix()
        sigma = np.array([[poses["sigma_tx"][i], poses["sigma_ty"][i]] for i in idx])
        error = vehicle_frame_errors(truth.map_poses_at(run, t), T)[:, :2]
        deg = np.zeros(len(t), dtype=bool)
        for k, r in enumerate(nodes["run"]):  # a registration speaks for its submap window of tau_s
            if r == run and nodes["degenerate"][k]:
                j = nodes["node"][k]
                deg[j : int(np.searchsorted(t, t[j] + tau_s, side="right"))] = True
        near = near_flagged(T[:, :3, 3], deg, NEIGHBOURS_M)
        out.append({"s": arc_length(T[:, :3, 3]), "z": error / sigma, "degenerate": deg, "near": near})
    return out


def kind_mask(run: dict[str, np.ndarray], kind: str) -> np.ndarray:
    return run[kind] if kind != "elsewhere" else ~run["degenerate"] & ~run["near"]


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def per_kind(runs: list[dict[str, np.ndarray]], z: list[np.ndarray] | None = None) -> dict[str, float]:
    zs = [r["z"] for r in runs] if z is None else z
    return {k: rms(np.concatenate([zi[kind_mask(r, k)] for r, zi in zip(runs, zs)])) for k in KINDS}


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
        pooled = np.concatenate([r["z"][kind_mask(r, k)] for runs in stores for r in runs])
        n_out = int(np.sum((v < BAND[0]) | (v > BAND[1])))
        print(
            f"{k}: observed per seed {np.round(v, 2).tolist()}, outside on {n_out} of {len(v)}; pooled {rms(pooled):.2f} over {len(pooled)} nodes"
        )


if __name__ == "__main__":
    main()
