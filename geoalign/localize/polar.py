"""Yaw by the polar representation: a rotation about the vehicle is a circular shift in angle.

The alternative to rotated templates (matching.rotate_templates, one x-y correlation per yaw
candidate). Here the score volume is built in three steps, each with one x-y correlation at most:

1. a coarse x-y search with the unrotated online embedding (the prior's yaw is within ±3°);
2. both embeddings resampled on rings about the vehicle — the online one about its centre, the
   aerial one about the coarse position — and correlated circularly along the angle by FFT:
   one score per yaw candidate, the candidates being whole angular bins;
3. a fine x-y search with the online embedding rotated by the yaw estimate of step 2.

The volume is ``s_yaw[k] + s_xy[i, j]``, so its softmax is the product of a yaw and an x-y
distribution and ``fit_gaussian`` reads μ and σ per axis from it as from the rotated-template
volume. Same conventions as matching.py (rows x, columns y, shifts (i - s)·grid).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from geoalign.localize.config import angular_bins
from geoalign.localize.matching import cost_volume


def to_polar(emb: torch.Tensor, centre_px: torch.Tensor, radii_px: torch.Tensor, bins: int) -> torch.Tensor:
    """(B, D, R, M): ``emb`` (B, D, H, W) sampled bilinearly at radius r, angle 2π·m/M about
    ``centre_px`` (B, 2) = (row, col); angle 0 along +rows (x), π/2 along +cols (y)."""
    b, _, h, w = emb.shape
    # float32 throughout: under bfloat16 autocast sample positions would be off by up to half a cell
    emb, centre_px, radii_px = emb.float(), centre_px.float(), radii_px.float()
    phi = torch.arange(bins, device=emb.device, dtype=torch.float32) * (2 * math.pi / bins)
    rows = centre_px[:, 0, None, None] + radii_px[None, :, None] * torch.cos(phi)[None, None]  # (B, R, M)
    cols = centre_px[:, 1, None, None] + radii_px[None, :, None] * torch.sin(phi)[None, None]
    grid = torch.stack([(2 * cols + 1) / w - 1, (2 * rows + 1) / h - 1], dim=-1)  # grid_sample's (x, y)
    with torch.autocast(device_type=emb.device.type, enabled=False):
        return F.grid_sample(emb, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def polar_yaw_scores(
    aerial_polar: torch.Tensor, online_polar: torch.Tensor, radii_px: torch.Tensor, shifts: torch.Tensor
) -> torch.Tensor:
    """(B, K): ring-area-weighted mean of <A(r, φ + θ_k), O(r, φ)>, θ_k = shifts[k] bins.

    Circular cross-correlation along the angle by FFT, channels and rings summed in the
    frequency domain; rings weigh by their radius so that each pixel counts as in x-y matching.
    """
    bins = online_polar.shape[-1]
    weight = (radii_px / radii_px.sum()).to(torch.float32)[None, None, :, None]
    with torch.autocast(device_type=online_polar.device.type, enabled=False):
        fa = torch.fft.rfft(aerial_polar.float(), dim=-1)
        fo = torch.fft.rfft(online_polar.float(), dim=-1)
        spec = (fa * fo.conj() * weight).sum(dim=(1, 2))  # (B, M/2+1)
        corr = torch.fft.irfft(spec, n=bins, dim=-1) / bins  # corr[k] = mean_φ A[φ + k] O[φ]
    return corr[:, shifts % bins]


def soft_mean_xy(scores: torch.Tensor, grid_m: float) -> torch.Tensor:
    """(B, 2) probability-weighted x, y (m) of a (B, 1, S, S) score map."""
    b, _, s, _ = scores.shape
    prob = torch.softmax(scores.float().reshape(b, -1), dim=1).view(b, s, s)
    pos = (torch.arange(s, device=scores.device, dtype=torch.float32) - (s - 1) / 2) * grid_m
    return torch.stack([(prob.sum(2) * pos).sum(1), (prob.sum(1) * pos).sum(1)], dim=1)


def polar_cost_volume(
    aerial_emb: torch.Tensor,
    online_emb: torch.Tensor,
    yaws: torch.Tensor,
    grid_m: float,
    min_radius_m: float,
    xy_scale: torch.Tensor,
    yaw_scale: torch.Tensor,
    method: str = "auto",
) -> torch.Tensor:
    """(B, K, S, S) scores (softmax-ready, temperatures applied) with yaw from the polar step.

    ``yaws`` must be evenly spaced and symmetric about 0 (LocalizerConfig.yaws_rad).
    """
    n, p = online_emb.shape[-1], aerial_emb.shape[-1]
    b, k = online_emb.shape[0], yaws.shape[0]
    step = float(yaws[1] - yaws[0]) if k > 1 else 0.0
    bins = angular_bins(step)
    shifts = torch.round(yaws / step).long()
    zero = torch.zeros(1, device=yaws.device, dtype=yaws.dtype)
    coarse = cost_volume(aerial_emb, online_emb, zero, method) * xy_scale  # (B, 1, S, S)
    xy0 = soft_mean_xy(coarse, grid_m).detach()  # a search, not an output: no gradient through it
    radii = torch.arange(min_radius_m / grid_m, (n - 1) / 2, 1.0, device=online_emb.device, dtype=torch.float32)
    centre_o = torch.full((b, 2), (n - 1) / 2, device=online_emb.device, dtype=torch.float32)
    centre_a = (p - 1) / 2 + xy0 / grid_m
    s_yaw = (
        polar_yaw_scores(
            to_polar(aerial_emb, centre_a, radii, bins), to_polar(online_emb, centre_o, radii, bins), radii, shifts
        )
        * yaw_scale
    )  # (B, K)
    prob_yaw = torch.softmax(s_yaw, dim=1)
    yaw_hat = (prob_yaw * yaws[None].float()).sum(dim=1)  # (B,)
    fine = cost_volume(aerial_emb, online_emb, yaw_hat[:, None], method) * xy_scale  # (B, 1, S, S): own yaw each
    return s_yaw[:, :, None, None] + fine
