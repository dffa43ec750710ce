"""The correction-field solve: Gauss-Newton driven from Python against gtsam's own
Levenberg-Marquardt, on the same graph and the same number of iterations, in one run.

    .venv/bin/python bench/bench_field_solve.py STORE [--iterations N]

STORE must hold `graphs/self_consistent/`; the stage's registrations are taken from
STORE/.v2m_ladder_nodes.pkl (written by bench/experiments/v2m_field.py) or registered here.
The graph has one Python CustomFactor per registration; inside gtsam's optimizers each costs far
more than when linearised from Python (docs/vehicle-to-map.md, *Correction field*). Prints seconds
per iteration for both and the ratio, and the final graph error of each (they should agree).
"""

from __future__ import annotations

import pickle
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoalign.align.correction_field import solve_with_field
from geoalign.align.vehicle_to_map import VehicleToMapConfig, map_consistent_base, register_all
from geoalign.graph.config import GraphConfig
from geoalign.graph.solve import optimize, optimize_python_factors
from geoalign.graph.stage import load_self_consistent
from geoalign.io.store import DatasetStore


def main(argv: list[str]) -> None:
    root = Path(argv[0])
    iterations = int(argv[argv.index("--iterations") + 1]) if "--iterations" in argv else 2
    store, gcfg, cfg = DatasetStore.open(root), GraphConfig(), VehicleToMapConfig()
    sc = load_self_consistent(store, gcfg)
    cache = root / ".v2m_ladder_nodes.pkl"
    if not cache.is_file():
        cache.write_bytes(pickle.dumps(register_all(store, sc, cfg)))
    use = [u for u in pickle.loads(cache.read_bytes()) if u.accepted]
    graph, initial = map_consistent_base(sc, gcfg, cfg)
    seconds = {}
    for name, solver in (
        ("python Gauss-Newton (stage)", optimize_python_factors),
        ("gtsam Levenberg-Marquardt", optimize),
    ):
        t0 = time.perf_counter()
        # the robust solve runs twice (Huber, then Cauchy): 2 x iterations in all
        final, values, _, _ = solve_with_field(
            graph,
            initial,
            use,
            sc.T,
            cfg.correction,
            (cfg.huber_k, cfg.cauchy_k),
            cfg.prune_chi2,
            iterations,
            gcfg.stack_mb,
            max(cfg.submap_ranges_m),
            solver,
        )
        seconds[name] = (time.perf_counter() - t0) / (2 * iterations)
        print(
            f"{name:30s} {seconds[name]:8.2f} s per iteration, final error {final.error(values):.1f} "
            f"({sum(len(r) for r in sc.runs)} poses, {len(use)} registrations)",
            flush=True,
        )
    gn, lm = seconds.values()
    print(f"ratio LM / Gauss-Newton per iteration: {lm / gn:.1f}")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
