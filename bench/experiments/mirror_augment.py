"""A demo-preset localizer trained with left-right mirrored items (``mirror_probability``), and
scored as the benchmark scores it: held-out region, priors around the truth, RMS and P99 of
lateral, longitudinal (m) and yaw (°).

Run (one model per call, so two can train side by side on two cores):
``python bench/experiments/mirror_augment.py STORE OUT --mirror 0.5 [--turn 0.5] [--modality dsm] [--steps N]``
with STORE a demo world through ``geoalign graph`` and ``geoalign align --method vehicle-to-map``;
``--mirror 0`` is the preset as it is. ``--baseline`` scores the NCC baseline instead (no training).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign import api
from geoalign.localize.config import localizer_preset


def _row(name: str, metrics: dict, seconds: float) -> str:
    cells = [
        f"{metrics[a][f'{s}_{u}']:.3f}"
        for s in ("rms", "p99")
        for a, u in (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg"))
    ]
    return f"| {name} | {seconds / 60:.1f} min | {' / '.join(cells[:3])} | {' / '.join(cells[3:])} | {metrics['n']} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store")
    parser.add_argument("out", type=Path)
    parser.add_argument("--mirror", type=float, default=0.5)
    parser.add_argument("--turn", type=float, default=0.0)
    parser.add_argument("--modality", default="dsm")
    parser.add_argument("--labels", default="vehicle-to-map")
    parser.add_argument("--steps", type=int, default=None, help="default: the demo preset's")
    parser.add_argument("--baseline", action="store_true", help="score the NCC baseline instead")
    args = parser.parse_args()
    t0 = time.perf_counter()
    if args.baseline:
        model, name = "baseline", "NCC baseline"
    else:
        overrides = {"mirror_probability": args.mirror, "turn_probability": args.turn}
        overrides |= {"steps": args.steps} if args.steps else {}
        cfg = localizer_preset("demo", **overrides)
        trained = api.train_localizer(
            store=args.store, labels=args.labels, modality=args.modality, out=args.out, config=cfg
        )
        model, name = str(trained.model_path.parent), f"mirror {args.mirror}, turn {args.turn}, {cfg.steps} steps"
    trained_s = time.perf_counter() - t0
    res = api.evaluate_localizer(
        store=args.store, model=model, labels="truth", modality=args.modality, out=args.out, preset="demo", seed=0
    )
    print("| model | training | RMS lat / lon / yaw | P99 lat / lon / yaw | samples |")
    print(_row(name, res.metrics, trained_s), flush=True)


if __name__ == "__main__":
    main()
