"""Kidnaps of the tiny model's track (docs/notes/tracking.md, *Kidnapping the tiny model's
tracker*): the scenario of ``tests/test_track.py::test_a_kidnapped_tracker_is_lost_and_reacquires``
with several offsets, printing when each track was lost and re-acquired.

    .venv/bin/python bench/experiments/kidnap_tracker.py OUT

Simulates ``tiny`` into OUT/world and trains the test's model into OUT/model (600 steps on the
truth labels) unless they are there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

KIDNAP_AT = 40
OFFSETS = ((0.0, 5.0), (0.0, -5.0), (0.0, 3.0), (3.0, 0.0), (-3.0, 0.0), (0.0, 0.0))  # vehicle frame, m


def main() -> None:
    from geoalign.config import load_sim_preset
    from geoalign.evaluate.metrics import vehicle_frame_errors
    from geoalign.evaluate.truth.labels import truth_labels, truth_se2
    from geoalign.io.store import DatasetStore
    from geoalign.localize import se2
    from geoalign.localize.config import localizer_preset
    from geoalign.localize.infer import load_localizer
    from geoalign.localize.raster import AerialMaps
    from geoalign.localize.train import train
    from geoalign.sim.world import simulate
    from geoalign.track import Tracker, TrackerConfig, replay_windows
    from geoalign.track.calibration import calibrate_sigma
    from geoalign.track.tracker import sigma_floor

    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    out = ap.parse_args().out
    torch.set_num_threads(1)
    if not (out / "world").exists():
        simulate(load_sim_preset("tiny"), out / "world")
    store = DatasetStore.open(out / "world")
    labels = truth_labels(store, "dsm")
    if not (out / "model" / "model.pt").exists():
        train(
            store,
            labels,
            "dsm",
            localizer_preset("tiny", steps=600, val_every=600, checkpoint_every=600),
            out / "model",
        )
    model = load_localizer(out / "model")
    windows = list(replay_windows(store, "run_01", model.cfg, last_spin=400))
    T, _, _ = labels.run("run_01").at(np.array([windows[0].t]))
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    scale = calibrate_sigma(store, model, labels, floor=sigma_floor(model.cfg, TrackerConfig())).sigma_scale
    for dx, dy in OFFSETS:
        tracker = Tracker(model, maps, store.meta.T_vehicle_lidar, prior=se2.from_se3(T[0]), sigma_scale=scale)
        est = []
        for i, w in enumerate(windows):
            if i == KIDNAP_AT:
                tracker.filter.ekf.pose = se2.compose(tracker.filter.ekf.pose, np.array([dx, dy, 0.0]))
            est.append(tracker.step(w))
        truth = truth_se2(store, labels, "dsm", np.full(len(est), "run_01"), np.array([e.t for e in est]))
        err = np.hypot(*vehicle_frame_errors(truth, np.array([e.pose for e in est]))[:, :2].T)
        after = range(KIDNAP_AT, len(est))
        lost = next((i for i in after if est[i].mode == "lost"), None)
        back = next((i for i in after if est[i].reacquired), None)
        print(
            f"moved ({dx:+.0f}, {dy:+.0f}) m: d2 at {KIDNAP_AT}-{KIDNAP_AT + 1} "
            f"{est[KIDNAP_AT].mahalanobis2:.1f}, {est[KIDNAP_AT + 1].mahalanobis2:.1f}; lost at {lost}, "
            f"re-acquired at {back} ({err[back] if back is not None else float('nan'):.2f} m); "
            f"verifications {sum(e.verified for e in est)}; max error 20 windows on "
            f"{err[KIDNAP_AT + 20 :].max():.2f} m",
            flush=True,
        )


if __name__ == "__main__":
    main()
