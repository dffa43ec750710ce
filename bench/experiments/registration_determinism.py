"""Whether vehicle-to-map's decisions depend on load: the same registrations run several times,
single- and multi-threaded, in this process, in a local process pool and on Ray, with and without
a CPU hog beside them (docs/reliability.md, Determinism).

    .venv/bin/python bench/experiments/registration_determinism.py STORE [--every 30] [--hog 2] [--no-ray]

STORE must hold `graphs/self_consistent/` (e.g. `geoalign simulate --preset tiny` then
`geoalign graph`). Registers every ``--every``-th node of every run (``register_all``, the stage's
own loop) in each setting below, and compares every run with the first of its thread count: the
accepted set, the submap range each node chose (the ladder), and the poses (bit-identical or the
largest difference). ``--hog N`` starts N busy processes for the runs marked "under load".
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.node_result import NodeResult  # noqa: E402
from geoalign.align.vehicle_to_map import VehicleToMapConfig, register_all  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.stage import load_self_consistent  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.parallel import ExecutorConfig, open_executor  # noqa: E402


def _burn(stop) -> None:  # a CPU hog: spins until told to stop
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


class Hog:
    """``n`` busy processes while inside the ``with``."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.ctx = multiprocessing.get_context("spawn")
        self.stop = self.ctx.Event()
        self.procs: list = []

    def __enter__(self) -> Hog:
        self.procs = [self.ctx.Process(target=_burn, args=(self.stop,)) for _ in range(self.n)]
        for p in self.procs:
            p.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for p in self.procs:
            p.join()


def run(store, sc, cfg, where: ExecutorConfig, hog: int) -> tuple[list[NodeResult], float]:
    with open_executor(where) as ex, Hog(hog):
        t0 = time.perf_counter()
        results = register_all(store, sc, cfg, executor=ex)
        return results, time.perf_counter() - t0


def compare(a: list[NodeResult], b: list[NodeResult]) -> str:
    acc_a = {(u.run, u.node) for u in a if u.accepted}
    acc_b = {(u.run, u.node) for u in b if u.accepted}
    ranges = sum(1 for u, v in zip(a, b) if u.range_m != v.range_m)
    Ta, Tb = np.array([u.T_map_vehicle for u in a]), np.array([u.T_map_vehicle for u in b])
    same = np.array_equal(Ta, Tb)
    return (
        f"accepted sets equal: {acc_a == acc_b} ({len(acc_a)} vs {len(acc_b)}), ladder choices differing: {ranges}, "
        f"poses bit-identical: {same}, largest pose difference {float(np.abs(Ta - Tb).max()):.2e}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("store")
    ap.add_argument("--every", type=int, default=30)
    ap.add_argument("--hog", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    store = DatasetStore.open(args.store)
    sc = load_self_consistent(store, GraphConfig())
    base = VehicleToMapConfig(every=args.every)
    settings = [  # (threads per registration, executor, hog)
        (1, ExecutorConfig(workers=1), 0),
        (1, ExecutorConfig(workers=1), args.hog),
        (1, ExecutorConfig(workers=2), 0),
        (1, ExecutorConfig(workers=2), args.hog),
        *([] if args.no_ray else [(1, ExecutorConfig(kind="ray", workers=2), args.hog)]),
        (2, ExecutorConfig(workers=1), 0),
        (2, ExecutorConfig(workers=1), 0),
        (2, ExecutorConfig(workers=1), args.hog),
    ]
    first: dict[int, list[NodeResult]] = {}
    for threads, where, hog in settings:
        cfg = dataclasses.replace(base, registration=dataclasses.replace(base.registration, num_threads=threads))
        results, seconds = run(store, sc, cfg, where, hog)
        label = f"{threads} thread(s), {where.kind} x{where.workers}{', under load' if hog else ''}"
        versus = compare(first[threads], results) if threads in first else "(reference)"
        first.setdefault(threads, results)
        print(f"{label}: {len(results)} registrations in {seconds:.1f} s; {versus}", flush=True)


if __name__ == "__main__":
    main()
