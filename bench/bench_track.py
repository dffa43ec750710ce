"""Tracker speed: the whole loop (online raster from the window's odometry, ground height, aerial
patch, inference, filter) against the per-window localizer (``localize_window``: online raster,
aerial patch, inference) on the same windows of the same run, interleaved window by window so
that both see the same machine load.

    .venv/bin/python bench/bench_track.py STORE --model MODEL [--run run_00] [--labels vehicle-to-map]
        [--windows 120] [--first-spin 0] [--threads 1]

Reading the spins from disk is left out of both (the windows are loaded before the clock runs,
and the per-window localizer's spin cache is filled untimed). Prints the median and P90 step time
and the rate (1 / mean step time) of each, and how many of the tracker's windows needed a wide
search. Timings on the shared 2-core machine vary several-fold with its load: compare the two
columns of one run, not runs.

    .venv/bin/python bench/bench_track.py STORE --model MODEL --batch 1,4,16 [--steps 30] [--device cuda]

The batched path instead: for each B, ``BatchTracker`` steps B tracks (every run cut into
stretches of ``--steps`` windows, B of them, each from its label pose) with one model call per
step; prints windows per second over the steps after the two cold-start windows (wide searches,
single calls), reading the spins left out. Then the largest B's tracks stepped alone, one
``Tracker`` each, and the largest difference between the two (they should agree to float rounding).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from geoalign import api
from geoalign.localize import se2
from geoalign.localize.infer import localize_window
from geoalign.localize.online import OnlineRasterBuilder
from geoalign.localize.raster import AerialMaps
from geoalign.track.batch import BatchTracker
from geoalign.track.calibration import read_error_correlation, read_sigma_scale
from geoalign.track.tracker import Tracker
from geoalign.track.window import TrackWindow, replay_windows

WARMUP = 2  # cold-start windows (wide searches, single calls) left out of the batched rates


def summary(seconds: list[float]) -> str:
    ms = 1000.0 * np.asarray(seconds)
    return f"median {np.median(ms):6.1f} ms, P90 {np.percentile(ms, 90):6.1f} ms, {1000.0 / ms.mean():5.1f} Hz"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store")
    ap.add_argument("--model", required=True)
    ap.add_argument("--run", default="run_00")
    ap.add_argument("--labels", default="vehicle-to-map")
    ap.add_argument("--windows", type=int, default=120)
    ap.add_argument("--first-spin", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", default=None, help="batch sizes, e.g. 1,4,16: time BatchTracker instead")
    ap.add_argument("--steps", type=int, default=30, help="with --batch: windows per track")
    ap.add_argument("--device", default="cpu", help="with --batch: cpu or cuda")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.batch:
        batch_main(args, [int(b) for b in args.batch.split(",")])
        return

    store = api.open_store(args.store)
    model, cfg, modality = api.load_model(args.model)
    labels = api.resolve_labels(store, args.labels, modality)
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    windows = []
    for w in replay_windows(store, args.run, cfg, first_spin=args.first_spin):
        windows.append(w)
        if len(windows) == args.windows:
            break
    t_windows = np.array([w.t for w in windows])
    T, _, inside = labels.run(args.run).at(t_windows)
    if not inside.all():
        raise SystemExit("the windows leave the labels' time span: choose another --first-spin")
    poses = se2.from_se3(T)
    tracker = Tracker(
        model,
        maps,
        store.meta.T_vehicle_lidar,
        prior=poses[0],
        sigma_scale=read_sigma_scale(args.model),
        error_correlation=read_error_correlation(args.model),
    )
    builder = OnlineRasterBuilder(store, labels, cfg)
    rng = np.random.default_rng(0)
    track_s, window_s, wide = [], [], []
    for k, w in enumerate(windows):
        est = tracker.step(w)
        track_s.append(est.seconds)
        wide.append(est.wide)
        # the per-window localizer from a prior 0.3 m / 1 deg off the label pose, its spins cached
        prior = se2.compose(poses[k], rng.uniform(-1, 1, 3) * [0.3, 0.3, np.radians(1.0)])
        builder.build(args.run, w.spin)
        t0 = time.perf_counter()
        localize_window(model, builder=builder, maps=maps, run=args.run, spin=w.spin, prior=prior, z=float(T[k][2, 3]))
        window_s.append(time.perf_counter() - t0)
    print(
        f"{args.store}: {len(windows)} windows of {args.run}, {modality}, grid {cfg.grid_m} m, "
        f"raster {cfg.raster_px} px, {args.threads} torch thread(s)"
    )
    print(f"tracker (whole loop)        {summary(track_s)}   ({sum(wide)} wide searches)")
    print(f"tracker, narrow windows     {summary([s for s, w in zip(track_s, wide) if not w])}")
    print(f"per-window localize_window  {summary(window_s)}")


def stretch_starts(store, cfg, n: int, steps: int) -> list[tuple[str, int]]:
    """(run, first spin) of n stretches of ``steps`` windows, round robin over the runs, each
    run's stretches one after the other from its start."""
    runs = store.run_names
    per_run = [store.spins(r).timestamps.size // (cfg.spins * steps) for r in runs]
    if sum(per_run) < n:
        raise SystemExit(f"the runs hold {sum(per_run)} stretches of {steps} windows, fewer than {n}")
    starts, used = [], dict.fromkeys(runs, 0)
    while len(starts) < n:
        for r, cap in zip(runs, per_run):
            if used[r] < cap and len(starts) < n:
                starts.append((r, used[r] * cfg.spins * steps))
                used[r] += 1
    return starts


def batch_main(args: argparse.Namespace, sizes: list[int]) -> None:
    store = api.open_store(args.store)
    model, cfg, modality = api.load_model(args.model)
    labels = api.resolve_labels(store, args.labels, modality)
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    scale, corr = read_sigma_scale(args.model), read_error_correlation(args.model)
    starts = stretch_starts(store, cfg, max(sizes), args.steps)

    def streams(b: int) -> tuple[list, np.ndarray]:
        gens = [replay_windows(store, r, cfg, first_spin=s) for r, s in starts[:b]]
        first = [next(g) for g in gens]
        priors = []
        for (run, _), w in zip(starts[:b], first):
            T, _, inside = labels.run(run).at(np.array([w.t]))
            if not inside[0]:
                raise SystemExit(f"{run} t {w.t:.1f}: outside the labels' time span")
            priors.append(se2.from_se3(T[0]))
        return [iter([w, *g]) for w, g in zip(first, gens)], np.array(priors)

    def window_rows(its: list) -> list[TrackWindow]:
        return [next(it) for it in its]  # read from disk outside the clock

    print(
        f"{args.store}: {modality}, grid {cfg.grid_m} m, raster {cfg.raster_px} px, {args.threads} torch thread(s), "
        f"device {args.device}, {args.steps} windows per track ({WARMUP} cold-start ones untimed)"
    )
    last = None
    for b in sizes:
        its, priors = streams(b)
        bt = BatchTracker(
            model,
            maps,
            store.meta.T_vehicle_lidar,
            priors=priors,
            sigma_scale=scale,
            device=args.device,
            error_correlation=corr,
        )
        seconds, out = 0.0, []
        for k in range(args.steps):
            rows = window_rows(its)
            t0 = time.perf_counter()
            out.append(bt.step(rows))
            if k >= WARMUP:
                seconds += time.perf_counter() - t0
        n = b * (args.steps - WARMUP)
        print(f"BatchTracker B={b:3d}  {n / seconds:7.1f} windows/s  ({1000 * seconds / n:6.1f} ms a window)")
        last = (b, out)
    b, batched = last
    its, priors = streams(b)
    singles = [
        Tracker(
            model,
            maps,
            store.meta.T_vehicle_lidar,
            prior=p,
            sigma_scale=scale,
            device=args.device,
            error_correlation=corr,
        )
        for p in priors
    ]
    seconds, diff = 0.0, 0.0
    for k in range(args.steps):
        rows = window_rows(its)
        t0 = time.perf_counter()
        ests = [t.step(w) for t, w in zip(singles, rows)]
        if k >= WARMUP:
            seconds += time.perf_counter() - t0
        diff = max(diff, max(float(np.abs(e.pose - f.pose).max()) for e, f in zip(ests, batched[k])))
    n = b * (args.steps - WARMUP)
    print(f"{b} single Trackers    {n / seconds:7.1f} windows/s  ({1000 * seconds / n:6.1f} ms a window)")
    print(f"largest |batched - single| pose difference over the {b} tracks: {diff:.2e} (m / rad)")


if __name__ == "__main__":
    main()
