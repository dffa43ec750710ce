"""The tracker with and without its measurement-bias state (``TrackerConfig.correlated_errors``),
every run of a world from (2, -2 m, 2.5 deg) as the benchmark's tracked rows start them.

Run: ``python bench/experiments/track_bias_state.py OUT STORE MODEL [STORE MODEL ...]``. For each
pair and setting it tracks every run against the truth (``labels="truth"``, calibrated sigma,
tracks under ``OUT``) and prints per run the whole-run and held-out filtered NEES (3 dof), then
the held-out frames pooled: RMS and P99 lateral / longitudinal (m) / yaw (deg).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign import api
from geoalign.evaluate.metrics import localization_metrics
from geoalign.track.config import TrackerConfig

START = (2.0, -2.0, 2.5)


def tracked(store: str, model: str, out: Path, correlated: bool) -> str:
    parts, nees = [], []
    for run in api.open_store(store).run_names:
        res = api.track_run(
            store=store,
            model=model,
            run=run,
            labels="truth",
            start_offset=START,
            out=out / run,
            config=TrackerConfig(correlated_errors=correlated),
            figure=False,
        )
        parts.append(res.held_out_errors())
        held = res.report.get("nees_filtered_held_out")  # None: no held-out frame on this run
        nees.append(f"{run} {res.report['nees_filtered']:.2f}/{float('nan') if held is None else held:.2f}")
    m = localization_metrics(np.concatenate(parts))
    rms = " / ".join(f"{m[a]['rms_' + u]:.3f}" for a, u in (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg")))
    p99 = " / ".join(f"{m[a]['p99_' + u]:.3f}" for a, u in (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg")))
    return f"NEES whole/held-out {', '.join(nees)}; held-out n {m['n']} RMS {rms} P99 {p99}"


def main() -> None:
    out, pairs = Path(sys.argv[1]), sys.argv[2:]
    if not pairs or len(pairs) % 2:
        raise SystemExit(__doc__)
    for store, model in zip(pairs[::2], pairs[1::2]):
        for correlated in (False, True):
            line = tracked(store, model, out / f"{Path(model).parent.name}-{Path(model).name}-{correlated}", correlated)
            print(json.dumps({"store": store, "model": model, "correlated_errors": correlated}), line, flush=True)


if __name__ == "__main__":
    main()
