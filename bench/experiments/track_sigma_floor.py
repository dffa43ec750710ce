"""The benchmark's tracked row at several matcher sigma floors (docs/notes/tracking.md, *The sigma
floor after the calibration scale*).

    .venv/bin/python bench/experiments/track_sigma_floor.py OUT STORE MODEL --cells 0.1 0.25 0.4

STORE is a benchmark's world (simulator truth, a held-out region), MODEL a model folder with its
calibration (the benchmark's `OUT/models/<name>`). Every run is tracked as the benchmark's tracked
row tracks it (labels truth, from (2, -2 m, 2.5 deg) off, tracks under OUT) with
`TrackerConfig(sigma_floor_cells=C)` and nothing else changed; one line per floor: per run the
whole-run / held-out filtered NEES, the losses, then the held-out frames pooled: RMS and P99
lateral / longitudinal (m) / yaw (deg), as `track_bias_state.py` prints them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from track_bias_state import tracked  # noqa: E402

from geoalign.track.config import TrackerConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("store", type=Path)
    ap.add_argument("model", type=Path)
    ap.add_argument("--cells", type=float, nargs="+", default=[0.1, 0.25, 0.4])
    args = ap.parse_args()
    for cells in args.cells:
        line = tracked(args.store, args.model, args.out / f"floor-{cells:g}", TrackerConfig(sigma_floor_cells=cells))
        print(f"sigma_floor_cells {cells:g}: {line}", flush=True)


if __name__ == "__main__":
    main()
