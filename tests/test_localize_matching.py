"""Matching without learning: Gaussian fit, cost-volume conventions, NCC recovery, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from affine import Affine

from geoalign.errors import GeoalignError
from geoalign.io.raster import Raster
from geoalign.localize.baseline import NCCBaseline
from geoalign.localize.config import LocalizerConfig, localizer_preset
from geoalign.localize.infer import localize
from geoalign.localize.matching import (
    _FFTCorrelation,
    correlate_conv,
    correlate_fft,
    cost_volume,
    fit_gaussian,
    good_fft_size,
)
from geoalign.localize.model import Localizer
from geoalign.localize.raster import AerialMaps, aerial_patch, grid_offsets


def test_gaussian_fit_recovers_a_subpixel_peak() -> None:
    k, s = 13, 12
    yaws = torch.linspace(-6, 6, k) * 0.01  # 0.01 rad steps
    grid = 0.2
    mu = np.array([0.37 * grid * 3.1, -1.23 * grid, 0.0137])  # x, y in m (fractional cells), yaw rad
    sig = np.array([1.6 * grid, 2.1 * grid, 1.4 * 0.01])
    ax = (torch.arange(2 * s + 1) - s).double() * grid
    X, Y = torch.meshgrid(ax, ax, indexing="ij")
    th = yaws.double()[:, None, None]
    logp = -0.5 * (((X - mu[0]) / sig[0]) ** 2 + ((Y - mu[1]) / sig[1]) ** 2 + ((th - mu[2]) / sig[2]) ** 2)
    m, sd, prob = fit_gaussian(logp[None].float() + 3.0, grid, yaws)  # an offset must not matter
    assert prob.sum().item() == pytest.approx(1.0, abs=1e-5)
    err_px = (m[0].double().numpy() - mu) / np.array([grid, grid, 0.01])
    assert np.abs(err_px).max() < 0.05
    assert np.allclose(sd[0].double().numpy(), sig, rtol=0.10)


def test_cost_volume_convention_and_fft_equals_conv() -> None:
    n, s = 21, 3
    online = torch.zeros(1, 1, n, n)
    online[0, 0, 10 + 5, 10 + 2] = 1.0  # a point at (x, y) = (5, 2) cells in the vehicle frame
    yaws = torch.tensor([-math.pi / 2, 0.0, math.pi / 2])
    aerial = torch.zeros(1, 1, n + 2 * s, n + 2 * s)
    c = (n + 2 * s - 1) // 2
    # vehicle at (1, -2) cells, yaw +90° in the prior frame: the point appears at (1 - 2, -2 + 5)
    aerial[0, 0, c + 1 - 2, c - 2 + 5] = 1.0
    vol = cost_volume(aerial, online, yaws, "fft")
    k, i, j = np.unravel_index(int(vol.argmax()), vol.shape[1:])
    assert (k, i - s, j - s) == (2, 1, -2)
    a, t = torch.randn(2, 3, 30, 30, requires_grad=True), torch.randn(2, 4, 3, 22, 22, requires_grad=True)
    f, g = correlate_fft(a, t), correlate_conv(a, t)
    assert torch.allclose(f, g, atol=1e-3)
    ga = torch.autograd.grad(f.sum(), a)[0]
    gb = torch.autograd.grad(g.sum(), a)[0]
    assert torch.allclose(ga, gb, atol=1e-3)
    assert good_fft_size(138) == 144 and good_fft_size(128) == 128


def test_fft_correlation_backward_is_the_exact_gradient() -> None:
    """The hand-written backward of the FFT correlation against finite differences (float64,
    a patch whose FFT size is padded: 23 -> 24) and against conv2d's autograd, for both inputs."""
    a = torch.randn(2, 3, 23, 23, dtype=torch.float64, requires_grad=True)
    t = torch.randn(2, 4, 3, 17, 17, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_FFTCorrelation.apply, (a, t))
    w = torch.randn(2, 4, 7, 7)
    a32, t32 = a.detach().float().requires_grad_(), t.detach().float().requires_grad_()
    fft_grads = torch.autograd.grad((correlate_fft(a32, t32) * w).sum(), (a32, t32))
    conv_grads = torch.autograd.grad((correlate_conv(a32, t32) * w).sum(), (a32, t32))
    for f, c in zip(fft_grads, conv_grads):
        assert torch.allclose(f, c, atol=1e-3)


def _scene(seed: int = 0):
    """Heights of random boxes, as a function of frame coordinates (exact, no resampling)."""
    rng = np.random.default_rng(seed)
    centre, size, height = rng.uniform(-30, 30, (60, 2)), rng.uniform(1, 6, (60, 2)), rng.uniform(0.5, 3, 60)

    def heights(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.zeros_like(x)
        for (cx, cy), (sx, sy), h in zip(centre, size, height):
            out = np.maximum(out, np.where((abs(x - cx) < sx / 2) & (abs(y - cy) < sy / 2), h, 0.0))
        return out

    return heights


def _pair(cfg: LocalizerConfig, pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Online raster of a vehicle at ``pose`` in the prior frame, and the aerial patch of the prior."""
    f = _scene()
    off = grid_offsets(cfg.patch_px, cfg.grid_m)
    X, Y = np.meshgrid(off, off, indexing="ij")
    aerial = f(X, Y)[None] / cfg.height_scale_m
    off = grid_offsets(cfg.raster_px, cfg.grid_m)
    X, Y = np.meshgrid(off, off, indexing="ij")
    c, s = math.cos(pose[2]), math.sin(pose[2])
    h = f(pose[0] + c * X - s * Y, pose[1] + s * X + c * Y)
    occupied = np.random.default_rng(1).random(h.shape) < 0.7  # LiDAR leaves gaps
    online = np.stack([h * occupied, h * occupied, np.zeros_like(h), occupied]).astype(np.float32)
    return online, aerial.astype(np.float32)


@pytest.mark.parametrize("correlation", ["fft", "conv"])
def test_ncc_recovers_shift_and_rotation(correlation: str) -> None:
    cfg = LocalizerConfig(
        grid_m=0.2, extent_m=25.6, search_m=1.6, yaw_candidates=9, yaw_range_deg=4.0, correlation=correlation
    )
    pose = (0.7, -0.4, math.radians(2.0))
    online, aerial = _pair(cfg, pose)
    est = localize(NCCBaseline(cfg, "dsm", temperature=0.03), online, aerial)
    assert math.hypot(est.x - pose[0], est.y - pose[1]) < 0.1
    assert abs(math.degrees(est.theta - pose[2])) < 0.3
    assert 0 < est.sigma_x < 0.5 and 0 < est.sigma_theta < math.radians(3)


def _maps(dsm: np.ndarray, res: float = 0.5) -> AerialMaps:
    h, w = dsm.shape
    t = Affine(res, 0, -w * res / 2, 0, -res, h * res / 2)  # local = map (origin 0), north up
    return AerialMaps(Raster(dsm.astype(np.float32), t, "EPSG:32632", float("nan"), ("height",)), None, (0.0, 0.0, 0.0))


def test_prior_outside_the_map_and_nan_dsm_are_clear() -> None:
    cfg = localizer_preset("tiny")
    dsm = np.full((200, 200), 2.0)  # 100 m x 100 m around the origin
    patch = aerial_patch(_maps(dsm), np.array([3.0, -4.0, 0.5]), 1.0, "dsm", cfg)
    assert patch.nodata_fraction == 0 and np.allclose(patch.data, 1.0 / cfg.height_scale_m)
    with pytest.raises(GeoalignError, match="outside the aerial DSM"):
        aerial_patch(_maps(dsm), np.array([40.0, 0.0, 0.0]), 0.0, "dsm", cfg)
    holes = dsm.copy()
    holes[100:104, 90:110] = np.nan  # a few missing pixels: filled with ground level and counted
    patch = aerial_patch(_maps(holes), np.zeros(3), 0.0, "dsm", cfg)
    assert 0 < patch.nodata_fraction < cfg.max_nodata_fraction and np.isfinite(patch.data).all()
    assert patch.data.min() == 0.0
    holes[80:120, 80:120] = np.nan  # most of the patch missing: an error, never a silent guess
    with pytest.raises(GeoalignError, match="missing"):
        aerial_patch(_maps(holes), np.zeros(3), 0.0, "dsm", cfg)
    with pytest.raises(GeoalignError, match="orthophoto"):
        aerial_patch(_maps(dsm), np.zeros(3), 0.0, "rgb", cfg)


def test_localize_rejects_bad_arrays() -> None:
    cfg = localizer_preset("tiny")
    model = Localizer(cfg, "dsm")
    online = np.zeros((4, cfg.raster_px, cfg.raster_px), np.float32)
    aerial = np.zeros((1, cfg.patch_px, cfg.patch_px), np.float32)
    with pytest.raises(GeoalignError, match="empty"):
        localize(model, online, aerial)
    online[3] = 1.0
    bad = aerial.copy()
    bad[0, 3, 3] = np.nan
    with pytest.raises(GeoalignError, match="NaN"):
        localize(model, online, bad)
    with pytest.raises(GeoalignError, match="shape"):
        localize(model, online[:, :-1], aerial)
    est = localize(model, online, aerial)
    assert all(math.isfinite(v) for v in est)
    with pytest.raises(GeoalignError, match="search window"):
        LocalizerConfig(perturb_xy_m=3.0, search_m=2.0)


@pytest.mark.parametrize("yaw_representation", ["rotated", "polar"])
def test_mixed_precision_forward_matches_float32(yaw_representation: str) -> None:
    """The bfloat16 autocast path CUDA training takes, run on the CPU: the correlation stays in
    float32 (matching.correlate_fft), so μ and σ match the float32 pass and gradients flow."""
    torch.manual_seed(0)
    cfg = localizer_preset("tiny", yaw_representation=yaw_representation)
    model = Localizer(cfg, "dsm")
    online, aerial = _pair(cfg, (0.4, -0.3, math.radians(1.0)))
    on, ae = torch.tensor(online[None]).repeat(2, 1, 1, 1), torch.tensor(aerial[None]).repeat(2, 1, 1, 1)
    ref = model(on, ae)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(on, ae)
    assert out["mu"].dtype == torch.float32 and torch.isfinite(out["mu"]).all()
    assert torch.allclose(out["mu"], ref["mu"], atol=0.05)
    assert torch.allclose(out["sigma"], ref["sigma"], rtol=0.1, atol=0.02)
    (out["mu"].sum() + out["sigma"].sum()).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
