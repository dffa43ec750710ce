"""The classical baseline: masked normalized cross-correlation of LiDAR height against DSM height.

No learning. The online max-height raster (only occupied cells count) is rotated by each yaw
candidate and correlated with the DSM height patch over the same search window as the learned
model; NCC / temperature then goes through the same softmax and Gaussian fit. Both heights are
clipped to ``clip_m`` first: the car's LiDAR sees walls up to a few metres, the DSM whole roofs,
and clipping makes a building a building in both.
"""

from __future__ import annotations

import torch
from torch import nn

from geoalign.errors import GeoalignError
from geoalign.localize.config import LocalizerConfig, check_modality
from geoalign.localize.matching import (
    correlate_conv,
    correlate_fft,
    fit_gaussian,
    pick_correlation,
    rotate_templates,
)
from geoalign.localize.raster import aerial_channels


class NCCBaseline(nn.Module):
    """Same interface as ``Localizer``: forward(online, aerial) -> {mu, sigma, prob}."""

    yaws: torch.Tensor  # a registered buffer (Module.__getattr__ is typed Tensor | Module)

    def __init__(
        self,
        cfg: LocalizerConfig,
        modality: str = "dsm",
        temperature: float = 0.015,
        clip_m: tuple[float, float] = (-1.0, 3.0),
    ) -> None:
        super().__init__()
        if "dsm" not in check_modality(modality):
            raise GeoalignError("the NCC baseline needs the DSM (modality 'dsm' or 'rgb+dsm')")
        self.cfg, self.modality = cfg, modality
        self.temperature, self.clip_m = float(temperature), clip_m
        self.dsm_channel = aerial_channels(modality).index("dsm")
        self.register_buffer("yaws", torch.tensor(cfg.yaws_rad(), dtype=torch.float32), persistent=False)

    def ncc_volume(self, online: torch.Tensor, aerial: torch.Tensor) -> torch.Tensor:
        """(B, K, S, S) masked NCC in [-1, 1]."""
        corr = correlate_fft if pick_correlation(self.cfg.correlation) == "fft" else correlate_conv
        height = online[:, 0:1].clamp(*self.clip_m)
        occupied = (online[:, 3:4] > 0.5).to(height.dtype)
        dsm = (aerial[:, self.dsm_channel : self.dsm_channel + 1] * self.cfg.height_scale_m).clamp(*self.clip_m)
        stack = torch.cat([occupied, occupied * height, occupied * height * height], 1)
        rot = rotate_templates(stack, self.yaws)  # (B, K, 3, n, n): M, M*T, M*T^2
        m, mt, mtt = rot[:, :, 0:1], rot[:, :, 1:2], rot[:, :, 2:3]
        w = m.sum(dim=(2, 3, 4)).clamp_min(1.0)[..., None, None]  # (B, K, 1, 1)
        mean_a = corr(dsm, m) / w
        var_a = corr(dsm * dsm, m) / w - mean_a**2
        mean_t = mt.sum(dim=(2, 3, 4))[..., None, None] / w
        var_t = mtt.sum(dim=(2, 3, 4))[..., None, None] / w - mean_t**2
        cov = corr(dsm, mt) / w - mean_a * mean_t
        return cov / torch.sqrt(var_a.clamp_min(1e-6) * var_t.clamp_min(1e-6))

    @torch.no_grad()
    def forward(self, online: torch.Tensor, aerial: torch.Tensor) -> dict[str, torch.Tensor]:
        ncc = self.ncc_volume(online.float(), aerial.float())
        mu, sigma, prob = fit_gaussian(ncc / self.temperature, self.cfg.grid_m, self.yaws)
        return {"mu": mu, "sigma": sigma, "prob": prob, "ncc": ncc}
