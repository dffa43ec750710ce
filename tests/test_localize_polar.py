"""The polar yaw representation without learning: ring sampling convention, shift and rotation
recovered from a raster and its moved copy, config checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geoalign.errors import GeoalignError
from geoalign.localize.config import LocalizerConfig, angular_bins
from geoalign.localize.matching import fit_gaussian
from geoalign.localize.polar import polar_cost_volume, to_polar
from geoalign.localize.raster import grid_offsets


def test_rings_start_along_x_and_turn_towards_y() -> None:
    n = 41
    emb = torch.zeros(1, 1, n, n)
    emb[0, 0, 20 + 6, 20 + 0] = 1.0  # (x, y) = (6, 0) cells: angle 0
    emb[0, 0, 20 + 0, 20 + 6] = 2.0  # (0, 6): angle +90°
    polar = to_polar(emb, torch.tensor([[20.0, 20.0]]), torch.tensor([6.0]), 36)[0, 0, 0]
    assert int(polar.argmax()) == 9 and polar[9] == pytest.approx(2.0)
    assert polar[0] == pytest.approx(1.0) and polar[18] == 0 and polar[27] == 0


def _texture(seed: int = 0):
    """A zero-mean random field of plane waves (1.5-6 m wavelengths): its autocorrelation has
    one sharp peak, so plain correlation must find the true pose."""
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(40, 2))
    k *= (2 * np.pi / rng.uniform(1.5, 6.0, 40) / np.linalg.norm(k, axis=1))[:, None]
    phase = rng.uniform(0, 2 * np.pi, 40)
    return lambda x, y: np.cos(x[..., None] * k[:, 0] + y[..., None] * k[:, 1] + phase).sum(-1)


@pytest.mark.parametrize("pose", [(0.6, -0.4, 2.0), (-1.0, 0.8, -3.0), (0.2, 1.2, 0.0)])
def test_polar_matching_recovers_a_known_shift_and_rotation(pose) -> None:
    cfg = LocalizerConfig(
        grid_m=0.2, extent_m=25.6, search_m=1.6, yaw_candidates=9, yaw_range_deg=4.0, yaw_representation="polar"
    )
    f = _texture()
    off = grid_offsets(cfg.patch_px, cfg.grid_m)
    X, Y = np.meshgrid(off, off, indexing="ij")
    aerial = torch.tensor(f(X, Y)[None, None], dtype=torch.float32)
    off = grid_offsets(cfg.raster_px, cfg.grid_m)
    X, Y = np.meshgrid(off, off, indexing="ij")
    c, s = math.cos(math.radians(pose[2])), math.sin(math.radians(pose[2]))
    online = torch.tensor(f(pose[0] + c * X - s * Y, pose[1] + s * X + c * Y)[None, None], dtype=torch.float32)
    yaws = torch.tensor(cfg.yaws_rad(), dtype=torch.float32)
    one = torch.tensor(1.0)
    scores = polar_cost_volume(aerial, online, yaws, cfg.grid_m, cfg.polar_min_radius_m, one, one, "fft")
    assert scores.shape == (1, cfg.yaw_candidates, 2 * cfg.search_px + 1, 2 * cfg.search_px + 1)
    mu, sigma, _ = fit_gaussian(scores, cfg.grid_m, yaws)
    x, y, yaw = mu[0].tolist()
    assert math.hypot(x - pose[0], y - pose[1]) < 0.05
    assert abs(math.degrees(yaw) - pose[2]) < 0.2
    assert (sigma[0] > 0).all()


def test_polar_config_needs_a_yaw_step_that_divides_a_turn() -> None:
    assert angular_bins(math.radians(1.0)) == 360
    assert LocalizerConfig(yaw_representation="polar", yaw_candidates=13).yaw_representation == "polar"
    with pytest.raises(GeoalignError, match="divide 360"):
        LocalizerConfig(yaw_representation="polar", yaw_candidates=9, yaw_range_deg=3.7)
    with pytest.raises(GeoalignError, match="yaw_representation"):
        LocalizerConfig(yaw_representation="spherical")
    with pytest.raises(GeoalignError, match="yaw_candidates >= 2"):
        LocalizerConfig(yaw_representation="polar", yaw_candidates=1, yaw_range_deg=0.0, perturb_yaw_deg=0.0)
