"""Vehicle-to-map registration throughput: nodes per second on this machine's cores.

Run: ``python bench/bench_vehicle_to_map.py [STORE] [--nodes N]``. STORE needs
``graphs/self_consistent/`` (``geoalign graph STORE``); without STORE the tiny world is simulated
and its graph built in a temporary folder first (about 2 min). The same N nodes (default 80,
evenly spread over the drives) are registered against the DSM target — built once, its time
reported apart — with the stage's settings (submap ranges 30 m, then 60 m where degenerate or
rejected) and, as the peer in the same run, with a single 60 m range. Reported per setting:
nodes per second, accepted, degenerate, and with simulator truth the RMS horizontal error of the
accepted registrations at their node (all, and the well-constrained ones) against the truth in
the map frame.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoalign.align.vehicle_to_map import VehicleToMapConfig, dsm_target_for, register_node
from geoalign.api import build_graph
from geoalign.evaluate.trajectory_metrics import rms
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import load_self_consistent
from geoalign.io.store import DatasetStore
from geoalign.progress import NullProgress


def _store(argv: list[str], tmp: str) -> DatasetStore:
    if argv and not argv[0].startswith("--"):
        return DatasetStore.open(argv[0])
    from geoalign.config import load_sim_preset
    from geoalign.sim.world import simulate

    simulate(load_sim_preset("tiny"), Path(tmp) / "world")
    store = DatasetStore.open(Path(tmp) / "world")
    build_graph(store=store, config=GraphConfig(), progress=NullProgress())
    return store


def main(argv: list[str]) -> None:
    n_nodes = int(argv[argv.index("--nodes") + 1]) if "--nodes" in argv else 80
    with tempfile.TemporaryDirectory() as tmp:
        store = _store(argv, tmp)
        sc = load_self_consistent(store, GraphConfig())
        runs = sc.runs
        cfg = VehicleToMapConfig()
        todo = [(r, k) for r, run in enumerate(runs) for k in range(0, len(run), cfg.every)]
        picked = [todo[i] for i in np.unique(np.linspace(0, len(todo) - 1, min(n_nodes, len(todo))).astype(int))]
        t0 = time.perf_counter()
        target = dsm_target_for(store, sc.T, cfg)
        target_s = time.perf_counter() - t0
        truth = None
        if store.has_truth:
            from geoalign.sim.truth import SimTruth

            truth = SimTruth.of(store)
        rows = []
        for name, c in (
            ("ranges 30 m, then 60 m (stage)", cfg),
            ("one range, 60 m (peer)", dataclasses.replace(cfg, submap_ranges_m=(60.0,))),
        ):
            t1 = time.perf_counter()
            results = [register_node(store, sc, r, k, target, c) for r, k in picked]
            seconds = time.perf_counter() - t1
            row = {
                "setting": name,
                "nodes": len(results),
                "nodes_per_s": len(results) / seconds,
                "accepted": sum(u.accepted for u in results),
                "degenerate": sum(u.degenerate for u in results),
            }
            if truth is not None:
                ok = [u for u in results if u.accepted]
                err = np.array(
                    [
                        np.linalg.norm(
                            u.T_map_vehicle[:2, 3]
                            - truth.map_poses_at(runs[u.run].run, runs[u.run].t[[u.node]])[0, :2, 3]
                        )
                        for u in ok
                    ]
                )
                row["rms_error_m"] = rms(err)
                row["rms_error_m_well_constrained"] = rms(err[[not u.degenerate for u in ok]])
            rows.append(row)
        print(f"{os.cpu_count()} cores; DSM target built once in {target_s:.1f} s; {len(picked)} nodes of {len(todo)}")
        for row in rows:
            print(" | ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        ratio = rows[0]["nodes_per_s"] / rows[1]["nodes_per_s"]
        print(f"stage / peer nodes per second: {ratio:.2f}")
        print(json.dumps({"rows": rows, "target_s": target_s, "speed_ratio": ratio}))


if __name__ == "__main__":
    main(sys.argv[1:])
