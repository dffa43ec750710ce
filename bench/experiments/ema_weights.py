"""The benchmark's rgb+dsm vehicle-to-map model trained with an exponential moving average of its
weights from half way, saved in place of the last weights (docs/notes/localizer.md, *An average
of the weights*); then the benchmark's per-window evaluation.

    .venv/bin/python bench/experiments/ema_weights.py WORLD OUT [--decay 0.98]

WORLD is a benchmark's world with vehicle-to-map labels (`OUT/world` of `geoalign benchmark`);
the model goes to OUT/model. The training is the demo preset's, as the benchmark runs it; the
averaging patches the training step in this process only. Prints RMS and P99 lateral /
longitudinal (m) / yaw (deg) over the held-out samples.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import geoalign.localize.train as training  # noqa: E402
from geoalign import api  # noqa: E402
from geoalign.evaluate.metrics import localization_metrics  # noqa: E402

START = 0.5  # the average starts at this share of the steps
AXES = (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg"))


def with_average(decay: float) -> None:
    """Patch the training run: keep an average of the weights, and save it instead of the last."""
    step, finish = training._Run.train_step, training._finish

    def train_step(run, batch):
        loss = step(run, batch)
        if run.step >= int(START * run.cfg.steps):
            weights = run.model.state_dict()
            if not hasattr(run, "average"):
                run.average = {k: t.detach().clone() for k, t in weights.items()}
            with torch.no_grad():
                for k, t in weights.items():
                    if t.dtype.is_floating_point:
                        run.average[k].mul_(decay).add_(t.detach(), alpha=1 - decay)
                    else:
                        run.average[k].copy_(t)
        return loss

    def finish_with_average(run, out_dir, labels, counts, seconds):
        run.model.load_state_dict(run.average)
        finish(run, out_dir, labels, counts, seconds)

    training._Run.train_step = train_step
    training._finish = finish_with_average


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("world", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--decay", type=float, default=0.98)
    args = ap.parse_args()
    with_average(args.decay)
    model = args.out / "model"
    config = api.localizer_config(preset="demo")
    api.train_localizer(store=args.world, labels="vehicle-to-map", modality="rgb+dsm", out=model, config=config)
    result = api.evaluate_localizer(
        store=args.world, model=model, labels="truth", modality="rgb+dsm", preset="demo", out=args.out, name="average"
    )
    m = localization_metrics(result.errors)
    rms, p99 = (" / ".join(f"{m[a][f'{stat}_{u}']:.3f}" for a, u in AXES) for stat in ("rms", "p99"))
    print(f"held-out n {m['n']} RMS {rms} P99 {p99}")


if __name__ == "__main__":
    main()
