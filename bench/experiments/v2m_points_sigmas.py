"""Do the map-consistent sigmas against a target gridded from airborne points say how far off the
poses are, when neighbouring registrations' errors are taken as correlated
(``VehicleToMapConfig.points_error_correlation``; docs/notes/vehicle-to-map.md, *Sigmas against
a target gridded from points*)?

    .venv/bin/python bench/experiments/v2m_points_sigmas.py STORE [STORE ...] [--rho 0,0.6,0.9] [--reach 20,35,50]

STORE must hold `graphs/self_consistent/` and simulator truth; the stage runs once per store with
defaults and is cached as in v2m_stretch_sigmas.py (STORE/.v2m_stage_result.pkl). Its
registrations are then solved again with each (rho0, reach) and the error / sigma RMS of the
map-consistent poses printed at degenerate nodes, near them and elsewhere; the poses are the same
in every solve (asserted). Stores whose target is the DSM as it is (not gridded from points) are
unaffected by the setting, and said so.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_stretch_sigmas import KINDS, print_pooled, stage_result  # noqa: E402

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", nargs="+", type=Path)
    parser.add_argument("--rho", type=_floats, default=[0.0, 0.6, 0.9])
    parser.add_argument("--reach", type=_floats, default=[20.0, 35.0, 50.0])
    args = parser.parse_args()
    graph_cfg = GraphConfig()
    settings = [(0.0, args.reach[0])] + [(r, L) for r in args.rho if r > 0 for L in args.reach]
    table: dict[tuple[float, float], list[list[float]]] = {s: [] for s in settings}
    for root in args.stores:
        store = DatasetStore.open(root)
        result = stage_result(store, graph_cfg)
        from_points = result.target is not None and result.target.from_points
        print(f"{root.name}: target {'gridded from airborne points' if from_points else 'the DSM as it is'}")
        sc = result.coarse.sc if result.coarse is not None else result.sc
        poses_0 = None
        for rho, reach in settings:
            cfg = dataclasses.replace(result.cfg, points_error_correlation=rho, points_error_reach_m=reach)
            poses, sigmas, _ = v2m.map_consistent_graph(
                sc, result.results, graph_cfg, cfg, target_from_points=from_points
            )
            poses_0 = poses if poses_0 is None else poses_0
            assert all(np.array_equal(a, b) for a, b in zip(poses, poses_0)), "the sigmas must not move the poses"
            rep = v2m_truth_report(store, result.sc.runs, result.sc.T, poses, result.first_pass, cfg.tau_s, sigmas)
            row = [rep.get(key, float("nan")) for _, key in KINDS]
            table[(rho, reach)].append(row)
            print(
                f"  rho0 {rho:.2f} reach {reach:3.0f} m: error / sigma "
                + ", ".join(f"{name} {v:.2f}" for (name, _), v in zip(KINDS, row))
                + f", all {rep['map_consistent_error_over_sigma']:.2f}  (RMS {rep['map_consistent_rms_m']:.4f} m)",
                flush=True,
            )
    for rho, reach in settings:
        print_pooled(f"rho0 {rho:.2f} reach {reach:3.0f} m", table[(rho, reach)])


if __name__ == "__main__":
    main()
