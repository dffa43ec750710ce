"""Sigma calibration: does the model's sigma mean what it says, and one scale per axis if not.

On the validation split of the training region (the blocks ``train`` held out for its curve),
every sample is localized from its fixed perturbed prior (as the validation curve does); the
normalised error ``z = (μ − μ̂) / σ`` per axis should have unit RMS. The scale per axis is the RMS
of z over the inliers (|z| ≤ 3 after scaling, iterated; a 3-sigma truncated normal's variance
0.973 corrected): the tracker gates the outliers away, so the inliers are what its sigma must
describe. It is written to ``calibration.json`` beside the model's ``model.pt``; a model folder
without one is used with its raw sigma (scale 1), so older models load unchanged; a calibration
made for other weights (the folder retrained since: ``model_digest``) is ignored.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_write_text
from geoalign.io.store import DatasetStore
from geoalign.localize.labels import LabelSource
from geoalign.localize.samples import (
    VAL_BLOCK_SPINS,
    LocalizerDataset,
    build_sample_set,
    fixed_keys,
    select_samples,
    validation_mask,
)

if TYPE_CHECKING:
    from geoalign.localize.baseline import NCCBaseline
    from geoalign.localize.model import Localizer

CALIBRATION_FILE = "calibration.json"
TRUNCATED_VARIANCE = 0.9733  # variance of a unit normal truncated at ±3


@dataclass(frozen=True)
class SigmaCalibration:
    sigma_scale: np.ndarray  # (3,) x, y, yaw
    nees_before: float  # mean (z_x² + z_y² + z_yaw²) over the validation samples, raw sigma
    nees_after: float  # the same with the scaled sigma
    inlier_nees_before: float  # over the inliers only
    inlier_nees_after: float
    outlier_fraction: float
    samples: int
    rms_z_before: np.ndarray  # (3,) per-axis RMS of error / sigma
    info: dict[str, Any]
    # errors that persist from window to window (error_correlation): the share of each axis'
    # variance that is correlated, and its correlation length along the road
    correlated_share: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    correlation_length_m: np.ndarray = dataclasses.field(default_factory=lambda: np.full(3, np.inf))

    def to_dict(self) -> dict[str, Any]:
        return {
            "sigma_scale": [float(v) for v in self.sigma_scale],
            "nees_before": self.nees_before,
            "nees_after": self.nees_after,
            "inlier_nees_before": self.inlier_nees_before,
            "inlier_nees_after": self.inlier_nees_after,
            "outlier_fraction": self.outlier_fraction,
            "samples": self.samples,
            "rms_z_before": [float(v) for v in self.rms_z_before],
            "correlated_share": [float(v) for v in self.correlated_share],
            "correlation_length_m": [float(v) if np.isfinite(v) else None for v in self.correlation_length_m],
            "dof": 3,
            **self.info,
        }


def per_axis_scale(z: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(scale (3,), inlier mask (N,)) from normalised errors z (N,3): the RMS of the inliers,
    |z / scale| <= 3 on every axis, iterated to a fixed point."""
    z = np.asarray(z, dtype=np.float64)
    scale = np.sqrt(np.mean(z**2, axis=0))
    inliers = np.ones(len(z), dtype=bool)
    for _ in range(iterations):
        inliers = np.all(np.abs(z) <= 3.0 * scale, axis=1)
        if inliers.sum() < 3:
            break
        new = np.sqrt(np.mean(z[inliers] ** 2, axis=0) / TRUNCATED_VARIANCE)
        if np.allclose(new, scale, rtol=1e-6):
            break
        scale = new
    return scale, inliers


MIN_PAIRS = 30  # per distance bin: fewer and the correlation is left at zero (the plain filter)


def error_correlation(
    z: np.ndarray, run: np.ndarray, spin: np.ndarray, xy: np.ndarray, extent_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(share (3,), length m (3,)) of errors that persist along the road, from normalised errors
    ``z`` (N,3, unit variance, outliers NaN) of samples at ``xy`` (N,2) of ``run`` / ``spin``.

    Pairs of samples of one validation block (same run, fewer than ``VAL_BLOCK_SPINS`` apart)
    are binned by distance: near (up to a quarter of the raster's extent: the two rasters mostly
    overlap) and far (up to the extent). E[z_i z_j] of the near pairs is the correlated share (not
    extrapolated to zero distance: the conservative reading); its decay to the far pairs gives an
    exponential correlation length, bounded by the near pairs' distance and four extents."""
    same = (run[:, None] == run[None, :]) & (np.abs(spin[:, None] - spin[None, :]) < VAL_BLOCK_SPINS)
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    upper = np.triu(np.ones_like(same), k=1)
    near = same & upper & (d > 0) & (d <= extent_m / 4)
    far = same & upper & (d > extent_m / 4) & (d <= extent_m)
    share, length = np.zeros(3), np.full(3, np.inf)
    for ax in range(3):
        prod = z[:, None, ax] * z[None, :, ax]
        ok = np.isfinite(prod)
        n_near, n_far = near & ok, far & ok
        if n_near.sum() < MIN_PAIRS or n_far.sum() < MIN_PAIRS:
            continue
        r_near, r_far = float(prod[n_near].mean()), float(prod[n_far].mean())
        if r_near <= 0:
            continue
        d_near, d_far = float(d[n_near].mean()), float(d[n_far].mean())
        share[ax] = min(r_near, 0.95)
        if r_far >= r_near:  # no decay within the extent: as long as it may be
            length[ax] = 4 * extent_m
        elif r_far <= 0:  # gone before the far pairs
            length[ax] = d_near
        else:
            length[ax] = float(np.clip((d_far - d_near) / np.log(r_near / r_far), d_near, 4 * extent_m))
    return share, length


def calibrate_sigma(
    store: DatasetStore,
    model: Localizer | NCCBaseline,
    labels: LabelSource,
    *,
    max_samples: int = 300,
    seed: int = 0,
    batch: int = 16,
    floor: np.ndarray | None = None,
) -> SigmaCalibration:
    """Measure the model's error / sigma on its validation split and the per-axis scales
    (``floor``: the sigma floor the tracker applies before the scale, ``tracker.sigma_floor``)."""
    cfg, modality = model.cfg, model.modality
    start = time.perf_counter()
    index = select_samples(store, labels, cfg, "train")
    val = validation_mask(index, cfg.val_fraction)
    if not val.any():
        raise GeoalignError("the model's validation split is empty (val_fraction 0): nothing to calibrate on")
    samples = build_sample_set(store, labels, modality, cfg, "train", index=index.subset(val))
    keys = fixed_keys(samples.pool(), max_samples, cfg, seed)
    if len(keys) < 10:
        raise GeoalignError(f"only {len(keys)} validation samples: too few to calibrate the sigma")
    dataset = LocalizerDataset(samples, labels, modality, cfg)
    err, sigma = [], []
    model.eval()
    with torch.no_grad():
        for i in range(0, len(keys), batch):
            items = [dataset[k] for k in keys[i : i + batch]]
            out = model(torch.stack([x["online"] for x in items]), torch.stack([x["aerial"] for x in items]))
            target = torch.stack([x["target"] for x in items])
            err.append((out["mu"] - target).double().numpy())
            sigma.append(out["sigma"].double().numpy())
    e, s = np.concatenate(err), np.concatenate(sigma)
    if floor is not None:
        s = np.maximum(s, floor)
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    z = e / s
    scale, inliers = per_axis_scale(z)
    idx = keys[:, 0].astype(int)
    unit = np.where(np.abs(z / scale) <= 3.0, z / scale, np.nan)
    share, length = error_correlation(
        unit, samples.index.run[idx], samples.index.spin[idx], samples.index.pose[idx][:, :2, 3], cfg.extent_m
    )
    nees = np.sum(z**2, axis=1)
    nees_scaled = np.sum((z / scale) ** 2, axis=1)
    return SigmaCalibration(
        sigma_scale=scale,
        nees_before=float(nees.mean()),
        nees_after=float(nees_scaled.mean()),
        inlier_nees_before=float(nees[inliers].mean()),
        inlier_nees_after=float(nees_scaled[inliers].mean()),
        outlier_fraction=float(1.0 - inliers.mean()),
        samples=len(z),
        rms_z_before=np.sqrt(np.mean(z**2, axis=0)),
        correlated_share=share,
        correlation_length_m=length,
        info={
            "labels": labels.name,
            "labels_digest": labels.digest(),
            "split": "validation (training region)",
            "seed": seed,
            "seconds": time.perf_counter() - start,
            "method": "per-axis RMS of error/sigma over the 3-sigma inliers (truncation corrected); "
            "correlation: E[z_i z_j] of sample pairs of one validation block, by distance",
        },
    )


def calibration_path(model_dir: str | os.PathLike) -> Path:
    path = Path(model_dir)
    return (path.parent if path.suffix == ".pt" else path) / CALIBRATION_FILE


def model_digest(model_dir: str | os.PathLike) -> str:
    """Digest of the folder's ``model.pt``: a calibration belongs to exactly these weights."""
    import hashlib

    path = calibration_path(model_dir).with_name("model.pt")
    if not path.is_file():
        raise GeoalignError(f"no trained model at {path} (train one first)")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def write_calibration(model_dir: str | os.PathLike, calibration: SigmaCalibration) -> Path:
    path = calibration_path(model_dir)
    data = dict(calibration.to_dict(), model_digest=model_digest(model_dir))
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
    return path


def read_calibration(model_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The stored calibration of a model folder, or None: none stored, or one made for other
    weights (the model was retrained in its folder since), which is then ignored."""
    path = calibration_path(model_dir)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        scale = np.asarray(data["sigma_scale"], dtype=np.float64)
    except (ValueError, KeyError, TypeError) as exc:
        raise GeoalignError(f"{path}: not a sigma calibration ({exc}); delete it to recalibrate") from exc
    if scale.shape != (3,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
        raise GeoalignError(f"{path}: sigma_scale must be three positive numbers, got {data['sigma_scale']}")
    if (
        "model_digest" in data
        and path.with_name("model.pt").is_file()
        and data["model_digest"] != model_digest(path.parent)
    ):
        return None
    return data


def read_sigma_scale(model_dir: str | os.PathLike) -> np.ndarray:
    """The per-axis sigma scale of a model folder: ones where it has no calibration."""
    data = read_calibration(model_dir)
    return np.ones(3) if data is None else np.asarray(data["sigma_scale"], dtype=np.float64)


def read_error_correlation(model_dir: str | os.PathLike) -> tuple[np.ndarray, np.ndarray] | None:
    """(share (3,), length m (3,)) of the model's errors that persist from window to window, from
    its calibration; None where it has none (no calibration, or one made before it was measured)."""
    data = read_calibration(model_dir)
    if data is None or "correlated_share" not in data:
        return None
    return calibration_correlation(data)


def calibration_correlation(data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The (share, length) of a calibration's dict (``to_dict`` or the stored file), None without."""
    if "correlated_share" not in data:
        return None
    share = np.asarray(data["correlated_share"], dtype=np.float64)
    length = np.asarray([np.inf if v is None else v for v in data["correlation_length_m"]], dtype=np.float64)
    return share, length
