"""Training and evaluation samples: which spins, their online rasters (cached) and a torch Dataset.

A sample is spin ``k`` of a run with its label pose. Its online raster (spins k-4..k placed with
the label source's relative poses) does not depend on the perturbation, so it is built once and
cached (in memory, or as a memory-mapped ``.npy`` keyed by run set + labels + config). The aerial
patch depends on the perturbed prior and is cut per item. An item is addressed by the key
``(sample, dx, dy, dyaw[, flips])``: the data order, the perturbations and the flips are a pure
function of the seed and the step, so resuming a run reproduces it exactly, with any number
of loader workers.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from geoalign.errors import GeoalignError
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.config import LocalizerConfig
from geoalign.localize.labels import LabelSource
from geoalign.localize.online import build_online, spin_window
from geoalign.localize.raster import AerialMaps, aerial_patch
from geoalign.parallel import Executor, ExecutorConfig
from geoalign.progress import NullProgress, Progress

VAL_BLOCK_SPINS = 100  # validation takes whole blocks of a run (~100 m), not interleaved spins
MIRROR, TURN = 1, 2  # the flip bits of a key: left-right mirror (y -> -y), 180° turn (x, y -> -x, -y)


@dataclass(frozen=True)
class SampleIndex:
    """Selected samples: run, spin, time, label pose (local map frame) and label sigma."""

    run: np.ndarray  # (N,) str
    spin: np.ndarray  # (N,) int64
    t: np.ndarray  # (N,) float64
    pose: np.ndarray  # (N,4,4) label T_map_vehicle at the spin time
    sigma: np.ndarray  # (N,3) x m, y m, yaw rad

    def __len__(self) -> int:
        return len(self.spin)

    def subset(self, mask: np.ndarray) -> SampleIndex:
        return SampleIndex(self.run[mask], self.spin[mask], self.t[mask], self.pose[mask], self.sigma[mask])


def select_samples(store: DatasetStore, labels: LabelSource, cfg: LocalizerConfig, region: str) -> SampleIndex:
    """Every ``sample_stride``-th spin with labels and a full window, in ``region``.

    ``region``: "train" (outside the held-out region and its buffer), "eval" (inside it) or "all".
    """
    if region not in ("train", "eval", "all"):
        raise GeoalignError(f"region must be train, eval or all, got {region!r}")
    parts = []
    for run in store.run_names:
        if run not in labels.runs:
            continue
        t_spins = store.spins(run).timestamps
        k = np.arange(cfg.spins - 1, len(t_spins), cfg.sample_stride)
        if not len(k):
            continue
        first = np.array([spin_window(t_spins, int(i), cfg)[0] for i in k])
        T, sigma, inside = labels.run(run).at(t_spins[k])
        _, _, inside_first = labels.run(run).at(t_spins[first])
        keep = inside & inside_first
        xy = T[:, :2, 3]
        if region == "train":
            keep &= store.in_train_region(xy)
        elif region == "eval":
            keep &= store.in_eval_region(xy)
        parts.append(SampleIndex(np.full(keep.sum(), run), k[keep], t_spins[k][keep], T[keep], sigma[keep]))
    if not parts or sum(len(p) for p in parts) == 0:
        raise GeoalignError(f"no {region} samples: no labelled spins in the {region} region")
    return SampleIndex(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("run", "spin", "t", "pose", "sigma")))


def validation_mask(index: SampleIndex, fraction: float) -> np.ndarray:
    """Bool (N,): whole blocks of VAL_BLOCK_SPINS spins per run held out for the validation curve."""
    if fraction <= 0:
        return np.zeros(len(index), dtype=bool)
    period = max(round(1 / fraction), 2)
    run_id = np.unique(index.run, return_inverse=True)[1]
    return ((index.spin // VAL_BLOCK_SPINS) + run_id) % period == period // 2


def _usable(maps: AerialMaps, index: SampleIndex, modality: str, cfg: LocalizerConfig, i: int) -> bool:
    """Whether every prior the perturbation can produce keeps its patch on the aerial data."""
    reach = cfg.patch_px * np.sqrt(2) + 2 * np.sqrt(2) * cfg.perturb_xy_m / cfg.grid_m
    pose = se2.from_se3(index.pose[i])
    try:
        aerial_patch(maps, pose, float(index.pose[i][2, 3]), modality, cfg, size_px=int(np.ceil(reach)) + 2)
    except GeoalignError:
        return False
    return True


@dataclass
class SampleSet:
    """Samples with their cached online rasters (float16, heights in metres)."""

    index: SampleIndex
    online: np.ndarray  # (N, 4, n, n) float16, possibly a read-only memory map
    usable: np.ndarray  # (N,) bool: False where the spins held no points
    dropped: dict[str, int]

    def pool(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Indices of usable samples (within ``mask``)."""
        keep = self.usable if mask is None else self.usable & mask
        return np.flatnonzero(keep)


def build_sample_set(
    store: DatasetStore,
    labels: LabelSource,
    modality: str,
    cfg: LocalizerConfig,
    region: str,
    cache_dir: str | os.PathLike | None = None,
    progress: Progress | None = None,
    index: SampleIndex | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> SampleSet:
    """Select samples in ``region`` whose aerial patches are usable and build their online rasters,
    as tasks of ``executor`` (parallel/: in this process by default, a local pool or Ray)."""
    progress = progress or NullProgress()
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    maps.channels_available(modality)
    index = index if index is not None else select_samples(store, labels, cfg, region)
    ok = np.array([_usable(maps, index, modality, cfg, i) for i in range(len(index))], dtype=bool)
    dropped = {"aerial": int((~ok).sum())}
    index = index.subset(ok)
    if not len(index):
        raise GeoalignError(f"no {region} sample has a usable aerial patch (off the map or missing DSM)")
    path = None
    if cache_dir is not None:
        key = f"{labels.digest()}-{cfg.sample_key()}-{_index_digest(index)}"
        path = Path(cache_dir) / f"online-{region}-{key}.npy"
        if path.is_file():
            online = np.load(path, mmap_mode="r")
            usable = online[:, 3].reshape(len(index), -1).max(axis=1) > 0
            return SampleSet(index, online, usable, dict(dropped, empty=int((~usable).sum())))
    online, empty = build_online(store, labels, cfg, index.run, index.spin, path, progress, region, executor)
    if empty.all():
        raise GeoalignError(f"no {region} sample has LiDAR points in its spins")
    dropped["empty"] = int(empty.sum())
    # rows of empty spins stay (all zeros) and are left out of the pools: no copy of the cache
    return SampleSet(index, online, ~empty, dropped)


def _index_digest(index: SampleIndex) -> str:
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(index.spin).tobytes())
    h.update("|".join(index.run.tolist()).encode())
    return h.hexdigest()[:8]


def batch_keys(pool: np.ndarray, step: int, batch: int, cfg: LocalizerConfig, seed: int) -> np.ndarray:
    """(batch, 5) keys [sample, dx, dy, dyaw, flips] of training step ``step``: a function of
    (seed, step). ``flips`` is MIRROR | TURN bits; they are drawn last, so the samples and
    perturbations do not depend on the flip probabilities."""
    rng = np.random.default_rng([seed, step])
    idx = pool[rng.integers(0, len(pool), size=batch)]
    d = se2.uniform_perturbations(rng, batch, cfg.perturb_xy_m, np.radians(cfg.perturb_yaw_deg))
    flips = np.zeros(batch, dtype=np.int64)
    for bit, probability in ((MIRROR, cfg.mirror_probability), (TURN, cfg.turn_probability)):
        if probability > 0:
            flips |= np.where(rng.random(batch) < probability, bit, 0)
    return np.column_stack([idx, d, flips])


def fixed_keys(pool: np.ndarray, count: int | None, cfg: LocalizerConfig, seed: int) -> np.ndarray:
    """Keys for evaluation/validation: evenly spread samples of ``pool``, one fixed perturbation each."""
    count = len(pool) if count is None else min(count, len(pool))
    idx = pool[np.unique(np.linspace(0, len(pool) - 1, count).round().astype(int))]
    rng = np.random.default_rng([seed, 7919])
    d = se2.uniform_perturbations(rng, len(idx), cfg.perturb_xy_m, np.radians(cfg.perturb_yaw_deg))
    return np.column_stack([idx, d])


def flipped(
    online: np.ndarray, aerial: np.ndarray, target: np.ndarray, flips: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both grids (..., rows = x, cols = y) and the target (x, y, yaw) under the flips: each is an
    automorphism of SE(2) (mirror (x, y, yaw) -> (x, -y, -yaw), turn -> (-x, -y, yaw)), and the
    grids' pixel centres are symmetric about the frame's axes (raster.py), so reversing columns
    and rows is exact."""
    mirror, turn = bool(flips & MIRROR), bool(flips & TURN)
    target = np.asarray(target, dtype=np.float64)
    if mirror:
        target = target * np.array([1.0, -1.0, -1.0])
    if turn:
        target = target * np.array([-1.0, -1.0, 1.0])
    # a mirror reverses the columns, a turn the rows and the columns: both together, the rows only
    axes = tuple(a for a, reversed_ in ((-2, turn), (-1, mirror != turn)) if reversed_)
    return np.ascontiguousarray(np.flip(online, axes)), np.ascontiguousarray(np.flip(aerial, axes)), target


class LocalizerDataset(Dataset):
    """Items by key (sample, dx, dy, dyaw[, flips]): online raster, aerial patch at the prior,
    target; with flip bits set, all three mirrored or turned alike (``flipped``)."""

    def __init__(self, samples: SampleSet, labels: LabelSource, modality: str, cfg: LocalizerConfig) -> None:
        self.samples, self.modality, self.cfg = samples, modality, cfg
        self.maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
        self.floor = cfg.sigma_floor()

    def __len__(self) -> int:
        return len(self.samples.index)

    def prior(self, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(prior, target): prior = label ∘ perturbation; target = perturbation⁻¹ (vehicle in prior)."""
        i, delta = int(key[0]), np.asarray(key[1:4], dtype=np.float64)
        label = se2.from_se3(self.samples.index.pose[i])
        return se2.compose(label, delta), se2.inverse(delta)

    def __getitem__(self, key) -> dict[str, torch.Tensor]:
        key = np.asarray(key, dtype=np.float64)
        i = int(key[0])
        prior, target = self.prior(key)
        z = float(self.samples.index.pose[i][2, 3])
        patch = aerial_patch(self.maps, prior, z, self.modality, self.cfg, strict=False).data
        online = np.asarray(self.samples.online[i], dtype=np.float32)
        flips = int(key[4]) if len(key) > 4 else 0
        if flips:
            online, patch, target = flipped(online, patch, target, flips)
        sigma = np.maximum(self.samples.index.sigma[i], self.floor)
        return {
            "online": torch.from_numpy(online),
            "aerial": torch.from_numpy(patch),
            "target": torch.from_numpy(target.astype(np.float32)),
            "sigma": torch.from_numpy(sigma.astype(np.float32)),
            "key": torch.from_numpy(key),
        }
