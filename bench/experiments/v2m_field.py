"""How registrations enter the map-consistent graph: pose priors at the car or measurements of the
correction field where their features are (docs/vehicle-to-map.md, *Correction field*).

    .venv/bin/python bench/experiments/v2m_field.py STORE [VARIANT ...]

STORE must hold `graphs/self_consistent/` and simulator truth. The stage's registrations (range
ladder, feature centres) run once and are cached in STORE/.v2m_ladder_nodes.pkl; every variant
re-solves only the graph. A VARIANT is `pose`, `field` or `field:key=value,...` with FieldConfig
keys (e.g. `field:correlation_m=300`); default: pose, field and the field-prior sweep of the docs.
Prints the map-consistent RMS against the map-frame truth, at degenerate nodes, their neighbours
and elsewhere, and how honest the sigmas are (RMS error / sigma; 1 is honest).
"""

from __future__ import annotations

import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.correction_field import FieldConfig
from geoalign.align.vehicle_to_map import VehicleToMapConfig, map_consistent_graph, register_all
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import SelfConsistentGraph, load_self_consistent
from geoalign.io.store import DatasetStore
from geoalign.progress import RichProgress

SWEEP = (
    "pose",
    "field",
    "field:correlation_m=300",
    "field:correlation_m=100",
    "field:sigma_m=0.25",
    "field:sigma_m=1",
    "field:spacing_m=40",
    "field:spacing_m=60",
    "field:correlation_m=300,spacing_m=40",
)


def variant(spec: str) -> VehicleToMapConfig:
    name, _, kv = spec.partition(":")
    fc = FieldConfig(**{k: float(v) for k, v in (x.split("=") for x in kv.split(",") if x)})
    return VehicleToMapConfig(unaries=name, correction=fc)


@dataclass(frozen=True)
class StageInputs:
    """What the vehicle-to-map experiments re-solve from: the store, the saved self-consistent
    graph (its nodes, poses and loop closures) and the stage's first-pass registrations."""

    store: DatasetStore
    sc: SelfConsistentGraph
    results: list

    @property
    def runs(self) -> list:
        return self.sc.runs

    @property
    def T_sc(self) -> list:
        return self.sc.T

    @property
    def loops(self) -> list:
        return self.sc.loops


def stage_inputs(root: Path, graph_cfg: GraphConfig) -> StageInputs:
    """The stage's inputs; its node registrations (default config) run once and cached in STORE."""
    store = DatasetStore.open(root)
    sc = load_self_consistent(store, graph_cfg)
    cache = root / ".v2m_ladder_nodes.pkl"
    if not cache.is_file():
        with RichProgress().running() as progress:
            cache.write_bytes(pickle.dumps(register_all(store, sc, VehicleToMapConfig(), progress=progress)))
    return StageInputs(store, sc, pickle.loads(cache.read_bytes()))


def main(argv: list[str]) -> None:
    gcfg = GraphConfig()
    x = stage_inputs(Path(argv[0]), gcfg)
    store, sc, results = x.store, x.sc, x.results
    for spec in argv[1:] or SWEEP:
        cfg = variant(spec)
        t0 = time.perf_counter()
        poses, sigmas, pruned = map_consistent_graph(sc, results, gcfg, cfg)
        t = v2m_truth_report(store, sc.runs, sc.T, poses, results, cfg.tau_s, sigmas)
        print(
            f"{spec:40s} RMS {t['map_consistent_rms_m']:.4f} m {t['map_consistent_rms_deg']:.4f} deg | degenerate "
            f"{t['map_consistent_rms_m_at_degenerate']:.4f} | neighbours {t['map_consistent_rms_m_near_degenerate']:.4f} "
            f"| elsewhere {t['map_consistent_rms_m_elsewhere']:.4f} | error/sigma {t['map_consistent_error_over_sigma']:.2f} "
            f"({t['map_consistent_error_over_sigma_at_degenerate']:.2f}) | pruned {len(pruned)} | "
            f"{time.perf_counter() - t0:.0f} s",
            flush=True,
        )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
