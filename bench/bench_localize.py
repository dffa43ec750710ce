"""Localizer speed: latency per frame at the demo grid, FFT vs direct correlation, the FFT
correlation's hand-written backward vs autograd, rotated
templates vs the polar yaw representation (ratios).

    .venv/bin/python bench/bench_localize.py [--threads 1] [--store PATH]

Prints medians over repeated runs. Speeds are quoted as ratios within this run, as
the shared 2-core machine's absolute timings vary several-fold with its load. With ``--store``
it also times building one online raster (5 spins) and one aerial patch from a real store.
Runs in well under 90 s on CPU; repeats the timings on CUDA when torch sees a GPU.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from geoalign.localize.baseline import NCCBaseline
from geoalign.localize.config import localizer_preset
from geoalign.localize.infer import localize
from geoalign.localize.matching import correlate_fft, cost_volume, good_fft_size
from geoalign.localize.model import Localizer


def median_time(fn, repeats: int, sync: bool = False) -> float:
    """Median seconds of ``fn()`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        if sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def frame_inputs(cfg, channels: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    online = rng.random((4, cfg.raster_px, cfg.raster_px), dtype=np.float32)
    online[3] = online[3] > 0.6
    return online, rng.random((channels, cfg.patch_px, cfg.patch_px), dtype=np.float32)


def bench_latency(cfg, device: str, repeats: int) -> None:
    """Per-frame latency of localize() for the learned model (both correlations) and the NCC baseline."""
    online, aerial = frame_inputs(cfg, 4)
    for corr in ("fft", "conv", "auto"):
        c = localizer_preset("demo", correlation=corr)
        model = Localizer(c, "rgb+dsm").to(device).eval()
        dt = median_time(lambda m=model: localize(m, online, aerial), repeats, device == "cuda")
        print(f"  {device} learned rgb+dsm, {corr:4s}: {1000 * dt:7.1f} ms/frame = {1 / dt:6.1f} Hz")
    base = NCCBaseline(cfg, "dsm").to(device)
    dt = median_time(lambda: localize(base, online, aerial[:1]), repeats, device == "cuda")
    print(f"  {device} NCC baseline     : {1000 * dt:7.1f} ms/frame = {1 / dt:6.1f} Hz")


def bench_correlation(cfg, device: str, repeats: int) -> None:
    """FFT vs batched conv2d for the cost volume: inference (batch 1) and training (batch 8, fwd+bwd)."""
    n, p, d = cfg.raster_px, cfg.patch_px, cfg.embed_dim
    yaws = torch.tensor(cfg.yaws_rad(), dtype=torch.float32, device=device)
    for batch, grad in ((1, False), (16, False), (cfg.batch, True)):
        on = torch.randn(batch, d, n, n, device=device, requires_grad=grad)
        ae = torch.randn(batch, d, p, p, device=device, requires_grad=grad)

        def run(method: str, on=on, ae=ae, grad=grad) -> None:
            with torch.set_grad_enabled(grad):
                vol = cost_volume(ae, on, yaws, method)
                if grad:
                    vol.sum().backward()

        t_fft = median_time(lambda: run("fft"), repeats, device == "cuda")
        t_conv = median_time(lambda: run("conv"), repeats, device == "cuda")
        what = "train fwd+bwd" if grad else "inference fwd"
        print(
            f"  {device} {what:13s} batch {batch}: fft {1000 * t_fft:7.1f} ms, conv {1000 * t_conv:7.1f} ms, "
            f"conv/fft = {t_conv / t_fft:4.2f}"
        )


def autograd_fft_correlation(aerial: torch.Tensor, templates: torch.Tensor) -> torch.Tensor:
    """The peer of matching.correlate_fft: the same FFT correlation, differentiated by autograd
    through rfft2(s=...) instead of the hand-written backward."""
    p, n = aerial.shape[-1], templates.shape[-1]
    size = good_fft_size(p)
    fa = torch.fft.rfft2(aerial, s=(size, size))
    ft = torch.fft.rfft2(templates, s=(size, size))
    corr = torch.fft.irfft2((fa.unsqueeze(1) * ft.conj()).sum(dim=2), s=(size, size))
    return corr[..., : p - n + 1, : p - n + 1]


def bench_fft_backward(cfg, device: str, repeats: int) -> None:
    """The training step's correlation (batch, K rotated templates, fwd+bwd): the hand-written
    backward of correlate_fft against autograd through rfft2, same inputs, same run."""
    k, n, p, d = cfg.yaw_candidates, cfg.raster_px, cfg.patch_px, cfg.embed_dim
    ae = torch.randn(cfg.batch, d, p, p, device=device, requires_grad=True)
    tpl = torch.randn(cfg.batch, k, d, n, n, device=device, requires_grad=True)
    times = {}
    for name, corr in (("hand-written", correlate_fft), ("autograd", autograd_fft_correlation)):

        def run(corr=corr) -> None:
            corr(ae, tpl).sum().backward()

        times[name] = median_time(run, repeats, device == "cuda")
    hand, auto = times["hand-written"], times["autograd"]
    print(
        f"  {device} FFT correlation fwd+bwd batch {cfg.batch}: hand-written backward {1000 * hand:7.1f} ms, "
        f"autograd {1000 * auto:7.1f} ms, autograd/hand = {auto / hand:4.2f}"
    )


def bench_yaw_representation(device: str, repeats: int) -> None:
    """Rotated templates vs the polar representation: a training step (batch 8, fwd+bwd, the
    whole model) and one frame of inference, same model widths, same run."""
    online, aerial = frame_inputs(localizer_preset("demo"), 1)
    times = {}
    for rep in ("rotated", "polar"):
        c = localizer_preset("demo", yaw_representation=rep)
        model = Localizer(c, "dsm").to(device)
        on = torch.tensor(np.repeat(online[None], c.batch, 0), device=device)
        ae = torch.tensor(np.repeat(aerial[None], c.batch, 0), device=device)

        def step(model=model, on=on, ae=ae) -> None:
            model.zero_grad()
            out = model(on, ae)
            (out["mu"].abs().sum() + out["sigma"].sum()).backward()

        t_step = median_time(step, repeats, device == "cuda")
        t_frame = median_time(lambda m=model.eval(): localize(m, online, aerial), repeats, device == "cuda")
        model.train()
        times[rep] = (t_step, t_frame)
        print(
            f"  {device} yaw {rep:7s}: train step (batch {c.batch}) {1000 * t_step:7.1f} ms, "
            f"inference {1000 * t_frame:6.1f} ms/frame"
        )
    (rs, rf), (ps, pf) = times["rotated"], times["polar"]
    print(f"  {device} rotated / polar: train step {rs / ps:4.2f}x, inference {rf / pf:4.2f}x")


def bench_samples(path: str, cfg) -> None:
    """Online raster (5 spins) and aerial patch from a store, per sample."""
    from geoalign.evaluate.truth.labels import truth_labels
    from geoalign.io.store import DatasetStore
    from geoalign.localize import se2
    from geoalign.localize.online import OnlineRasterBuilder
    from geoalign.localize.raster import AerialMaps, aerial_patch
    from geoalign.localize.samples import select_samples

    store = DatasetStore.open(path)
    labels = truth_labels(store, "rgb+dsm")
    index = select_samples(store, labels, cfg, "all")
    builder = OnlineRasterBuilder(store, labels, cfg)
    picks = np.linspace(0, len(index) - 1, 20).astype(int)
    t = time.perf_counter()
    for i in picks:
        builder.build(str(index.run[i]), int(index.spin[i]))
    t_online = (time.perf_counter() - t) / len(picks)
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    pose = se2.from_se3(index.pose[picks[0]])
    t_patch = median_time(lambda: aerial_patch(maps, pose, 0.0, "rgb+dsm", cfg), 20)
    print(f"  online raster {1000 * t_online:.1f} ms/sample, aerial patch (rgb+dsm) {1000 * t_patch:.1f} ms/sample")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the localizer's default is 1)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--store", default=None, help="a dataset store, to time sample building too")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = localizer_preset("demo")
    print(
        f"demo grid {cfg.grid_m} m, raster {cfg.raster_px}^2, patch {cfg.patch_px}^2, "
        f"{cfg.yaw_candidates} yaws, D={cfg.embed_dim}, widths {cfg.widths}, torch threads {args.threads}"
    )
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        bench_latency(cfg, dev, args.repeats)
        bench_correlation(cfg, dev, args.repeats)
        bench_fft_backward(cfg, dev, args.repeats)
        bench_yaw_representation(dev, args.repeats)
    if args.store:
        bench_samples(args.store, cfg)


if __name__ == "__main__":
    main()
