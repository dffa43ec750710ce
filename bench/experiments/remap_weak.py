"""Solution remapping of weak directions (``RegistrationConfig.remap_weak``) through both
alignments, against the defaults (docs/notes/vehicle-to-map.md, *Solution remapping*).

    .venv/bin/python bench/experiments/remap_weak.py STORE [STORE ...] [--methods vehicle-to-map,map-to-vehicle]
    .venv/bin/python bench/experiments/remap_weak.py --hills-world SEED DIR   # tiny with hills only, + graph

Each STORE must hold `graphs/self_consistent/` and simulator truth. Per store and method, the
stage runs with ``remap_weak`` on and then with the defaults (``force``: the store ends with the
default stage outputs), and prints one line per run with the truth report's RMS error (all nodes
and at degenerate ones, vehicle-to-map; the residual, map-to-vehicle) and error / sigma.
``--hills-world`` simulates `tiny` at SEED with only the hard variant's hills (2 m relief, 400 m
wavelength) and builds its graph, the knob world of the notes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.map_to_vehicle import MapToVehicleConfig  # noqa: E402
from geoalign.align.vehicle_to_map import VehicleToMapConfig  # noqa: E402
from geoalign.api import align, build_graph  # noqa: E402
from geoalign.config import from_dict, load_sim_preset  # noqa: E402
from geoalign.parallel import ExecutorConfig  # noqa: E402
from geoalign.sim.world import simulate  # noqa: E402

KEYS = {
    "vehicle-to-map": (
        "map_consistent_rms_m",
        "map_consistent_rms_m_at_degenerate",
        "map_consistent_error_over_sigma_at_degenerate",
        "map_consistent_error_over_sigma_near_degenerate",
        "map_consistent_error_over_sigma_elsewhere",
    ),
    "map-to-vehicle": ("residual_rms_m",),
}


def remapped(cfg):
    return dataclasses.replace(cfg, registration=dataclasses.replace(cfg.registration, remap_weak=True))


def configs(method: str) -> dict[str, object]:
    default = VehicleToMapConfig() if method == "vehicle-to-map" else MapToVehicleConfig()
    return {"remap_weak": remapped(default), "default": default}


def hills_world(seed: int, out: Path) -> None:
    base = load_sim_preset("tiny", seed)
    hills = {"world": {"hill_sigma_m": 2.0, "hill_wavelength_m": 400.0}, "name": "tiny-hills"}
    simulate(from_dict(type(base), hills, "hills", base=base), out)
    build_graph(store=out, executor=ExecutorConfig())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stores", nargs="*", type=Path)
    ap.add_argument("--methods", default="vehicle-to-map,map-to-vehicle")
    ap.add_argument("--hills-world", nargs=2, metavar=("SEED", "DIR"))
    args = ap.parse_args()
    if args.hills_world:
        hills_world(int(args.hills_world[0]), Path(args.hills_world[1]))
    for store in args.stores:
        for method in args.methods.split(","):
            for name, cfg in configs(method).items():
                t0 = time.perf_counter()
                report = align(store=store, method=method, config=cfg, force=True, executor=ExecutorConfig()).report
                row = {"store": str(store), "method": method, "variant": name, "s": round(time.perf_counter() - t0)}
                print(json.dumps(row | {k: report.get(k) for k in KEYS[method]}), flush=True)


if __name__ == "__main__":
    main()
