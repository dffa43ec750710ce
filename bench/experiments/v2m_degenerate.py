"""What changes vehicle-to-map's error at degenerate places: the experiments of docs/vehicle-to-map.md.

    .venv/bin/python bench/experiments/v2m_degenerate.py STORE [--unaries]

STORE must hold `graphs/self_consistent/` and simulator truth. The node registrations against the
DSM (one 60 m submap range, as before the range ladder of v2m_limits.py) are run once (cached in STORE/.v2m_experiment_nodes.pkl) and reused; then, each judged at the
same nodes against the truth in the map frame:

1. map-consistent graph variants: odometry scale fitted or not, along-track sigma, GNSS floor;
2. the degenerate nodes re-registered with longer submaps (τ), a longer range, another weak-axis
   inflation;
3. a unary every 5th node instead of every 10th;
4. instead of the graph, the correction interpolated along the drive from the well-constrained nodes.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import (
    VehicleToMapConfig,
    degenerate_nodes,
    dsm_target_for,
    map_consistent_graph,
    register_all,
    register_node,
)
from geoalign.evaluate.trajectory_metrics import rms
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report
from geoalign.geometry import arc_length
from geoalign.graph.config import GraphConfig, OdometryNoise
from geoalign.graph.nodes import rescaled
from geoalign.graph.stage import load_self_consistent
from geoalign.io.store import DatasetStore
from geoalign.sim.truth import SimTruth


def show(name: str, t: dict[str, float]) -> None:
    print(
        f"{name:44s} RMS {t['map_consistent_rms_m']:.4f} m {t['map_consistent_rms_deg']:.4f} deg | degenerate "
        f"{t['map_consistent_rms_m_at_degenerate']:.4f} | neighbours {t['map_consistent_rms_m_near_degenerate']:.4f} "
        f"| elsewhere {t['map_consistent_rms_m_elsewhere']:.4f}",
        flush=True,
    )


def print_unaries(store: DatasetStore, runs, base) -> None:
    """Weak axes of the degenerate registrations, and their error against truth beside their sigma."""
    from collections import Counter

    truth = SimTruth.of(store)
    rows = []
    for u in base:
        if u.degenerate and u.accepted:
            T = truth.map_poses_at(runs[u.run].run, runs[u.run].t[[u.node]])[0]
            d = T[:3, :3].T @ (u.T_map_vehicle[:3, 3] - T[:3, 3])
            rows.append((d[0], d[1], np.sqrt(u.covariance[3, 3]), np.sqrt(u.covariance[4, 4])))
    r = np.array(rows)
    print(
        f"{len(r)} accepted degenerate registrations: error RMS along {rms(r[:, 0]):.3f} m, lateral "
        f"{rms(r[:, 1]):.3f} m; median sigma along {np.median(r[:, 2]):.3f} m, lateral {np.median(r[:, 3]):.3f} m"
    )
    print("weak axes:", dict(Counter(u.weak_axes for u in base if u.degenerate).most_common()))


def main(argv: list[str]) -> None:
    root = Path(argv[0])
    # these experiments predate the submap range ladder: one 60 m range, as they were measured
    # measured with the pose-prior unaries and one 60 m range, before the ladder and the field
    store, gcfg, cfg = (
        DatasetStore.open(root),
        GraphConfig(),
        VehicleToMapConfig(submap_ranges_m=(60.0,), unaries="pose"),
    )
    sc = load_self_consistent(store, gcfg)
    runs, T_sc = sc.runs, sc.T
    cache = root / ".v2m_experiment_nodes.pkl"
    base = pickle.loads(cache.read_bytes()) if cache.is_file() else register_all(store, sc, cfg)
    cache.write_bytes(pickle.dumps(base))

    def solve(results, graph_cfg=gcfg, c=cfg, rr=runs):
        poses, _, _ = map_consistent_graph(dataclasses.replace(sc, runs=rr), results, graph_cfg, c)
        return poses, v2m_truth_report(store, rr, T_sc, poses, base, cfg.tau_s)  # judged at the same degenerate nodes

    if "--unaries" in argv:  # only what the degenerate registrations themselves say
        print_unaries(store, runs, base)
        return
    # 1. graph variants
    scales = json.loads((root / "graphs/self_consistent/report.json").read_text()).get("odometry_scale", {})
    for name, fit, along, floor in [
        ("as built", False, 0.01, 2.0),
        ("fitted scale", True, 0.01, 2.0),
        ("fitted scale, along 0.3 %", True, 0.003, 2.0),
        ("fitted scale, along 0.1 %", True, 0.001, 2.0),
        ("fitted scale, along 0.3 %, GNSS floor 5 m", True, 0.003, 5.0),
        ("raw scale, along 0.5 %", False, 0.005, 2.0),
        ("as built, GNSS floor 5 m", False, 0.01, 5.0),
    ]:
        rr = [rescaled(r, scales.get(r.run, 1.0)) if fit else r for r in runs]
        g = dataclasses.replace(gcfg, odometry=OdometryNoise(translation_per_m=along))
        show(name, solve(base, g, dataclasses.replace(cfg, gnss_sigma_floor_m=(floor,) * 3), rr)[1])
    # 2. degenerate nodes re-registered
    for name, change, margin in [
        ("degenerate: tau 3 s", {"tau_s": 3.0}, cfg.target_margin_m),
        ("degenerate: tau 6 s", {"tau_s": 6.0}, cfg.target_margin_m),
        ("degenerate: range 150 m", {"submap_ranges_m": (150.0,)}, 160.0),
        ("degenerate: tau 3 s, range 150 m", {"tau_s": 3.0, "submap_ranges_m": (150.0,)}, 160.0),
        ("degenerate: weak inflation 1", {"weak_inflation": 1.0}, cfg.target_margin_m),
        ("degenerate: weak inflation 16", {"weak_inflation": 16.0}, cfg.target_margin_m),
    ]:
        reg = {k: v for k, v in change.items() if k == "weak_inflation"}
        c = dataclasses.replace(
            cfg,
            target_margin_m=margin,
            registration=dataclasses.replace(cfg.registration, **reg),
            **{k: v for k, v in change.items() if k != "weak_inflation"},
        )
        target = dsm_target_for(store, T_sc, c)
        redone = [register_node(store, sc, u.run, u.node, target, c) if u.degenerate else u for u in base]
        redone = [v if v.accepted else u for u, v in zip(base, redone)]
        show(f"{name} ({sum(v.degenerate for v in redone)} still degenerate)", solve(redone)[1])
    # 3. denser unaries
    dense = register_all(store, sc, dataclasses.replace(cfg, every=5), done={(u.run, u.node): u for u in base})
    show("a unary every 5th node", solve(dense, c=dataclasses.replace(cfg, every=5))[1])
    # 4. interpolation instead of the graph
    poses, _ = solve(base)
    truth = SimTruth.of(store)
    e_graph, e_interp = [], []
    for r, run in enumerate(runs):
        deg = degenerate_nodes(runs, base, cfg.tau_s)[r]
        if not deg.any() or deg.all():
            continue
        s = arc_length(T_sc[r][:, :2, 3])
        corr = poses[r][:, :2, 3] - T_sc[r][:, :2, 3]
        interp = T_sc[r][:, :2, 3] + np.column_stack([np.interp(s, s[~deg], corr[~deg, a]) for a in (0, 1)])
        true_xy = truth.map_poses_at(run.run, run.t)[:, :2, 3]
        e_graph.append(np.linalg.norm(poses[r][deg, :2, 3] - true_xy[deg], axis=1))
        e_interp.append(np.linalg.norm(interp[deg] - true_xy[deg], axis=1))
    print(
        f"at degenerate nodes: the graph {rms(np.concatenate(e_graph)):.4f} m, the correction interpolated "
        f"from the well-constrained nodes {rms(np.concatenate(e_interp)):.4f} m"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
