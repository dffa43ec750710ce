"""What bounds vehicle-to-map at degenerate places: the registrations' own floor
(docs/vehicle-to-map.md, *What limits the degenerate places*).

    .venv/bin/python bench/experiments/v2m_floor.py STORE

STORE must hold `graphs/self_consistent/` and simulator truth; the stage's registrations are run
once and cached by v2m_field.py (STORE/.v2m_ladder_nodes.pkl). The accepted degenerate
registrations are re-registered with their own submap (same range) and judged at their feature
centres, the place they measure (error of X̂·c against the true map position of c, along /
lateral of the car):

1. from different starts: the self-consistent pose (what the stage does), the map-consistent
   pose (the field solution), the truth, the truth moved 0.1 m and 0.3 m. Along weak directions
   GICP keeps part of its start, so a start nearer the truth ends nearer it;
2. how much the error is the place's rather than the pass's: correlation between the errors of
   registrations from different runs whose centres lie within 8 m of each other;
3. the map-consistent graph with the degenerate registrations re-registered from the
   map-consistent poses (the stage's step 5, `reregister_degenerate`) and with every one started
   from the truth (an oracle no pipeline has): RMS at degenerate nodes against their neighbours.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_field import stage_inputs  # noqa: E402

from geoalign.align.node_result import NodeResult  # noqa: E402
from geoalign.align.vehicle_to_map import (  # noqa: E402
    VehicleToMapConfig,
    dsm_target_for,
    map_consistent_graph,
    node_submap,
    reregister_degenerate,
)
from geoalign.evaluate.trajectory_metrics import rms  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.registration import prepare, register  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402


def centre_error(truth: SimTruth, run: str, t: float, T: np.ndarray, c: np.ndarray, T_world: np.ndarray) -> np.ndarray:
    """Registration ``T``'s error at its feature centre ``c``: [x, y] (map frame), [along, lateral] (of the car)."""
    e = truth.point_error(run, t, T, c)
    return np.r_[e, T_world[:2, :2].T @ e]


def show(name: str, t: dict[str, float]) -> None:
    print(
        f"{name:34s} RMS {t['map_consistent_rms_m']:.4f} m {t['map_consistent_rms_deg']:.4f} deg | degenerate "
        f"{t['map_consistent_rms_m_at_degenerate']:.4f} | neighbours {t['map_consistent_rms_m_near_degenerate']:.4f} "
        f"| elsewhere {t['map_consistent_rms_m_elsewhere']:.4f}",
        flush=True,
    )


def main(root: Path) -> None:
    gcfg, cfg = GraphConfig(), VehicleToMapConfig()
    x = stage_inputs(root, gcfg)
    store, sc, results = x.store, x.sc, x.results
    runs, T_sc = sc.runs, sc.T
    truth = SimTruth.of(store)
    poses, _, _ = map_consistent_graph(sc, results, gcfg, cfg, with_sigmas=False)
    target = dsm_target_for(store, T_sc, cfg)
    rng = np.random.default_rng(0)

    starts = ("self-consistent", "map-consistent", "truth", "truth + 0.1 m", "truth + 0.3 m")
    errors: dict[str, list[np.ndarray]] = {s: [] for s in starts}
    oracle: dict[tuple[int, int], NodeResult] = {}
    where = []
    degenerate = [u for u in results if u.accepted and u.degenerate]
    for u in degenerate:
        run = runs[u.run]
        T_world = truth.world_poses_at(run.run, run.t[[u.node]])[0]
        T_map = truth.map_poses_at(run.run, run.t[[u.node]])[0]
        source = prepare(node_submap(store, run.run, run.t, T_sc[u.run], u.node, cfg, u.range_m), cfg.registration)
        for s in starts:
            T0 = {"self-consistent": T_sc[u.run][u.node], "map-consistent": poses[u.run][u.node]}.get(s, T_map).copy()
            if s.startswith("truth +"):
                a = rng.uniform(0, 2 * np.pi)
                T0[:2, 3] += float(s.split()[2]) * np.array([np.cos(a), np.sin(a)])
            r = register(source, target, T0, cfg.registration)
            errors[s].append(centre_error(truth, run.run, run.t[u.node], r.T_target_source, u.feature_centre, T_world))
            if s == "truth" and r.accepted:
                oracle[(u.run, u.node)] = NodeResult.of(u.run, u.node, r, u.range_m)
        p = T_world[:3, :3] @ u.feature_centre + T_world[:3, 3]
        where.append((u.run, p[0], p[1]))

    print(
        f"1. {len(degenerate)} accepted degenerate registrations, error at their feature centres (RMS along / lateral):"
    )
    for s in starts:
        e = np.array(errors[s])
        print(f"   from {s:16s} {rms(e[:, 2]):.3f} / {rms(e[:, 3]):.3f} m")

    w = np.array(where)
    e = np.array(errors["self-consistent"])
    pairs = np.array([(i, j) for i, j in cKDTree(w[:, 1:]).query_pairs(8.0) if w[i, 0] != w[j, 0]])
    if len(pairs):
        corr = [np.corrcoef(e[pairs[:, 0], a], e[pairs[:, 1], a])[0, 1] for a in (0, 1)]
        print(
            f"2. {len(pairs)} cross-run pairs with centres within 8 m: error correlation (map frame) x {corr[0]:+.2f}, "
            f"y {corr[1]:+.2f}"
        )

    print("3. map-consistent graph (field), RMS at degenerate nodes against their neighbours:")
    show("   first pass", v2m_truth_report(store, runs, T_sc, poses, results, cfg.tau_s))
    step5, _ = reregister_degenerate(store, sc, results, poses, cfg)
    for label, swapped in (
        ("step 5 (the stage's rerun)", step5),
        ("started from the truth (oracle)", [oracle.get((u.run, u.node), u) for u in results]),
    ):
        p, _, _ = map_consistent_graph(sc, swapped, gcfg, cfg, with_sigmas=False)
        show(f"   {label}", v2m_truth_report(store, runs, T_sc, p, results, cfg.tau_s))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
