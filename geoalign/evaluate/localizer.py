"""Evaluation of a localizer (learned or the NCC baseline) on the held-out region.

Priors come from ``labels_for_prior`` perturbed by a fixed seeded draw (same distribution as in
training); estimates are judged against the simulator's truth in the map frame (the field of the
modality: rgb -> the orthophoto's, otherwise the DSM's; evaluate/truth/labels.py), never against
labels.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from torch.utils.data import DataLoader

from geoalign.errors import GeoalignError
from geoalign.evaluate.metrics import (
    localization_metrics,
    vehicle_frame_errors,
    write_metrics_json,
    write_metrics_markdown,
)
from geoalign.evaluate.truth.labels import truth_se2
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.config import LocalizerConfig, check_modality
from geoalign.localize.labels import LabelSource
from geoalign.localize.samples import LocalizerDataset, build_sample_set, fixed_keys
from geoalign.localize.train import torch_threads
from geoalign.progress import NullProgress, Progress

if TYPE_CHECKING:
    from geoalign.localize.baseline import NCCBaseline
    from geoalign.localize.model import Localizer

GEOMETRY = ("grid_m", "extent_m", "search_m", "yaw_range_deg", "yaw_candidates", "height_scale_m")


@dataclass
class EvalResult:
    metrics: dict[str, Any]
    errors: np.ndarray  # (N,3) longitudinal m, lateral m, yaw rad (true vehicle frame)
    estimate: np.ndarray  # (N,3) SE(2) local map frame
    truth: np.ndarray  # (N,3)
    prior: np.ndarray  # (N,3)
    sigma: np.ndarray  # (N,3) predicted 1-sigma x m, y m, yaw rad (prior frame)
    run: np.ndarray  # (N,) str
    spin: np.ndarray  # (N,) int
    seconds_per_frame: float
    info: dict[str, Any] = field(default_factory=dict)

    def write(self, out_dir: str | os.PathLike, name: str) -> tuple[Path, Path]:
        """``<name>.json`` (metrics + info) and ``<name>.md`` (one-row table), atomically."""
        out = Path(out_dir)
        js, md = out / f"{name}.json", out / f"{name}.md"
        write_metrics_json(js, {"metrics": self.metrics, "info": self.info})
        write_metrics_markdown(md, {name: self.metrics}, title=f"Localization: {name}")
        return js, md


def _check_geometry(model: Localizer | NCCBaseline, cfg: LocalizerConfig, modality: str) -> None:
    mc = model.cfg.to_dict()
    diff = [k for k in GEOMETRY if mc[k] != cfg.to_dict()[k]]
    if diff:
        raise GeoalignError(f"the model was built for another sample geometry ({', '.join(diff)} differ)")
    if model.modality != modality:
        raise GeoalignError(f"the model uses modality {model.modality!r}, not {modality!r}")


def _predict(
    model: torch.nn.Module,
    dataset: LocalizerDataset,
    keys: np.ndarray,
    dev: torch.device,
    batch: int,
    threads: int,
    progress: Progress,
    modality: str,
) -> tuple[np.ndarray, np.ndarray, float]:
    """(mu, sigma) per key in the prior frame, and the model's seconds per frame."""
    batches = [keys[i : i + batch] for i in range(0, len(keys), batch)]
    loader = DataLoader(dataset, batch_sampler=cast(Any, batches))  # torch's stubs want lists; arrays work
    model = model.to(dev).eval()
    mus, sigmas, spent = [], [], 0.0
    with torch_threads(threads), progress.stage(f"evaluate {modality}", total=len(keys)) as bar, torch.no_grad():
        for b in loader:
            t0 = time.perf_counter()
            out = model(b["online"].to(dev), b["aerial"].to(dev))
            mus.append(out["mu"].float().cpu().numpy())
            sigmas.append(out["sigma"].float().cpu().numpy())
            spent += time.perf_counter() - t0
            bar.advance(len(b["target"]))
    return np.concatenate(mus), np.concatenate(sigmas), spent / len(keys)


def evaluate(
    store: DatasetStore,
    model: Localizer | NCCBaseline,
    labels_for_prior: LabelSource,
    modality: str,
    cfg: LocalizerConfig,
    *,
    progress: Progress | None = None,
    seed: int = 0,
    max_samples: int | None = None,
    device: str | None = None,
    batch: int = 16,
) -> EvalResult:
    """Localize every held-out sample from a perturbed prior and score it against the truth."""
    check_modality(modality)
    _check_geometry(model, cfg, modality)
    progress = progress or NullProgress()
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    samples = build_sample_set(store, labels_for_prior, modality, cfg, "eval", progress=progress)
    keys = fixed_keys(samples.pool(), max_samples, cfg, seed)
    if not len(keys):
        raise GeoalignError("no usable held-out samples to evaluate")
    dataset = LocalizerDataset(samples, labels_for_prior, modality, cfg)
    threads = cfg.cpu_threads if dev.type == "cpu" else 0
    mu, sigma, per_frame = _predict(model, dataset, keys, dev, batch, threads, progress, modality)
    idx = keys[:, 0].astype(int)
    prior = np.stack([dataset.prior(k)[0] for k in keys])
    estimate = se2.compose(prior, mu)
    truth = truth_se2(store, labels_for_prior, modality, samples.index.run[idx], samples.index.t[idx])
    info = {
        "labels": labels_for_prior.name,
        "modality": modality,
        "samples": len(keys),
        "seed": seed,
        "dropped": samples.dropped,
        "truth_frame": labels_for_prior.truth_frame,
        "model": type(model).__name__,
        "device": str(dev),
        "seconds_per_frame": per_frame,
        "prior_error": localization_metrics(vehicle_frame_errors(truth, prior))["horizontal"],
    }
    errors = vehicle_frame_errors(truth, estimate)
    return EvalResult(
        localization_metrics(errors),
        errors,
        estimate,
        truth,
        prior,
        sigma,
        samples.index.run[idx],
        samples.index.spin[idx],
        per_frame,
        info,
    )
