"""Config files for the stages: one YAML file with a section per stage, each listing only what
differs from that stage's defaults (unknown keys are an error, as in the simulator presets).

```yaml
graph:            # GraphConfig (geoalign/graph/config.py)
  node_every: 2
vehicle_to_map:   # VehicleToMapConfig (geoalign/align/vehicle_to_map.py)
  every: 5
map_to_vehicle:   # MapToVehicleConfig (geoalign/align/map_to_vehicle.py)
  tile_m: 40.0
localizer:        # LocalizerConfig (geoalign/localize/config.py), over the --preset
  steps: 600
```

Every stage writes the config it ran with as ``config.yaml`` beside its output, in this form, so
a finished stage's file can be edited and given back with ``--config``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from geoalign.align.map_to_vehicle import MapToVehicleConfig
from geoalign.align.vehicle_to_map import VehicleToMapConfig
from geoalign.config import from_dict
from geoalign.errors import GeoalignError
from geoalign.graph.config import GraphConfig

SECTIONS = ("graph", "vehicle_to_map", "map_to_vehicle", "localizer")


@dataclass(frozen=True)
class StageConfigs:
    """The settings of every stage of a run; ``localizer`` holds overrides of the localizer preset."""

    graph: GraphConfig = field(default_factory=GraphConfig)
    vehicle_to_map: VehicleToMapConfig = field(default_factory=VehicleToMapConfig)
    map_to_vehicle: MapToVehicleConfig = field(default_factory=MapToVehicleConfig)
    localizer: dict[str, Any] = field(default_factory=dict)

    def for_method(self, method: str) -> VehicleToMapConfig | MapToVehicleConfig:
        if method == "vehicle-to-map":
            return self.vehicle_to_map
        if method == "map-to-vehicle":
            return self.map_to_vehicle
        raise GeoalignError(f"unknown method {method!r}; use vehicle-to-map or map-to-vehicle")


def read_config_file(path: str | os.PathLike | None) -> StageConfigs:
    """The stage configs of a YAML file (defaults for missing sections); defaults without a file."""
    if path is None:
        return StageConfigs()
    p = Path(path)
    if not p.is_file():
        raise GeoalignError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise GeoalignError(f"{p}: invalid YAML{at}") from exc
    if not isinstance(data, dict):
        raise GeoalignError(f"{p}: expected sections {', '.join(SECTIONS)}, got a {type(data).__name__}")
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise GeoalignError(f"{p}: unknown section(s) {unknown}; use {', '.join(SECTIONS)}")
    try:
        return StageConfigs(
            graph=from_dict(GraphConfig, data.get("graph"), f"{p}: graph"),
            vehicle_to_map=from_dict(VehicleToMapConfig, data.get("vehicle_to_map"), f"{p}: vehicle_to_map"),
            map_to_vehicle=from_dict(MapToVehicleConfig, data.get("map_to_vehicle"), f"{p}: map_to_vehicle"),
            localizer=dict(data.get("localizer") or {}),
        )
    except TypeError as exc:  # a section that is not a mapping, or a value of the wrong shape
        raise GeoalignError(f"{p}: {exc}") from exc
