"""How far the orthophoto is off its labels' frame before and after ``align/orthophoto.py``, on
simulated stores: aligned (in memory; the store is not written) to vehicle-to-map's map-consistent
poses and judged against the DSM's frame (``orthophoto_truth_report``, as that stage's judge), or
with ``--method map-to-vehicle`` to the self-consistent poses and judged as that stage's judge
judges its warped orthophoto (``truth_errors``: unaligned, with the DSM's warp, with its own).

    .venv/bin/python bench/experiments/orthophoto_alignment.py STORE [STORE ...] [--method M] [--set FIELD=VALUE ...]

``--set`` changes a field of ``OrthophotoConfig`` (e.g. ``--set cell_m=0.6 field_reach_m=30``).
One line per store: windows used, the RMS before and after, and the seconds the alignment took.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.align.map_to_vehicle_stage import read_warp_field
from geoalign.align.orthophoto import OrthophotoConfig, align_orthophoto
from geoalign.evaluate.truth.map_to_vehicle import truth_errors, truth_pose_pairs
from geoalign.evaluate.truth.vehicle_to_map import orthophoto_truth_report
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import load_self_consistent, read_trajectories
from geoalign.io.store import DatasetStore


def config_with(settings: list[str]) -> OrthophotoConfig:
    base = OrthophotoConfig()
    changes = {}
    for item in settings:
        name, _, value = item.partition("=")
        if name not in {f.name for f in dataclasses.fields(base)}:
            raise SystemExit(f"OrthophotoConfig has no field {name!r}")
        changes[name] = type(getattr(base, name))(value)
    return dataclasses.replace(base, **changes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--method", default="vehicle-to-map", choices=("vehicle-to-map", "map-to-vehicle"))
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE")
    ap.add_argument(
        "--from-dsm-warp",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="map-to-vehicle: start from the DSM's warp, as the stage does (--no-from-dsm-warp: from the delivered orthophoto)",
    )
    args = ap.parse_args()
    cfg = config_with(args.set)
    for root in args.stores:
        store = DatasetStore.open(root)
        stage = "vehicle-to-map" if args.method == "vehicle-to-map" else "graph"
        trajectories = read_trajectories(store, stage)
        t0 = time.perf_counter()
        start = read_warp_field(store) if args.method == "map-to-vehicle" and args.from_dsm_warp else None
        result = align_orthophoto(store, {tr.run: (tr.t, tr.T) for tr in trajectories}, cfg, start=start)
        seconds = time.perf_counter() - t0
        used = f"windows {sum(t.accepted for t in result.tiles)}/{len(result.tiles)}"
        if args.method == "vehicle-to-map":
            truth = orthophoto_truth_report(store, load_self_consistent(store, GraphConfig()).runs, result.field)
            after = truth.get("orthophoto_residual_rms_m", float("nan"))
            print(
                f"{root}: {used}, off the DSM {truth['orthophoto_unaligned_rms_m']:.3f} -> {after:.3f} m RMS, {seconds:.1f} s"
            )
            continue
        pairs = truth_pose_pairs(store, trajectories)
        dsm_warp = truth_errors(read_warp_field(store), pairs)
        own = truth_errors(read_warp_field(store), pairs, result.field) if result.field is not None else {}
        print(
            f"{root}: {used}, off the drives' frame {dsm_warp['unaligned_rgb_rms_m']:.3f} m RMS, with the DSM's warp "
            f"{dsm_warp['residual_rgb_rms_m']:.3f}, with its own {own.get('residual_rgb_rms_m', float('nan')):.3f}, "
            f"{seconds:.1f} s"
        )


if __name__ == "__main__":
    main()
