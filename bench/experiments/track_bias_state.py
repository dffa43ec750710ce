"""The tracker with and without its measurement-bias state (``TrackerConfig.correlated_errors``),
every run of a world from (2, -2 m, 2.5 deg) as the benchmark's tracked rows start them.

Run: ``python bench/experiments/track_bias_state.py OUT STORE MODEL [STORE MODEL ...]
[--bound-length-m 51.2]``. For each pair and setting it tracks every run against the truth
(``labels="truth"``, calibrated sigma, tracks under ``OUT``) and prints per run the whole-run and
held-out filtered NEES (3 dof), then the held-out frames pooled: RMS and P99 lateral /
longitudinal (m) / yaw (deg). With ``--bound-length-m`` a third setting: the bias state with the
calibration's correlation lengths bounded at that many metres (a copy of the model folder under
``OUT`` whose ``calibration.json`` is edited; the model itself is untouched).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign import api
from geoalign.evaluate.metrics import localization_metrics
from geoalign.track.config import TrackerConfig

START = (2.0, -2.0, 2.5)
AXES = (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg"))


def tracked(
    store: str | Path,
    model: str | Path,
    out: Path,
    config: TrackerConfig,
    each: Callable[[Any], None] | None = None,
    **track_options: Any,
) -> str:
    """Every run of ``store`` tracked with ``config``: one line of NEES, losses and pooled metrics.
    ``each`` sees every run's ``TrackRunResult``; ``track_options`` go to ``api.track_run`` (the
    baseline's ``modality`` and ``preset``)."""
    parts, nees, losses = [], [], 0
    for run in api.open_store(store).run_names:
        res = api.track_run(
            store=store,
            model=model,
            run=run,
            labels="truth",
            start_offset=START,
            out=out / run,
            config=config,
            figure=False,
            **track_options,
        )
        if each is not None:
            each(res)
        parts.append(res.held_out_errors())
        losses += res.report["losses"]
        held = res.report.get("nees_filtered_held_out")  # None: no held-out frame on this run
        nees.append(f"{run} {res.report['nees_filtered']:.2f}/{float('nan') if held is None else held:.2f}")
    m = localization_metrics(np.concatenate(parts))
    rms, p99 = (" / ".join(f"{m[a][f'{stat}_{u}']:.3f}" for a, u in AXES) for stat in ("rms", "p99"))
    return f"NEES whole/held-out {', '.join(nees)}; losses {losses}; held-out n {m['n']} RMS {rms} P99 {p99}"


def bounded_copy(model: Path, dest: Path, bound_m: float) -> Path:
    """A copy of ``model`` whose calibration's correlation lengths are at most ``bound_m``
    (null, no decay seen, becomes the bound)."""
    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(model, dest)
    path = dest / "calibration.json"
    cal = json.loads(path.read_text())
    cal["correlation_length_m"] = [bound_m if v is None else min(v, bound_m) for v in cal["correlation_length_m"]]
    path.write_text(json.dumps(cal, indent=1))
    return dest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("pairs", nargs="+", help="STORE MODEL [STORE MODEL ...]")
    parser.add_argument("--bound-length-m", type=float, default=None)
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give STORE MODEL pairs")
    for store, model in zip(args.pairs[::2], args.pairs[1::2]):
        tag = f"{Path(model).parent.name}-{Path(model).name}"
        settings: list[tuple[str, str, str | Path, bool]] = [
            ("plain", "plain", model, False),
            ("bias state", "bias", model, True),
        ]
        if args.bound_length_m is not None:
            copy = bounded_copy(Path(model), args.out / f"{tag}-bounded-model", args.bound_length_m)
            settings.append((f"bias state, lengths <= {args.bound_length_m:g} m", "bounded", copy, True))
        for name, key, folder, correlated in settings:
            line = tracked(store, folder, args.out / f"{tag}-{key}", TrackerConfig(correlated_errors=correlated))
            print(json.dumps({"store": store, "model": model, "setting": name}), line, flush=True)


if __name__ == "__main__":
    main()
