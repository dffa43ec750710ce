"""Inference: load a trained localizer, localize one frame, draw the reference's Fig. 5.

``localize(model, online_raster, aerial_patch)`` returns the vehicle pose in the prior frame
(x forward, y left, θ counter-clockwise; m, rad) with its 1-sigma per axis. ``model`` is a
``Localizer`` or an ``NCCBaseline``: both take the same inputs.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from geoalign.errors import GeoalignError
from geoalign.figures import pyplot, save_png
from geoalign.localize import se2
from geoalign.localize.config import LocalizerConfig
from geoalign.localize.labels import DELIVERED
from geoalign.localize.model import Localizer
from geoalign.localize.online import OnlineRasterBuilder
from geoalign.localize.raster import ONLINE_CHANNELS, AerialMaps, AerialPatch, aerial_channels, aerial_patch

if TYPE_CHECKING:
    from geoalign.localize.baseline import NCCBaseline


class Estimate(NamedTuple):
    x: float
    y: float
    theta: float
    sigma_x: float
    sigma_y: float
    sigma_theta: float


def load_localizer(path: str | os.PathLike, device: str = "cpu") -> Localizer:
    """A trained ``Localizer`` from ``model.pt`` (or the training folder that holds it)."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.pt"
    if not path.is_file():
        raise GeoalignError(f"no trained model at {path} (train one first)")
    try:
        blob = torch.load(path, map_location=device, weights_only=False)
        model = Localizer(LocalizerConfig.from_dict(blob["config"]), blob["modality"])
        model.load_state_dict(blob["model"])
        # the orthophoto it was trained on, which it is judged on too (api.resolve_labels)
        model.orthophoto = blob.get("orthophoto") or DELIVERED
    except (KeyError, RuntimeError, EOFError, OSError) as exc:
        raise GeoalignError(f"{path}: not a geoalign localizer ({exc})") from exc
    return model.eval()


def _as_tensor(a: np.ndarray | torch.Tensor | AerialPatch, what: str, channels: int, size: int) -> torch.Tensor:
    """(1, C, size, size) float32, with clear errors for a wrong shape or non-finite values."""
    if isinstance(a, AerialPatch):
        a = a.data
    t = torch.as_tensor(np.asarray(a, dtype=np.float32) if not isinstance(a, torch.Tensor) else a).float()
    t = t[None] if t.ndim == 3 else t
    if t.ndim != 4 or t.shape[1:] != (channels, size, size):
        raise GeoalignError(f"{what} must have shape ({channels}, {size}, {size}), got {tuple(t.shape[1:])}")
    if not torch.isfinite(t).all():
        raise GeoalignError(f"{what} contains NaN/inf: fill missing DSM first (aerial_patch fills and counts it)")
    return t


def prepare_inputs(model: Localizer | NCCBaseline, online_raster, aerial_patch) -> tuple[torch.Tensor, torch.Tensor]:
    cfg: LocalizerConfig = model.cfg
    on = _as_tensor(online_raster, "online raster", len(ONLINE_CHANNELS), cfg.raster_px)
    ae = _as_tensor(aerial_patch, "aerial patch", len(aerial_channels(model.modality)), cfg.patch_px)
    if not (on[:, 3] > 0).any():
        raise GeoalignError("the online raster is empty: no LiDAR points in its spins")
    return on, ae


@torch.no_grad()
def localize(model: Localizer | NCCBaseline, online_raster, aerial_patch) -> Estimate:
    """(x, y, θ, σx, σy, σθ) of the vehicle in the prior frame, from one online raster and patch."""
    on, ae = prepare_inputs(model, online_raster, aerial_patch)
    model.eval()
    dev = next(iter(model.buffers())).device
    out = model(on.to(dev), ae.to(dev))
    mu, sigma = out["mu"][0].double().cpu().numpy(), out["sigma"][0].double().cpu().numpy()
    return Estimate(*(float(v) for v in mu), *(float(v) for v in sigma))


@torch.no_grad()
def localize_batch(model: Localizer | NCCBaseline, online_rasters, aerial_patches) -> list[Estimate]:
    """``localize`` of B frames in one model call: (B, 4, n, n) online rasters and (B, C, m, m)
    patches (arrays, tensors, or sequences of per-frame ones) -> B estimates, each in its own
    prior frame. Every module acts per sample (GroupNorm, one correlation group per item), so each
    equals its single-frame ``localize`` to float rounding."""
    stack = [
        np.stack([np.asarray(getattr(a, "data", a)) for a in x]) if isinstance(x, (list, tuple)) else x
        for x in (online_rasters, aerial_patches)
    ]
    on, ae = prepare_inputs(model, *stack)
    empty = torch.nonzero(~(on[:, 3] > 0).flatten(1).any(dim=1)).flatten().tolist()
    if empty:
        raise GeoalignError(f"online rasters {empty} of the batch are empty: no LiDAR points in their spins")
    if on.shape[0] != ae.shape[0]:
        raise GeoalignError(f"{on.shape[0]} online rasters but {ae.shape[0]} aerial patches")
    model.eval()
    dev = next(iter(model.buffers())).device
    out = model(on.to(dev), ae.to(dev))
    mu, sigma = out["mu"].double().cpu().numpy(), out["sigma"].double().cpu().numpy()
    return [Estimate(*(float(v) for v in m), *(float(v) for v in s)) for m, s in zip(mu, sigma)]


@dataclass(frozen=True)
class WindowLocalization:
    """One window localized: the estimate in the prior frame, the prior and the pose (SE(2), local
    map frame), the model's inputs, and the figure's path when one was drawn."""

    estimate: Estimate
    prior: np.ndarray
    pose: np.ndarray
    online: np.ndarray  # the online raster
    patch: AerialPatch
    figure: Path | None = None


def localize_window(
    model: Localizer | NCCBaseline,
    *,
    builder: OnlineRasterBuilder,
    maps: AerialMaps,
    run: str,
    spin: int,
    prior: np.ndarray,
    z: float,
    figure: str | os.PathLike | None = None,
    title: str = "",
    strict: bool = True,
) -> WindowLocalization:
    """Localize the window ending at ``spin`` of ``run`` from the SE(2) ``prior`` (vehicle height
    ``z``): online raster, aerial patch around the prior, the model; optionally its figure.
    ``strict=False`` lets a patch reach past the aerial map (missing cells empty)."""
    patch = aerial_patch(maps, prior, z, model.modality, model.cfg, strict=strict)
    online = builder.build(run, spin)
    est = localize(model, online, patch)
    pose = se2.compose(prior, np.array(est[:3]))
    drawn = localization_figure(model, online, patch, figure, title=title) if figure is not None else None
    return WindowLocalization(est, np.asarray(prior, dtype=np.float64), pose, online, patch, drawn)


def _pca_rgb(emb: np.ndarray) -> np.ndarray:
    """(H, W, 3) image of the first three principal components of a (D, H, W) embedding."""
    d, h, w = emb.shape
    x = emb.reshape(d, -1).T
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    comp = x @ vt[: min(3, d)].T
    comp = np.pad(comp, ((0, 0), (0, 3 - comp.shape[1])))
    lo, hi = np.percentile(comp, 1, axis=0), np.percentile(comp, 99, axis=0)
    return np.clip((comp - lo) / np.maximum(hi - lo, 1e-9), 0, 1).reshape(h, w, 3)


def _view(a: np.ndarray) -> np.ndarray:
    """Rows are x (forward), columns y (left): flip both so forward is up and left is left."""
    return a[::-1, ::-1]


def localization_figure(
    model: Localizer | NCCBaseline, online_raster, aerial_patch, path: str | os.PathLike, title: str = ""
) -> Path:
    """A PNG like the reference's Fig. 5: inputs, embeddings (first 3 PCA components), cost volume."""
    plt = pyplot()
    on, ae = prepare_inputs(model, online_raster, aerial_patch)
    with torch.no_grad():
        out = model.eval()(on, ae)
    chans = aerial_channels(model.modality)
    panels = _panels(model, on[0].numpy(), ae[0].numpy(), chans, out)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.1 * len(panels), 3.4))
    for ax, (name, img, kw) in zip(axes, panels):
        ax.imshow(img, **kw)
        ax.set_title(name, fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
    mu = out["mu"][0].numpy()
    fig.suptitle(title or f"x {mu[0]:+.2f} m, y {mu[1]:+.2f} m, yaw {math.degrees(mu[2]):+.2f}°", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi=110)


def _panels(model, on: np.ndarray, ae: np.ndarray, chans: tuple[str, ...], out: dict) -> list:
    panels = []
    if "dsm" in chans:
        panels.append(("DSM patch (height above vehicle)", _view(ae[chans.index("dsm")]), {"cmap": "viridis"}))
    panels.append(("online LiDAR (max height)", _view(np.where(on[3] > 0, on[0], np.nan)), {"cmap": "viridis"}))
    if "red" in chans:
        i = chans.index("red")
        panels.append(("imagery", _view(np.clip(ae[i : i + 3].transpose(1, 2, 0), 0, 1)), {}))
    if "online_emb" in out:
        panels.append(("online embedding (PCA)", _view(_pca_rgb(out["online_emb"][0].numpy())), {}))
        panels.append(("geospatial embedding (PCA)", _view(_pca_rgb(out["aerial_emb"][0].numpy())), {}))
    prob = out["prob"][0].numpy()
    k = int(np.argmax(prob.sum(axis=(1, 2))))
    yaw = math.degrees(float(model.yaws[k]))
    panels.append((f"cost volume at yaw {yaw:+.1f}°", _view(prob[k]), {"cmap": "magma"}))
    return panels
