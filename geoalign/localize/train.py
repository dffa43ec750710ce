"""Training the localizer: seeded, resumable, with a validation curve and atomic checkpoints.

``out_dir`` holds ``checkpoint.pt`` (latest state, for resuming), ``model.pt`` (the finished
model), ``curve.json`` (training loss per step, validation points) and ``meta.json``. A run that
is interrupted resumes from its last checkpoint and reproduces the uninterrupted run: the data
order and perturbations are a function of (seed, step) only (see samples.batch_keys).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch.utils.data import DataLoader

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_write, atomic_write_text
from geoalign.io.store import DatasetStore
from geoalign.localize.config import LocalizerConfig, check_modality
from geoalign.localize.labels import LabelSource
from geoalign.localize.matching import localization_loss
from geoalign.localize.model import Localizer
from geoalign.localize.samples import (
    LocalizerDataset,
    SampleSet,
    batch_keys,
    build_sample_set,
    fixed_keys,
    validation_mask,
)
from geoalign.parallel import Executor, ExecutorConfig
from geoalign.progress import NullProgress, Progress

ERROR_TO_SIGMA = 1.4826  # the median of |e| is 0.6745 sigma for a Gaussian error (sigma_target "error")
CHECKPOINT, MODEL, CURVE, META, CACHE = "checkpoint.pt", "model.pt", "curve.json", "meta.json", "cache"
# config fields that may change between an interrupted run and its resumption
_RESUMABLE = ("steps", "workers", "val_every", "checkpoint_every", "cpu_threads")


@dataclass
class TrainResult:
    out_dir: Path
    model_path: Path
    steps: int
    losses: list[float]  # training loss of every step
    validation: list[dict[str, float]]  # {step, loss, rms_xy_m, rms_yaw_deg}
    samples: dict[str, int]
    seconds: float
    resumed_from: int | None = None
    device: str = "cpu"
    extra: dict[str, Any] = field(default_factory=dict)


def pick_device(device: str | None) -> torch.device:
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise GeoalignError("CUDA was requested but torch sees no GPU")
    return torch.device(device)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch CPU threads (0: leave torch's setting), restoring the old count."""
    old = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # the loader's processes must not fight the training threads


def _loader(dataset: LocalizerDataset, keys: list[np.ndarray], workers: int) -> DataLoader:
    return DataLoader(
        dataset,
        batch_sampler=cast(Any, keys),  # torch's stubs want lists of indices; index arrays work the same
        num_workers=workers,
        worker_init_fn=_worker_init if workers else None,
        persistent_workers=False,
    )


def _lr_factor(step: int, total: int) -> float:
    """Linear warm-up over 5% of the steps, then cosine decay to 5%."""
    warm = max(1, total // 20)
    if step < warm:
        return (step + 1) / warm
    p = (step - warm) / max(1, total - warm)
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0)))


class _Run:
    """The mutable state of one training run."""

    def __init__(self, cfg: LocalizerConfig, modality: str, device: torch.device) -> None:
        torch.manual_seed(cfg.seed)
        self.cfg, self.device = cfg, device
        self.model = Localizer(cfg, modality).to(device)
        self.floor = torch.as_tensor(cfg.sigma_floor(), dtype=torch.float32, device=device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step = 0
        self.losses: list[float] = []
        self.validation: list[dict[str, float]] = []

    def state(self, labels_digest: str) -> dict[str, Any]:
        return {
            "step": self.step,
            "model": self.model.state_dict(),
            "opt": self.opt.state_dict(),
            "losses": self.losses,
            "validation": self.validation,
            "config": self.cfg.to_dict(),
            "modality": self.model.modality,
            "labels": labels_digest,
        }

    def load(self, ck: dict[str, Any]) -> None:
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["opt"])
        self.step, self.losses, self.validation = int(ck["step"]), list(ck["losses"]), list(ck["validation"])

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        on, ae = batch["online"].to(self.device), batch["aerial"].to(self.device)
        # mixed precision on CUDA only; the FFT correlation itself always runs in float32
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.device.type == "cuda"):
            out = self.model(on, ae)
        tgt, sig = batch["target"].to(self.device), batch["sigma"].to(self.device)
        if self.cfg.sigma_target == "error":  # sigma learns the model's own error (config.py)
            sig = torch.maximum(ERROR_TO_SIGMA * (out["mu"].detach().float() - tgt).abs(), self.floor)
        return localization_loss(out["mu"], out["sigma"], tgt, sig, self.cfg.alpha_xy, self.cfg.alpha_yaw), out

    def train_step(self, batch: dict[str, torch.Tensor]) -> float:
        for g in self.opt.param_groups:
            g["lr"] = self.cfg.lr * _lr_factor(self.step, self.cfg.steps)
        self.model.train()
        loss, _ = self.loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 5.0)
        self.opt.step()
        self.step += 1
        value = float(loss.detach())
        if not math.isfinite(value):
            raise GeoalignError(f"training diverged at step {self.step} (loss {value}); try a lower lr")
        self.losses.append(value)
        return value

    @torch.no_grad()
    def validate(self, loader: DataLoader) -> dict[str, float]:
        self.model.eval()
        losses, err = [], []
        for batch in loader:
            loss, out = self.loss(batch)
            losses.append(float(loss) * len(batch["target"]))
            err.append((out["mu"].float().cpu() - batch["target"]).numpy())
        e = np.concatenate(err)
        n = len(e)
        point = {
            "step": self.step,
            "loss": sum(losses) / n,
            "rms_xy_m": float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
            "rms_yaw_deg": float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2)))),
        }
        self.validation.append(point)
        return point


def _save(path: Path, obj: Any) -> None:
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)


def checkpoint_compatible(ck: dict[str, Any], cfg: LocalizerConfig, modality: str, digest: str) -> bool:
    # through from_dict: a field added since the checkpoint was written reads as its default
    saved = LocalizerConfig.from_dict(ck["config"]).to_dict()
    a = {k: v for k, v in saved.items() if k not in _RESUMABLE}
    b = {k: v for k, v in cfg.to_dict().items() if k not in _RESUMABLE}
    return a == b and ck["modality"] == modality and ck["labels"] == digest


def _samples(
    store: DatasetStore,
    labels: LabelSource,
    modality: str,
    cfg: LocalizerConfig,
    out_dir: Path,
    progress: Progress,
    executor: Executor | ExecutorConfig | None = None,
) -> tuple[SampleSet, np.ndarray, np.ndarray]:
    """The training-region samples (cached under out_dir/cache; their rasters built as tasks of
    ``executor``) and the train / validation pools."""
    samples = build_sample_set(store, labels, modality, cfg, "train", out_dir / CACHE, progress, executor=executor)
    val = validation_mask(samples.index, cfg.val_fraction)
    train_pool, val_pool = samples.pool(~val), samples.pool(val)
    if not len(train_pool):
        raise GeoalignError("no training samples left after the validation split")
    return samples, train_pool, val_pool


def train(
    store: DatasetStore,
    labels: LabelSource,
    modality: str,
    cfg: LocalizerConfig,
    out_dir: str | os.PathLike,
    progress: Progress | None = None,
    device: str | None = None,
    force: bool = False,
    stop_at: int | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> TrainResult:
    """Train a localizer on ``labels`` (training region only) and write it to ``out_dir``.

    Resumes from ``out_dir/checkpoint.pt`` when it matches (config, modality, labels); a finished
    run with the same inputs returns at once unless ``force``. ``stop_at`` ends the call after
    that many steps, as an interruption would (the checkpoint is written first). The online
    rasters are built as tasks of ``executor`` (default: in this process); training itself runs here.
    """
    check_modality(modality)
    out_dir, progress, dev = Path(out_dir), progress or NullProgress(), pick_device(device)
    with torch_threads(cfg.cpu_threads if dev.type == "cpu" else 0):
        t0 = time.perf_counter()
        run = _Run(cfg, modality, dev)
        resumed = _maybe_resume(run, out_dir / CHECKPOINT, cfg, modality, labels.digest(), force)
        if resumed is not None and resumed >= cfg.steps and (out_dir / MODEL).is_file() and (out_dir / META).is_file():
            counts = json.loads((out_dir / META).read_text()).get("samples", {})
            return _result(run, out_dir, counts, 0.0, resumed, dev)  # finished with the same inputs
        counts = _loop(run, store, labels, modality, out_dir, progress, stop_at, executor)
        if run.step >= cfg.steps:
            _finish(run, out_dir, labels, counts, time.perf_counter() - t0)
            shutil.rmtree(out_dir / CACHE, ignore_errors=True)  # only a resumed run needs it
        return _result(run, out_dir, counts, time.perf_counter() - t0, resumed, dev)


def _loop(
    run: _Run,
    store: DatasetStore,
    labels: LabelSource,
    modality: str,
    out_dir: Path,
    progress: Progress,
    stop_at: int | None,
    executor: Executor | ExecutorConfig | None = None,
) -> dict[str, int]:
    """Train from ``run.step`` to the end (or ``stop_at``), validating and checkpointing."""
    cfg = run.cfg
    samples, train_pool, val_pool = _samples(store, labels, modality, cfg, out_dir, progress, executor)
    counts = {
        "train": len(train_pool),
        "validation": len(val_pool),
        **{f"dropped_{k}": v for k, v in samples.dropped.items()},
    }
    dataset = LocalizerDataset(samples, labels, modality, cfg)
    val_loader = _loader(dataset, _batches(fixed_keys(val_pool, cfg.val_samples, cfg, cfg.seed), cfg.batch), 0)
    end = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
    keys = [batch_keys(train_pool, s, cfg.batch, cfg, cfg.seed) for s in range(run.step, end)]
    digest = labels.digest()
    with progress.stage(f"train {modality}", total=cfg.steps) as bar:
        bar.advance(run.step)
        for batch in _loader(dataset, keys, cfg.workers if keys else 0):
            run.train_step(batch)
            bar.advance()
            if len(val_pool) and (run.step % cfg.val_every == 0 or run.step == cfg.steps):
                run.validate(val_loader)
            if run.step % cfg.checkpoint_every == 0 or run.step == end:
                _save(out_dir / CHECKPOINT, run.state(digest))
    return counts


def _batches(keys: np.ndarray, batch: int) -> list[np.ndarray]:
    return [keys[i : i + batch] for i in range(0, len(keys), batch)]


def _maybe_resume(run: _Run, path: Path, cfg: LocalizerConfig, modality: str, digest: str, force: bool) -> int | None:
    if force or not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location=run.device, weights_only=False)
    except Exception as exc:  # a damaged checkpoint: say so rather than silently restarting
        raise GeoalignError(f"{path}: unreadable checkpoint ({exc}); delete it or use --force") from exc
    if not checkpoint_compatible(ck, cfg, modality, digest):
        raise GeoalignError(
            f"{path} belongs to another config, modality or label source; "
            "use another output folder or --force to start over"
        )
    run.load(ck)
    return run.step


def _finish(run: _Run, out_dir: Path, labels: LabelSource, counts: dict[str, int], seconds: float) -> None:
    """model.pt (weights + config), curve.json and meta.json, each written atomically."""
    orthophoto = labels.orthophoto if "rgb" in run.model.modality else None  # what it will be judged on
    _save(
        out_dir / MODEL,
        {
            "model": run.model.state_dict(),
            "config": run.cfg.to_dict(),
            "modality": run.model.modality,
            "labels": labels.name,
            "labels_digest": labels.digest(),
            "orthophoto": orthophoto,
            "steps": run.step,
        },
    )
    atomic_write_text(out_dir / CURVE, json.dumps({"loss": run.losses, "validation": run.validation}, indent=1))
    meta = {
        "stage": "train",
        "config": run.cfg.to_dict(),
        "modality": run.model.modality,
        "labels": labels.name,
        "labels_digest": labels.digest(),
        "labels_note": labels.note,
        "orthophoto": orthophoto,
        "samples": counts,
        "seconds": seconds,
        "device": str(run.device),
        "torch": torch.__version__,
    }
    atomic_write_text(out_dir / META, json.dumps(meta, indent=1, sort_keys=True))


def _result(
    run: _Run, out_dir: Path, counts: dict[str, int], seconds: float, resumed: int | None, dev: torch.device
) -> TrainResult:
    return TrainResult(
        out_dir, out_dir / MODEL, run.step, run.losses, run.validation, counts, seconds, resumed, str(dev)
    )
