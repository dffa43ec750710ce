"""The benchmark's tracked row at several matcher sigma floors (docs/notes/tracking.md, *The sigma
floor after the calibration scale*).

    .venv/bin/python bench/experiments/track_sigma_floor.py STORE MODEL --cells 0.1 0.25 0.4

STORE is a benchmark's world (simulator truth, a held-out region), MODEL a model folder with its
calibration (the benchmark's `OUT/models/<name>`). Every run is tracked as the benchmark's tracked
row tracks it (labels truth, from (2, -2 m, 2.5 deg) off) with `TrackerConfig(sigma_floor_cells=C)`
and nothing else changed; one JSON line per floor: the pooled held-out RMS and P99 (longitudinal,
lateral m, yaw deg) and per run the whole-run and held-out filtered NEES and the losses.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign import api  # noqa: E402
from geoalign.evaluate.benchmark import TRACK_START_OFFSET  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.track.config import TrackerConfig  # noqa: E402

TO_DEG = np.array([1.0, 1.0, 180.0 / np.pi])


def tracked_row(store: Path, model: Path, cells: float, scratch: Path) -> dict:
    parts, runs = [], {}
    for run in DatasetStore.open(store).run_names:
        res = api.track_run(
            store=store,
            model=model,
            run=run,
            labels="truth",
            start_offset=TRACK_START_OFFSET,
            out=scratch / f"{cells}-{run}",
            figure=False,
            config=TrackerConfig(sigma_floor_cells=cells),
        )
        parts.append(res.held_out_errors())
        r = res.report
        runs[run] = {
            "nees_filtered": round(r["nees_filtered"], 2),
            "nees_filtered_held_out": None
            if r.get("nees_filtered_held_out") is None
            else round(r["nees_filtered_held_out"], 2),
            "losses": r["losses"],
        }
    errors = np.concatenate(parts)
    return {
        "cells": cells,
        "held_out_frames": len(errors),
        "rms_lon_lat_yaw": [round(float(v), 3) for v in np.sqrt(np.mean(errors**2, axis=0)) * TO_DEG],
        "p99_lon_lat_yaw": [round(float(v), 3) for v in np.percentile(np.abs(errors), 99, axis=0) * TO_DEG],
        "runs": runs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("store", type=Path)
    ap.add_argument("model", type=Path)
    ap.add_argument("--cells", type=float, nargs="+", default=[0.1, 0.25, 0.4])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        for cells in args.cells:
            print(json.dumps(tracked_row(args.store, args.model, cells, Path(scratch))), flush=True)


if __name__ == "__main__":
    main()
