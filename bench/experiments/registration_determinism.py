"""How far small_gicp's thread-order noise moves a vehicle-to-map registration, and what one
thread costs: docs/reliability.md (Limits).

    .venv/bin/python bench/experiments/registration_determinism.py STORE [--nodes 10]

STORE must hold `graphs/self_consistent/` (e.g. `geoalign simulate --preset tiny` then
`geoalign graph`). Registers every 60th node of the first run twice with 2 threads and twice with
1, and prints the largest difference between the two runs of each and the time of the second.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import VehicleToMapConfig, dsm_target_for, register_node  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.stage import load_self_consistent  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402


def main(argv: list[str]) -> None:
    store = DatasetStore.open(argv[0])
    n = int(argv[argv.index("--nodes") + 1]) if "--nodes" in argv else 10
    sc = load_self_consistent(store, GraphConfig())
    nodes = [(0, k) for k in range(0, len(sc.runs[0]), 60)][:n]
    for threads in (2, 1):
        base = VehicleToMapConfig()
        cfg = dataclasses.replace(base, registration=dataclasses.replace(base.registration, num_threads=threads))
        target = dsm_target_for(store, sc.T, cfg)
        runs, seconds = [], 0.0
        for _ in range(2):
            t0 = time.perf_counter()
            runs.append(np.array([register_node(store, sc, r, k, target, cfg).T_map_vehicle for r, k in nodes]))
            seconds = time.perf_counter() - t0
        diff = float(np.abs(runs[0] - runs[1]).max())
        print(
            f"{threads} thread(s): {seconds:.2f} s for {len(nodes)} registrations; two runs bit-identical: "
            f"{np.array_equal(runs[0], runs[1])}, largest difference {diff:.2e}",
            flush=True,
        )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
