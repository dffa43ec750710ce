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
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from geoalign import api
from geoalign.localize import se2
from geoalign.localize.infer import localize_window
from geoalign.localize.raster import AerialMaps
from geoalign.localize.samples import OnlineRasterBuilder
from geoalign.track.calibration import read_sigma_scale
from geoalign.track.tracker import Tracker
from geoalign.track.window import replay_windows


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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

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
    tracker = Tracker(model, maps, store.meta.T_vehicle_lidar, prior=poses[0], sigma_scale=read_sigma_scale(args.model))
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


if __name__ == "__main__":
    main()
