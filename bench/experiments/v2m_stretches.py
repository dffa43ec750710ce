"""How consecutive degenerate registrations should weigh in the map-consistent graph
(docs/notes/vehicle-to-map.md, *Shared stretches: off by default*).

    .venv/bin/python bench/experiments/v2m_stretches.py STORE [STORE ...]

The stage's registrations per store (cached by v2m_scale.py in STORE/.v2m_scale_cache.pkl), the
graph re-solved with each degenerate registration's covariance scaled by: its stretch's length N
(``shared_stretches``), nothing, the stretch's members within the registration's submap range
(or twice it) of driving distance, and √N. Prints the map-consistent RMS against the truth and
error / sigma at degenerate nodes / their neighbours / elsewhere.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from itertools import groupby
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_scale import registrations, row

import geoalign.align.vehicle_to_map as v2m
from geoalign.align.node_result import NodeResult
from geoalign.io.store import DatasetStore


def scaled_within(results: list[NodeResult], T: list[np.ndarray], reach: Callable[[NodeResult], float]):
    """Each degenerate registration's covariance times the number of its stretch's members within
    ``reach(u)`` metres of driving distance of it."""
    out = list(results)
    order = sorted(range(len(results)), key=lambda i: (results[i].run, results[i].node))
    for (run, degenerate), block in groupby(order, key=lambda i: (results[i].run, results[i].degenerate)):
        stretch = list(block)
        if not degenerate:
            continue
        xy = T[run][:, :2, 3]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        at = np.array([s[results[j].node] for j in stretch])
        for j, p in zip(stretch, at):
            n = int(np.sum(np.abs(at - p) <= reach(results[j])))
            out[j] = dataclasses.replace(results[j], covariance=results[j].covariance * n)
    return out


def main(paths: list[str]) -> None:
    whole = v2m.shared_stretches
    for path in paths:
        store = DatasetStore.open(path)
        res = registrations(store)
        sc = res.coarse.sc if res.coarse is not None else res.sc
        shared = dataclasses.replace(res.cfg, degenerate_stretches_shared=True)
        variants: dict[str, Callable[[list[NodeResult]], list[NodeResult]]] = {
            "x N": whole,
            "off": lambda r: r,
            "x N within range": lambda r, T=sc.T: scaled_within(r, T, lambda u: u.range_m),
            "x N within 2 range": lambda r, T=sc.T: scaled_within(r, T, lambda u: 2 * u.range_m),
            "x sqrt N": lambda r: [
                dataclasses.replace(u, covariance=u.covariance * np.sqrt(w.covariance[0, 0] / u.covariance[0, 0]))
                for u, w in zip(r, whole(r))
            ],
        }
        print(path)
        for name, fn in variants.items():
            v2m.shared_stretches = fn
            try:
                print(f"  {name:20s}", row(store, res, res.results, shared), flush=True)
            finally:
                v2m.shared_stretches = whole


if __name__ == "__main__":
    main(sys.argv[1:])
