"""The benchmark's tracked row under other motion models: how much the filter should trust the
odometry between windows (docs/notes/tracking.md, *How far to trust the odometry*).

    .venv/bin/python bench/experiments/track_process_noise.py OUT STORE MODEL \
        --variant default --variant odom_sigma_fraction=0.005 \
        --variant odom_sigma_fraction=0.005,process_sigma_m=0.015,process_sigma_deg=0.025

STORE is a benchmark's world (simulator truth, a held-out region), MODEL a model folder with its
calibration (the benchmark's `OUT/models/<name>`). Each ``--variant`` is ``default`` or
comma-separated ``TrackerConfig`` fields set from the default (floats); every run is tracked as
the benchmark's tracked row tracks it (labels truth, from (2, -2 m, 2.5 deg) off, tracks under
OUT/<variant>), and one line per variant is printed as `track_bias_state.py` prints it: per run
the whole-run / held-out filtered NEES, the losses, then the held-out frames pooled: RMS and P99
lateral / longitudinal (m) / yaw (deg).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from track_bias_state import tracked  # noqa: E402

from geoalign.track.config import TrackerConfig  # noqa: E402


def variant_config(text: str) -> TrackerConfig:
    """``default`` or ``field=value,field=value`` over the default ``TrackerConfig``."""
    if text == "default":
        return TrackerConfig()
    fields = {f.name for f in dataclasses.fields(TrackerConfig)}
    changes = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"unknown TrackerConfig field {key!r}")
        changes[key] = float(value)
    return dataclasses.replace(TrackerConfig(), **changes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("store", type=Path)
    ap.add_argument("model")
    ap.add_argument("--variant", action="append", required=True, help="default, or field=value,...")
    args = ap.parse_args()
    for text in args.variant:
        line = tracked(args.store, args.model, args.out / text.replace(",", "_"), variant_config(text))
        print(f"{text}: {line}", flush=True)


if __name__ == "__main__":
    main()
