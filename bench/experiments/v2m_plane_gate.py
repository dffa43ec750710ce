"""Vehicle-to-map on default worlds with the plane gate at other values: does a registration
rejected for a point-to-plane RMS just over 0.30 m carry information that the degenerate stretches
lack (docs/notes/vehicle-to-map.md, *The plane gate on the default worlds*)?

    .venv/bin/python bench/experiments/v2m_plane_gate.py STORE [STORE ...] --gates 0.3 0.4

STORE must hold `graphs/self_consistent/` and simulator truth; nothing is written to it. For each
store and gate (``RegistrationConfig.max_plane_rmse_m`` of the stage's registrations, everything
else the default) the stage runs in memory and one line is printed: the map-consistent RMS, at
degenerate nodes, error / sigma over all nodes, and the accepted registrations of the first pass.
Then per gate the median and the worst over the stores.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.vehicle_to_map import VehicleToMapConfig  # noqa: E402
from geoalign.align.vehicle_to_map_stage import align_vehicle_to_map  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.parallel import ExecutorConfig  # noqa: E402
from geoalign.progress import NullProgress  # noqa: E402


def stage_row(root: Path, gate: float) -> dict[str, float]:
    base = VehicleToMapConfig()
    cfg = dataclasses.replace(base, registration=dataclasses.replace(base.registration, max_plane_rmse_m=gate))
    store = DatasetStore.open(root)
    r = align_vehicle_to_map(store, GraphConfig(), cfg, NullProgress(), executor=ExecutorConfig())
    rep = v2m_truth_report(store, r.sc.runs, r.sc.T, r.poses, r.results, cfg.tau_s, r.sigmas)
    return {
        "rms": rep["map_consistent_rms_m"],
        "degenerate": rep.get("map_consistent_rms_m_at_degenerate", float("nan")),
        "eos": rep["map_consistent_error_over_sigma"],
        "accepted": sum(u.accepted for u in r.first_pass),
        "registrations": len(r.first_pass),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--gates", type=float, nargs="+", default=[0.3, 0.4], help="max_plane_rmse_m values (m)")
    args = ap.parse_args()
    rms: dict[float, list[float]] = {g: [] for g in args.gates}
    for root in args.stores:
        cells = []
        for gate in args.gates:
            row = stage_row(root, gate)
            rms[gate].append(row["rms"])
            cells.append(
                f"gate {gate:g}: {row['rms']:.4f} m (degenerate {row['degenerate']:.3f}, e/s {row['eos']:.2f}, "
                f"{row['accepted']}/{row['registrations']} accepted)"
            )
        print(f"{root.name}: " + "; ".join(cells), flush=True)
    for gate, values in rms.items():
        v = np.array(values)
        print(f"gate {gate:g}: median {np.median(v):.4f} m, worst {v.max():.4f} m over {len(v)} stores")


if __name__ == "__main__":
    main()
