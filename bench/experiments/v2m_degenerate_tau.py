"""Vehicle-to-map's step 5 (degenerate registrations run again from the map-consistent poses) with
longer submaps: the spins in [t_k, t_k + tau] for tau 1 s (the stage's), 2 s, 3 s, at the
degenerate nodes only. Everything before step 5 is the stored stage result's.

Run: ``python bench/experiments/v2m_degenerate_tau.py --taus 1,2,3 STORE [STORE ...]``, each STORE a
simulated world with its self-consistent graph (e.g. from ``bench/bench_seeds.py``); the stage runs
once per store and is cached as in v2m_stretch_sigmas.py (``STORE/.v2m_stage_result.pkl``). Prints
per store and tau the map-consistent RMS against the truth, at degenerate nodes, and error/sigma
there / near / elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_stretch_sigmas import stage_result  # noqa: E402

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
from geoalign.align.vehicle_to_map_stage import VehicleToMapResult  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.parallel import ExecutorConfig, using  # noqa: E402


def row(store: DatasetStore, res: VehicleToMapResult, tau_s: float, graph_cfg: GraphConfig) -> str:
    sc = res.coarse.sc if res.coarse is not None else res.sc
    cfg = dataclasses.replace(res.cfg, tau_s=tau_s)  # only the submaps read tau_s, not the graph
    with using(ExecutorConfig()) as ex:
        target = v2m.dsm_target(store, sc.T, res.cfg)
        results, again = v2m.with_degenerate_reregistered(store, sc, res.first_pass, graph_cfg, cfg, None, ex, target)
        poses, sigmas, _ = v2m.map_consistent_graph(sc, results, graph_cfg, cfg, executor=ex)
    # degenerate = as the first pass found them (the stage's tau), so every tau is judged on the same nodes
    rep = v2m_truth_report(store, res.sc.runs, res.sc.T, poses, res.first_pass, res.cfg.tau_s, sigmas)
    keys = ("at_degenerate", "near_degenerate", "elsewhere")
    eos = " / ".join(f"{rep.get('map_consistent_error_over_sigma_' + k, float('nan')):.2f}" for k in keys)
    return (
        f"tau {tau_s:g} s: RMS {rep['map_consistent_rms_m']:.4f} m, at degenerate "
        f"{rep.get('map_consistent_rms_m_at_degenerate', float('nan')):.3f} m, reruns kept {len(again)}, "
        f"error/sigma degenerate / near / elsewhere {eos}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", nargs="+")
    parser.add_argument("--taus", default="1,2,3")
    args = parser.parse_args()
    taus = [float(t) for t in args.taus.split(",")]
    graph_cfg = GraphConfig()
    for root in args.stores:
        store = DatasetStore.open(root)
        res = stage_result(store, graph_cfg)
        for tau in taus:
            print(Path(root).name, row(store, res, tau, graph_cfg), flush=True)


if __name__ == "__main__":
    main()
