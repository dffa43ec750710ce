"""The vehicle-to-map error at degenerate nodes, at their neighbours and elsewhere, from a
finished stage's saved files (for stores aligned before the report carried the neighbours).

    .venv/bin/python bench/experiments/v2m_neighbours.py STORE
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map_stage import NEIGHBOURS_M, near_flagged
from geoalign.graph.metrics import absolute_errors, rms
from geoalign.graph.stage import read_graph_poses
from geoalign.io.store import DatasetStore
from geoalign.io.tables import read_table
from geoalign.sim.truth import SimTruth


def main(argv: list[str]) -> None:
    store = DatasetStore.open(argv[0])
    truth = SimTruth.of(store)
    sc, mc = read_graph_poses(store), read_graph_poses(store, "vehicle_to_map", kind="aligned")
    nodes = read_table(store.stage_dir("aligned", "vehicle_to_map") / "nodes.parquet")
    errs, degs, nears = [], [], []
    for run in store.run_names:
        err, _ = absolute_errors(mc[run]["T"], truth.map_poses_at(run, mc[run]["t"]))
        deg = np.zeros(len(err), dtype=bool)
        for k in nodes["node"][(nodes["run"] == run) & nodes["degenerate"].astype(bool)]:
            deg[int(k):int(k) + 10] = True  # as the stage's report: the node's 1 s submap window
        errs.append(err), degs.append(deg), nears.append(near_flagged(sc[run]["T"][:, :3, 3], deg, NEIGHBOURS_M))
    e, d, n = map(np.concatenate, (errs, degs, nears))
    print(f"all {rms(e):.4f} m | degenerate {rms(e[d]):.4f} m ({d.sum()} nodes) | neighbours within "
          f"{NEIGHBOURS_M:.0f} m {rms(e[n]):.4f} m ({n.sum()}) | elsewhere {rms(e[~d]):.4f} m")


if __name__ == "__main__":
    main(sys.argv[1:])
