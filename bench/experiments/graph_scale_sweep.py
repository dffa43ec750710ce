"""The odometry-scale refinement of the self-consistent graph, swept on a store's saved loops.

    .venv/bin/python bench/experiments/graph_scale_sweep.py STORE [--city]

Re-solves the graph of STORE (which must hold `graphs/self_consistent/`) with its saved accepted
loop closures instead of running loop GICP again, for several refinement settings, and prints the
consistency and absolute error against the simulator's truth (docs/graph.md quotes the output).
``--city`` runs only "no refinement" and the default, as a city graph takes minutes per solve.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import geoalign.graph.build as build
from geoalign.evaluate.truth.graph import graph_truth_report
from geoalign.graph.config import GraphConfig, OdometryNoise
from geoalign.graph.stage import read_loop_closures
from geoalign.io.store import DatasetStore

SWEEP = [(0, 0.01), (1, 0.002), (2, 0.002), (3, 0.002), (2, 0.001), (2, 0.003), (2, 0.005), (4, 0.001)]


def main(argv: list[str]) -> None:
    store = DatasetStore.open(argv[0])
    loops = read_loop_closures(store)
    build._verify_loops = lambda *args, **kwargs: list(loops)  # the saved loops instead of GICP
    settings = [(0, 0.01), (3, 0.001)] if "--city" in argv else SWEEP
    for refinements, along in settings:
        t0 = time.perf_counter()
        cfg = GraphConfig(scale_refinements=refinements, odometry_scaled=OdometryNoise(translation_per_m=along))
        result = build.build_self_consistent_graph(store, cfg)
        rep = graph_truth_report(store, [r.t for r in result.runs], result.T)
        print(
            f"refinements {refinements}, along-track {100 * along:.1f} %·d: consistency "
            f"{rep['consistency_rms_m']:.4f} m {rep['consistency_rms_deg']:.4f} deg, absolute "
            f"{rep['abs_error_rms_m']:.3f} m, loops {len(loops)} pruned {len(result.pruned)}, "
            f"{time.perf_counter() - t0:.0f} s, scales {[round(r.scale, 5) for r in result.runs]}",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:])
