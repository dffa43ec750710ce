"""The recipe of ``test_a_trained_tiny_model_beats_its_prior`` on other tiny worlds: a ``tiny``
DSM model trained on the truth labels (600 steps), then 40 held-out samples localized from their
perturbed priors; prints the horizontal RMS against the prior's and the yaw RMS against the prior's.

Run: ``python bench/experiments/tiny_model_seeds.py OUT STORE [STORE ...] [--lr 0.002] [--batch 2]``
(each STORE a simulated tiny world, e.g. from ``bench/bench_seeds.py``; a model per store under OUT).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.evaluate.localizer import evaluate
from geoalign.evaluate.metrics import vehicle_frame_errors
from geoalign.evaluate.truth.labels import truth_labels
from geoalign.io.store import DatasetStore
from geoalign.localize.config import localizer_preset
from geoalign.localize.infer import load_localizer
from geoalign.localize.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("stores", nargs="+")
    parser.add_argument("--lr", type=float, default=None, help="default: the tiny preset's")
    parser.add_argument("--batch", type=int, default=None, help="default: the tiny preset's")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as the test suite runs it
    overrides = {k: v for k, v in (("lr", args.lr), ("batch", args.batch)) if v is not None}
    cfg = localizer_preset("tiny", steps=600, val_every=600, checkpoint_every=600, **overrides)
    for root in args.stores:
        store = DatasetStore.open(root)
        labels = truth_labels(store, "dsm")
        trained = train(store, labels, "dsm", cfg, args.out / Path(root).name)
        res = evaluate(store, load_localizer(trained.model_path.parent), labels, "dsm", cfg, max_samples=40)
        prior = vehicle_frame_errors(res.truth, res.prior)
        prior_m = float(np.sqrt(np.mean(prior[:, 0] ** 2 + prior[:, 1] ** 2)))
        prior_deg = float(np.degrees(np.sqrt(np.mean(prior[:, 2] ** 2))))
        h, y = res.metrics["horizontal"]["rms_m"], res.metrics["yaw"]["rms_deg"]
        print(
            f"{root}: horizontal {h:.3f} m vs prior {prior_m:.3f} (ratio {h / prior_m:.2f}); yaw {y:.2f} vs {prior_deg:.2f} deg",
            flush=True,
        )


if __name__ == "__main__":
    main()
