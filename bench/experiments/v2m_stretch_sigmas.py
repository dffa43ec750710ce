"""How correlated are the errors of a degenerate stretch's registrations, and do the
map-consistent sigmas say so (docs/notes/vehicle-to-map.md, *Sigmas at degenerate stretches*)?

    .venv/bin/python bench/experiments/v2m_stretch_sigmas.py STORE [STORE ...]

STORE must hold `graphs/self_consistent/` and simulator truth. The stage (default config, coarse
start and step 5 included) runs once per store and its result is cached in
STORE/.v2m_stage_result.pkl. Per store:

1. each degenerate stretch (consecutive degenerate accepted registrations of one run): its length
   N and, per axis (along, lateral of the car), the mean of the registrations' error / sigma
   against the truth;
2. error / sigma RMS of the map-consistent poses at degenerate nodes, near them and elsewhere,
   with the stretch's errors taken as independent (``degenerate_error_correlation`` 0) and at
   the default; the poses are the same in both (asserted).

Then over all stores: the correlation rho0 at one place that the stretches imply under the
stage's model, E[z_i z_j] = rho0 E[z²] max(0, 1 − d_ij / reach) (d_ij between the members' nodes,
reach twice the submap range), per axis, and the RMS over stores of each column.
"""

from __future__ import annotations

import dataclasses
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
from geoalign.align.vehicle_to_map_stage import VehicleToMapResult, align_vehicle_to_map  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.parallel import ExecutorConfig  # noqa: E402
from geoalign.progress import RichProgress  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402

KINDS = (
    ("at degenerate", "map_consistent_error_over_sigma_at_degenerate"),
    ("near", "map_consistent_error_over_sigma_near_degenerate"),
    ("elsewhere", "map_consistent_error_over_sigma_elsewhere"),
)


def stage_result(store: DatasetStore, graph_cfg: GraphConfig) -> VehicleToMapResult:
    cache = store.root / ".v2m_stage_result.pkl"
    if cache.is_file():
        return pickle.loads(cache.read_bytes())
    with RichProgress().running() as progress:
        result = align_vehicle_to_map(store, graph_cfg, v2m.VehicleToMapConfig(), progress, executor=ExecutorConfig())
    cache.write_bytes(pickle.dumps(result))
    return result


def stretch_errors(store: DatasetStore, result: VehicleToMapResult) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per degenerate stretch: (z (N,2), the registrations' along / lateral error over their own
    sigma; w (N,N), the model's weights max(0, 1 − d / reach), zero on the diagonal)."""
    truth = SimTruth.of(store)
    T_map = [truth.map_poses_at(run.run, run.t) for run in result.sc.runs]
    use = [u for u in result.first_pass if u.accepted]
    reach = 2 * max(result.cfg.submap_ranges_m)
    out = []
    for stretch in v2m.degenerate_stretches(use):
        z = []
        for u in (use[i] for i in stretch):
            T = T_map[u.run][u.node]
            e = T[:3, :3].T @ (u.T_map_vehicle[:3, 3] - T[:3, 3])
            z.append(e[:2] / np.sqrt(np.diag(u.covariance)[3:5]))
        xy = np.array([result.sc.T[use[i].run][use[i].node][:2, 3] for i in stretch])
        out.append((np.array(z), v2m.overlap_weights(xy, reach)))
    return out


def main(roots: list[Path]) -> None:
    graph_cfg = GraphConfig()
    rhos = (0.0, v2m.VehicleToMapConfig().degenerate_error_correlation)
    stretches: list[tuple[np.ndarray, np.ndarray]] = []
    table: dict[float, list[list[float]]] = {rho: [] for rho in rhos}
    for root in roots:
        store = DatasetStore.open(root)
        result = stage_result(store, graph_cfg)
        mine = stretch_errors(store, result)
        stretches += mine
        print(f"{root.name}: {len(mine)} degenerate stretch(es)")
        for z, _ in mine:
            mean = z.mean(axis=0)
            print(f"  N {len(z):3d}  mean error / sigma along {mean[0]:+.2f}  lateral {mean[1]:+.2f}")
        sc = result.coarse.sc if result.coarse is not None else result.sc
        poses_0 = None
        for rho in rhos:
            cfg = dataclasses.replace(result.cfg, degenerate_error_correlation=rho)
            poses, sigmas, _ = v2m.map_consistent_graph(sc, result.results, graph_cfg, cfg)
            poses_0 = poses if poses_0 is None else poses_0
            assert all(np.array_equal(a, b) for a, b in zip(poses, poses_0)), "the sigmas must not move the poses"
            rep = v2m_truth_report(store, result.sc.runs, result.sc.T, poses, result.first_pass, cfg.tau_s, sigmas)
            row = [rep.get(key, float("nan")) for _, key in KINDS]
            table[rho].append(row)
            print(
                f"  rho0 {rho:.2f}: error / sigma "
                + ", ".join(f"{name} {v:.2f}" for (name, _), v in zip(KINDS, row))
                + f"  (RMS {rep['map_consistent_rms_m']:.4f} m)",
                flush=True,
            )
    big = [(z, w) for z, w in stretches if len(z) >= 3]
    if big:
        # sum over stretches of (sum z)^2 - sum z^2 = the off-diagonal sum, against its expectation
        num = np.sum([z.sum(axis=0) ** 2 - (z**2).sum(axis=0) for z, _ in big], axis=0)
        den = np.sum([w.sum() * (z**2).mean(axis=0) for z, w in big], axis=0)
        rho0 = num / den
        sq = np.array([(z**2).mean(axis=0) for z, _ in big])
        print(
            f"{len(big)} stretches of N >= 3 (median N {np.median([len(z) for z, _ in big]):.0f}): "
            f"E[z^2] along / lateral {sq[:, 0].mean():.2f} / {sq[:, 1].mean():.2f}; "
            f"rho0 along / lateral {rho0[0]:.2f} / {rho0[1]:.2f}"
        )
    for rho in rhos:
        print_pooled(f"rho0 {rho:.2f}", table[rho])


def print_pooled(label: str, rows: list[list[float]]) -> None:
    """One line: per kind of node (KINDS), the RMS over stores of their error / sigma and on how
    many stores it lies in the 0.7-1.5 band."""
    a = np.array(rows)
    pooled = [np.sqrt(np.nanmean(a[:, j] ** 2)) for j in range(a.shape[1])]
    inside = [int(np.sum((a[:, j] >= 0.7) & (a[:, j] <= 1.5))) for j in range(a.shape[1])]
    counts = [int(np.sum(np.isfinite(a[:, j]))) for j in range(a.shape[1])]
    print(
        f"{label}: RMS over stores "
        + ", ".join(
            f"{name} {p:.2f} (in 0.7-1.5 on {i} of {c})" for (name, _), p, i, c in zip(KINDS, pooled, inside, counts)
        )
    )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(a) for a in sys.argv[1:]])
