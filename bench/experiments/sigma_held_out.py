"""Is a model's sigma calibration, made on its validation blocks inside the training region, right
for places it never trained on (docs/tracking.md, *Consistency*)?

    .venv/bin/python bench/experiments/sigma_held_out.py STORE MODEL_DIR

With the calibration's own machinery (``calibrate_sigma``: the truth labels of the model's
modality, fixed perturbed priors, the tracker's sigma floor), per-window error / raw sigma per
axis (x, y, yaw of the model's output) on up to 300 validation samples, binned by the distance to
the nearest training sample, and on up to 300 samples of the held-out region. If the validation
blocks flattered the model (their places seen in training), the held-out RMS would be larger.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign import api  # noqa: E402
from geoalign.evaluate.truth.labels import truth_labels  # noqa: E402
from geoalign.localize.samples import (  # noqa: E402
    LocalizerDataset,
    SampleIndex,
    build_sample_set,
    fixed_keys,
    select_samples,
    validation_mask,
)
from geoalign.track.config import TrackerConfig  # noqa: E402
from geoalign.track.tracker import sigma_floor  # noqa: E402


def normalised_errors(store, model, labels, region: str, index: SampleIndex) -> tuple[np.ndarray, np.ndarray]:
    """(error / sigma (N,3), sample positions (N,2)) of up to 300 samples of ``index``."""
    cfg = model.cfg
    samples = build_sample_set(store, labels, model.modality, cfg, region, index=index)
    keys = fixed_keys(samples.pool(), 300, cfg, 0)
    dataset = LocalizerDataset(samples, labels, model.modality, cfg)
    err, sig = [], []
    model.eval()
    with torch.no_grad():
        for i in range(0, len(keys), 16):
            items = [dataset[k] for k in keys[i : i + 16]]
            out = model(torch.stack([x["online"] for x in items]), torch.stack([x["aerial"] for x in items]))
            err.append((out["mu"] - torch.stack([x["target"] for x in items])).double().numpy())
            sig.append(out["sigma"].double().numpy())
    e, s = np.concatenate(err), np.maximum(np.concatenate(sig), sigma_floor(cfg, TrackerConfig()))
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return e / s, samples.index.pose[keys[:, 0].astype(int)][:, :2, 3]


def rms(z: np.ndarray) -> str:
    return " / ".join(f"{v:.2f}" for v in np.sqrt(np.mean(z**2, axis=0)))


def main(store_path: str, model_dir: str) -> None:
    store = api.open_store(store_path)
    model = api.load_model(model_dir)[0]
    labels = truth_labels(store, model.modality)
    index = select_samples(store, labels, model.cfg, "train")
    val = validation_mask(index, model.cfg.val_fraction)
    training = cKDTree(index.pose[~val][:, :2, 3])
    z_val, xy_val = normalised_errors(store, model, labels, "train", index.subset(val))
    d_val = training.query(xy_val)[0]
    print(f"validation blocks: {len(z_val)} samples, error / raw sigma RMS x / y / yaw {rms(z_val)}")
    for lo, hi in ((0, 2), (2, 5), (5, 20), (20, np.inf)):
        m = (d_val >= lo) & (d_val < hi)
        if m.any():
            print(f"  nearest training sample {lo}-{hi} m: {m.sum()} samples, {rms(z_val[m])}")
    eval_index = select_samples(store, labels, model.cfg, "eval")
    z_eval, xy_eval = normalised_errors(store, model, labels, "eval", eval_index)
    d_eval = training.query(xy_eval)[0]
    print(
        f"held-out region: {len(z_eval)} samples, {rms(z_eval)} "
        f"(nearest training sample: median {np.median(d_eval):.0f} m)"
    )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
