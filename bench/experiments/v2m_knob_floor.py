"""Which of the hard variant's knobs sets vehicle-to-map's floor: the hard `tiny` world of one seed
simulated with one group of knobs back at the preset's default (leave-one-out), its graph built,
then every node registered from its true pose (`v2m_target_truth.py`); one JSON line per group
(docs/notes/vehicle-to-map.md, *What sets the hard worlds' floor*).

    .venv/bin/python bench/experiments/v2m_knob_floor.py SEED OUT_DIR [--groups aerial,misregistration,cars,hills,lidar]

Stores go to OUT_DIR/hard<SEED>-no-<group> (reused when there).
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.api import build_graph  # noqa: E402
from geoalign.config import SimConfig, load_sim_preset  # noqa: E402
from geoalign.parallel import ExecutorConfig  # noqa: E402
from geoalign.sim.world import simulate  # noqa: E402

GROUPS = ("aerial", "misregistration", "cars", "hills", "lidar")


def without(group: str, hard: SimConfig, base: SimConfig) -> SimConfig:
    """The hard world's config with ``group`` back at the preset's default."""
    if group in ("aerial", "misregistration", "lidar"):
        return dataclasses.replace(hard, **{group: getattr(base, group)})
    if group == "hills":
        return dataclasses.replace(hard, world=dataclasses.replace(hard.world, hill_sigma_m=base.world.hill_sigma_m))
    if group == "cars":  # parked cars that moved between the epochs, and the traffic
        world = dataclasses.replace(hard.world, moved_car_fraction=base.world.moved_car_fraction)
        return dataclasses.replace(hard, world=world, drives=base.drives)
    raise SystemExit(f"unknown group {group!r}; choose from {', '.join(GROUPS)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seed", type=int)
    ap.add_argument("out", type=Path)
    ap.add_argument("--groups", default=",".join(GROUPS))
    args = ap.parse_args()
    base, hard = load_sim_preset("tiny", args.seed), load_sim_preset("tiny", args.seed, "hard")
    truth_script = Path(__file__).with_name("v2m_target_truth.py")
    for group in args.groups.split(","):
        path = args.out / f"hard{args.seed}-no-{group}"
        if not path.exists():
            simulate(without(group, hard, base), path)
        build_graph(store=path, executor=ExecutorConfig())
        run = subprocess.run([sys.executable, str(truth_script), str(path)], capture_output=True, text=True, check=True)
        print(f'{{"without": "{group}", "result": {run.stdout.strip().splitlines()[-1]}}}', flush=True)


if __name__ == "__main__":
    main()
