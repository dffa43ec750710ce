"""Matching: rotated templates, the (yaw, x, y) cost volume, the Gaussian fit and the loss.

Conventions (see raster.py): rows are x, columns y, both at ``grid_m``. The aerial embedding
(B, D, P, P) has P = n + 2s; the online embedding (B, D, n, n). For yaw candidate θ_k the online
embedding is rotated by θ_k about the vehicle, and the cost volume is

    C[b, k, i, j] = mean_q <A[b, :, q + (i, j)], O_k[b, :, q]>,

so C peaks at the vehicle pose in the prior frame: x = (i - s)·grid, y = (j - s)·grid, yaw = θ_k.
"""

from __future__ import annotations

import math
from typing import Any, cast

import torch
import torch.nn.functional as F


def good_fft_size(n: int) -> int:
    """Smallest m >= n whose prime factors are 2, 3 and 5 (fast for pocketfft and cuFFT)."""
    m = n
    while True:
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1:
            return m
        m += 1


def rotate_templates(emb: torch.Tensor, yaws: torch.Tensor) -> torch.Tensor:
    """(B, K, D, n, n): ``emb`` (B, D, n, n) rotated by each yaw about its centre; ``yaws`` is
    (K,) for the same candidates for every item or (B, K) for candidates per item.

    Output pixel q samples the input at R(-θ) q, so content turns by +θ (counter-clockwise in
    the x-y plane). In affine_grid's (col, row) = (y, x) order that is [[c, -s], [s, c]].
    """
    b, d, h, w = emb.shape
    yaws = yaws.expand(b, -1) if yaws.ndim == 1 else yaws
    k = yaws.shape[1]
    c, s = torch.cos(yaws), torch.sin(yaws)
    zero = torch.zeros_like(c)
    theta = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1)], -2)  # (B, K, 2, 3)
    theta = theta.to(emb.dtype).reshape(b * k, 2, 3)
    # the K sampling grids stacked along the rows: one grid_sample reads each item once, with no
    # K-fold copy of the embedding to sample from and none to sum its gradient over
    grid = F.affine_grid(theta, [b * k, 1, h, w], align_corners=False).view(b, k * h, w, 2)
    out = F.grid_sample(emb, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B, D, K·h, w)
    return out.view(b, d, k, h, w).transpose(1, 2)


def _irfft2_cropped(spec: torch.Tensor, size: int, rows: int, cols: int) -> torch.Tensor:
    """irfft2 of a (size, size) spectrum keeping only the first rows x cols: the inverse along
    the rows first, cropped before the real inverse along the columns."""
    half = torch.fft.ifft(spec, dim=-2)[..., :rows, :]
    return torch.fft.irfft(half, n=size, dim=-1)[..., :cols]


class _FFTCorrelation(torch.autograd.Function):
    """Valid cross-correlation by FFT with a hand-written backward.

    Autograd through rfft2(s=...) builds zero-padded full-size gradients and inverse-transforms
    all of them; here the backward reuses the forward's spectra and crops each inverse to what
    its input needs (a demo training step's correlation 1.2x faster, bench/bench_localize.py).
    With m >= P, circular wrap-around never reaches the valid shifts (0..P-n) or, in the
    backward, the template's n x n support and the patch's P x P.
    """

    @staticmethod
    def forward(ctx: Any, aerial: torch.Tensor, templates: torch.Tensor) -> torch.Tensor:
        p, n = aerial.shape[-1], templates.shape[-1]
        size, out = good_fft_size(p), p - n + 1
        fa = torch.fft.rfft2(aerial, s=(size, size))  # (B, D, m, m/2+1)
        ft = torch.fft.rfft2(templates, s=(size, size))  # (B, K, D, m, m/2+1)
        spec = torch.einsum("bdxy,bkdxy->bkxy", fa, ft.conj())  # channel sum in the frequency domain
        ctx.save_for_backward(fa, ft)
        ctx.sizes = (size, p, n)
        return _irfft2_cropped(spec, size, out, out)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        fa, ft = ctx.saved_tensors
        size, p, n = ctx.sizes
        g = torch.fft.rfft2(grad, s=(size, size))  # (B, K, m, m/2+1)
        grad_aerial = grad_templates = None
        if ctx.needs_input_grad[0]:  # d/dA: the gradient convolved with each template, summed over K
            grad_aerial = _irfft2_cropped(torch.einsum("bkxy,bkdxy->bdxy", g, ft), size, p, p)
        if ctx.needs_input_grad[1]:  # d/dT: the patch correlated with the gradient
            grad_templates = _irfft2_cropped(fa.unsqueeze(1) * g.conj().unsqueeze(2), size, n, n)
        return grad_aerial, grad_templates


def correlate_fft(aerial: torch.Tensor, templates: torch.Tensor) -> torch.Tensor:
    """Valid cross-correlation by FFT: (B, D, P, P) x (B, K, D, n, n) -> (B, K, P-n+1, P-n+1),
    always in float32 (also under autocast)."""
    with torch.autocast(device_type=aerial.device.type, enabled=False):
        return cast(torch.Tensor, _FFTCorrelation.apply(aerial.float(), templates.float()))


def correlate_conv(aerial: torch.Tensor, templates: torch.Tensor) -> torch.Tensor:
    """Valid cross-correlation by one grouped conv2d (one group per batch item)."""
    b, k, d, n, _ = templates.shape
    p = aerial.shape[-1]
    out = F.conv2d(aerial.reshape(1, b * d, p, p), templates.reshape(b * k, d, n, n), groups=b)
    return out.view(b, k, p - n + 1, p - n + 1)


def pick_correlation(method: str, *tensors: torch.Tensor) -> str:
    """ "auto": FFT when gradients flow (training), direct conv2d otherwise (inference).

    Measured by bench/bench_localize.py at the demo grid on CPU: with backward, FFT is ~3x
    faster than conv2d (whose weight gradient is a huge correlation); forward only, conv2d
    is ~2x faster than FFT (no padding to the FFT size, no complex products over D channels).
    """
    if method != "auto":
        return method
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    return "fft" if grad else "conv"


def cost_volume(
    aerial_emb: torch.Tensor, online_emb: torch.Tensor, yaws: torch.Tensor, method: str = "auto"
) -> torch.Tensor:
    """(B, K, S, S) mean per-pixel correlation of the rotated online templates over the patch
    (``yaws`` (K,) or (B, K), as for rotate_templates)."""
    templates = rotate_templates(online_emb, yaws)
    method = pick_correlation(method, aerial_emb, online_emb)
    corr = correlate_fft(aerial_emb, templates) if method == "fft" else correlate_conv(aerial_emb, templates)
    n = online_emb.shape[-1]
    return corr / float(n * n)


def fit_gaussian(
    scores: torch.Tensor, grid_m: float, yaws: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Softmax over the volume, then per axis the mean and the second moment around it.

    Returns mu (B, 3) and sigma (B, 3) as (x m, y m, yaw rad), and the probabilities (B, K, S, S).
    Sub-pixel: the mean is a probability-weighted average of cell positions.
    """
    b, k, sx, sy = scores.shape
    prob = torch.softmax(scores.float().reshape(b, -1), dim=1).view(b, k, sx, sy)
    axes = [
        ((torch.arange(sx, device=scores.device) - (sx - 1) / 2) * grid_m, prob.sum(dim=(1, 3))),
        ((torch.arange(sy, device=scores.device) - (sy - 1) / 2) * grid_m, prob.sum(dim=(1, 2))),
        (yaws.to(scores.device).float(), prob.sum(dim=(2, 3))),
    ]
    mus, sigmas = [], []
    for pos, p in axes:
        mu = (p * pos).sum(dim=1)
        var = (p * (pos[None] - mu[:, None]) ** 2).sum(dim=1)
        mus.append(mu)
        sigmas.append(torch.sqrt(var + 1e-12))
    return torch.stack(mus, 1), torch.stack(sigmas, 1), prob


def localization_loss(
    mu: torch.Tensor,
    sigma: torch.Tensor,
    target: torch.Tensor,
    sigma_hat: torch.Tensor,
    alpha_xy: float,
    alpha_yaw: float,
) -> torch.Tensor:
    """Mean over the batch of Σ|μ - μ̂| + α|σ - σ̂|; x, y in metres, yaw in degrees.

    Yaw enters in degrees so that 1° weighs like 1 m (radians would make yaw ~60x too cheap).
    """
    scale = torch.tensor([1.0, 1.0, 180.0 / math.pi], device=mu.device)
    alpha = torch.tensor([alpha_xy, alpha_xy, alpha_yaw], device=mu.device)
    err = (mu - target).abs() * scale
    sig = (sigma - sigma_hat).abs() * scale * alpha
    return (err + sig).sum(dim=1).mean()
