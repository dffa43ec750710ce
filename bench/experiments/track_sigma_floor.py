"""The benchmark's tracked row at several matcher sigma floors (docs/notes/tracking.md, *The sigma
floor after the calibration scale*).

    .venv/bin/python bench/experiments/track_sigma_floor.py OUT STORE MODEL --cells 0.1 0.25 0.4 [--tail 8]
    .venv/bin/python bench/experiments/track_sigma_floor.py OUT STORE baseline --modality dsm --preset tiny

STORE is a benchmark's world (simulator truth, a held-out region), MODEL a model folder with its
calibration (the benchmark's `OUT/models/<name>`) or `baseline` (NCC, with `--modality` and
`--preset`). Every run is tracked as the benchmark's tracked row tracks it (labels truth, from
(2, -2 m, 2.5 deg) off, tracks under OUT) with `TrackerConfig(sigma_floor_cells=C)` and nothing
else changed; one line per floor: per run the whole-run / held-out filtered NEES, the losses, then
the held-out frames pooled: RMS and P99 lateral / longitudinal (m) / yaw (deg), as
`track_bias_state.py` prints them. `--tail K`: before each line, every run's K held-out frames
farthest off: the filtered and the model's raw error (longitudinal, lateral m), the sigma the
filter used for that measurement (x, y m), d² and whether it was accepted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from track_bias_state import tracked  # noqa: E402

from geoalign.api import load_model, open_store, resolve_labels  # noqa: E402
from geoalign.evaluate.metrics import vehicle_frame_errors  # noqa: E402
from geoalign.evaluate.track import TrackRunResult, track_truth  # noqa: E402
from geoalign.track.config import TrackerConfig  # noqa: E402


def print_tail(store: Path, modality: str, k: int):
    """A ``tracked(each=...)`` callback printing each run's ``k`` held-out frames farthest off."""
    source = resolve_labels(open_store(store), "truth", modality)

    def show(res: TrackRunResult) -> None:
        log, err = res.log, res.errors
        truth = track_truth(open_store(store), source, modality, log)
        has = np.isfinite(log.measurement).all(axis=1)
        raw = np.full_like(err, np.nan)
        raw[has] = vehicle_frame_errors(truth[has], log.measurement[has])
        held = np.flatnonzero(res.held_out & (np.arange(len(log)) >= int(np.argmax(~log.lost))))
        for i in held[np.argsort(-np.hypot(err[held, 0], err[held, 1]))][:k]:
            print(
                f"  {log.run} frame {i}: filtered {err[i, 0]:+.3f} {err[i, 1]:+.3f}, raw {raw[i, 0]:+.3f} "
                f"{raw[i, 1]:+.3f}, sigma {log.measurement_sigma[i, 0]:.3f} {log.measurement_sigma[i, 1]:.3f}, "
                f"d2 {log.mahalanobis2[i]:.2f}, accepted {bool(log.accepted[i])}",
                flush=True,
            )

    return show


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("store", type=Path)
    ap.add_argument("model", help="a model folder, or baseline")
    ap.add_argument("--cells", type=float, nargs="+", default=[0.1, 0.25, 0.4])
    ap.add_argument("--tail", type=int, default=0, help="print each run's K held-out frames farthest off")
    ap.add_argument("--modality", default=None, help="the baseline's (a model knows its own)")
    ap.add_argument("--preset", default="demo", help="the baseline's geometry: localizer preset")
    args = ap.parse_args()
    options = {"modality": args.modality, "preset": args.preset}
    for cells in args.cells:
        each = None
        if args.tail:
            modality = args.modality or load_model(args.model)[2]
            each = print_tail(args.store, modality, args.tail)
        line = tracked(
            args.store,
            args.model,
            args.out / f"floor-{cells:g}",
            TrackerConfig(sigma_floor_cells=cells),
            each,
            **options,
        )
        print(f"sigma_floor_cells {cells:g}: {line}", flush=True)


if __name__ == "__main__":
    main()
