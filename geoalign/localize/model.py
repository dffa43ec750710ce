"""The learned localizer: two small U-Nets and the cost-volume head.

``Localizer.forward(online, aerial)`` takes the online raster (B, 4, n, n) with heights in metres
(as ``raster.rasterize`` makes it) and the aerial patch (B, C, P, P) (as ``raster.aerial_patch``
makes it) and returns the Gaussian fit of the vehicle pose in the prior frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from geoalign.localize.config import LocalizerConfig, check_modality
from geoalign.localize.labels import DELIVERED
from geoalign.localize.matching import cost_volume, fit_gaussian
from geoalign.localize.polar import polar_cost_volume
from geoalign.localize.raster import ONLINE_CHANNELS, aerial_channels


def _block(cin: int, cout: int) -> nn.Sequential:
    """Two 3x3 convolutions with GroupNorm (batch-size independent) and ReLU."""
    groups = 4 if cout % 4 == 0 else 1
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.GroupNorm(groups, cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.GroupNorm(groups, cout),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """A fully convolutional U-Net: len(widths) levels, output at the input resolution."""

    def __init__(self, cin: int, widths: tuple[int, ...], cout: int) -> None:
        super().__init__()
        self.down = nn.ModuleList(
            [_block(cin, widths[0])] + [_block(widths[i - 1], widths[i]) for i in range(1, len(widths))]
        )
        self.up = nn.ModuleList(
            [_block(widths[i] + widths[i - 1], widths[i - 1]) for i in range(len(widths) - 1, 0, -1)]
        )
        self.head = nn.Conv2d(widths[0], cout, 1)
        self.factor = 2 ** (len(widths) - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        # pad to a multiple of the total downsampling so skips line up; cropped at the end
        ph, pw = (-h) % self.factor, (-w) % self.factor
        x = F.pad(x, (0, pw, 0, ph))
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        return self.head(x)[..., :h, :w]


class Localizer(nn.Module):
    """Online encoder + geospatial encoder + cost volume (rotated templates or polar yaw) + Gaussian fit."""

    # registered buffers (Module.__getattr__ is typed Tensor | Module)
    yaws: torch.Tensor
    online_scale: torch.Tensor

    def __init__(self, cfg: LocalizerConfig, modality: str) -> None:
        super().__init__()
        self.cfg, self.modality = cfg, check_modality(modality)
        self.orthophoto = DELIVERED  # which orthophoto it was trained on (LabelSource.orthophoto)
        self.online_encoder = UNet(len(ONLINE_CHANNELS), cfg.widths, cfg.embed_dim)
        self.aerial_encoder = UNet(len(aerial_channels(modality)), cfg.widths, cfg.embed_dim)
        # learned temperature of the softmax over the cost volume
        self.log_scale = nn.Parameter(torch.tensor(0.0))
        if cfg.yaw_representation == "polar":  # the yaw scores have their own temperature
            self.log_scale_yaw = nn.Parameter(torch.tensor(0.0))
        self.register_buffer("yaws", torch.tensor(cfg.yaws_rad(), dtype=torch.float32), persistent=False)
        scale = torch.ones(len(ONLINE_CHANNELS))
        scale[:2] = 1.0 / cfg.height_scale_m
        self.register_buffer("online_scale", scale.view(1, -1, 1, 1), persistent=False)

    def embed(self, online: torch.Tensor, aerial: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.online_encoder(online * self.online_scale), self.aerial_encoder(aerial)

    def forward(self, online: torch.Tensor, aerial: torch.Tensor) -> dict[str, torch.Tensor]:
        emb_o, emb_a = self.embed(online, aerial)
        if self.cfg.yaw_representation == "polar":
            scores = polar_cost_volume(
                emb_a,
                emb_o,
                self.yaws,
                self.cfg.grid_m,
                self.cfg.polar_min_radius_m,
                torch.exp(self.log_scale),
                torch.exp(self.log_scale_yaw),
                self.cfg.correlation,
            )
        else:
            scores = cost_volume(emb_a, emb_o, self.yaws, self.cfg.correlation) * torch.exp(self.log_scale)
        mu, sigma, prob = fit_gaussian(scores, self.cfg.grid_m, self.yaws)
        return {"mu": mu, "sigma": sigma, "prob": prob, "online_emb": emb_o, "aerial_emb": emb_a}
