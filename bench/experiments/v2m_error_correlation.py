"""How alike are the errors of neighbouring vehicle-to-map registrations (docs/notes/vehicle-to-map.md,
*Why the hard sigmas are too small*)?

    .venv/bin/python bench/experiments/v2m_error_correlation.py STORE [STORE ...]

STORE must hold `graphs/self_consistent/` and simulator truth; the stage runs once per store and
is cached as in v2m_stretch_sigmas.py (STORE/.v2m_stage_result.pkl). Over the accepted,
non-degenerate registrations of all stores, z being a registration's error against the truth
over its own sigma, along and across the car:

1. E[z²] (1 when the single registration's sigma is honest);
2. ρ0 of the stage's model E[z_i z_j] = ρ0 E[z²] max(0, 1 − d_ij / reach) (``overlap_weights``,
   reach twice the submap range), least squares over all pairs of one run;
3. the correlation of z by the distance between the two nodes;
4. per store, for neighbours < 10 m apart: their disagreement against the odometry between them
   over the sum of their variances (no truth needed), and the same from the truth.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_stretch_sigmas import stage_result  # noqa: E402

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
from geoalign.geometry import invert  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402

EDGES_M = (0, 10, 20, 40, 80, 160, 320)
NEIGHBOUR_M = 10.0


def main(roots: list[Path]) -> None:
    zs, num, den = [], np.zeros(2), np.zeros(2)
    by_distance: list[list[np.ndarray]] = [[] for _ in EDGES_M[:-1]]
    for root in roots:
        store = DatasetStore.open(root)
        result = stage_result(store, GraphConfig())
        truth = SimTruth.of(store)
        reach = 2 * max(result.cfg.submap_ranges_m)
        free, with_truth = [], []
        use = [u for u in result.results if u.accepted and not u.degenerate]
        for r in sorted({u.run for u in use}):
            mine = sorted((u for u in use if u.run == r), key=lambda u: u.node)
            T_sc = result.sc.T[r]
            T_true = truth.map_poses_at(result.sc.runs[r].run, result.sc.runs[r].t)
            err = np.array([T_true[u.node][:3, :3].T @ (u.T_map_vehicle[:3, 3] - T_true[u.node][:3, 3]) for u in mine])
            var = np.array([np.diag(u.covariance)[3:5] for u in mine])
            z = err[:, :2] / np.sqrt(var)
            zs.append(z)
            xy = np.array([T_sc[u.node][:2, 3] for u in mine])
            w = v2m.overlap_weights(xy, reach)
            num += np.einsum("ij,ia,ja->a", w, z, z)
            den += (w**2).sum() * (z**2).mean(axis=0)
            d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
            iu = np.triu_indices(len(mine), 1)
            products = z[iu[0]] * z[iu[1]]
            for k, (lo, hi) in enumerate(zip(EDGES_M[:-1], EDGES_M[1:])):
                by_distance[k].append(products[(d[iu] >= lo) & (d[iu] < hi)])
            for i in range(len(mine) - 1):
                a, b = mine[i], mine[i + 1]
                if d[i, i + 1] > NEIGHBOUR_M:
                    continue
                registered = (invert(a.T_map_vehicle) @ b.T_map_vehicle)[:2, 3]
                odometry = (invert(T_sc[a.node]) @ T_sc[b.node])[:2, 3]
                free.append((registered - odometry) ** 2 / (var[i] + var[i + 1]))
                with_truth.append((err[i, :2] - err[i + 1, :2]) ** 2 / (var[i] + var[i + 1]))
        print(
            f"{root.name}: {len(free)} neighbour pairs < {NEIGHBOUR_M:.0f} m, disagreement / variance "
            f"along / lateral {np.mean(free, axis=0).round(2)} (from the truth {np.mean(with_truth, axis=0).round(2)})",
            flush=True,
        )
    z = np.concatenate(zs)
    ez2 = (z**2).mean(axis=0)
    print(f"{len(z)} registrations: E[z^2] along / lateral {ez2.round(2)}; rho0 {(num / den).round(2)}")
    for (lo, hi), parts in zip(zip(EDGES_M[:-1], EDGES_M[1:]), by_distance):
        p = np.concatenate(parts)
        if len(p):
            print(f"  {lo:3d}-{hi:3d} m: correlation {(p.mean(axis=0) / ez2).round(2)} ({len(p)} pairs)")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(p) for p in sys.argv[1:]])
