"""Truth evaluation: what a simulated store's ``truth/`` says about each stage's result.

The pipeline never imports this package (nor ``geoalign.sim``); the CLI, the library API and the
benchmark pass ``truth_judge(stage, store)`` to a stage, which adds the truth report entries and
figures to its output when the store has truth (and gets ``None``, so nothing, when it has not).
"""

from __future__ import annotations

from geoalign.evaluate.truth.graph import judge_graph
from geoalign.evaluate.truth.map_to_vehicle import judge_map_to_vehicle
from geoalign.evaluate.truth.vehicle_to_map import judge_vehicle_to_map
from geoalign.io.stage import STAGES, Judge
from geoalign.io.store import DatasetStore

_JUDGES = {"graph": judge_graph, "vehicle-to-map": judge_vehicle_to_map, "map-to-vehicle": judge_map_to_vehicle}


def truth_judge(stage: str, store: DatasetStore) -> Judge | None:
    """The truth evaluation of ``stage`` on ``store``, or None for a store without truth."""
    if stage not in STAGES:
        raise KeyError(stage)
    return _JUDGES[stage](store) if store.has_truth else None
