"""The odometry's scale in the map-consistent graph, and what the solve can do with perfect
registrations (docs/notes/vehicle-to-map.md, *The odometry's scale*).

    .venv/bin/python bench/experiments/v2m_scale.py STORE [STORE ...]

Each STORE must hold `graphs/self_consistent/` and simulator truth. The stage's registrations
(coarse start, range ladder, degenerate reruns) run once per store and are cached in
STORE/.v2m_scale_cache.pkl; every row re-solves only the graph, with the same registrations:

- scale: `raw` (the rebuilt nodes' odometry as it is), `solved` (fitted to the self-consistent
  poses), `registrations` (the stage's default: measured by the free-scale field solve), `truth`
  (fitted to the true world poses: what a perfect scale would give);
- floors: every accepted registration replaced by the truth (covariance x 0.01) at its feature
  centre, and at the car (c = 0): what is left is the solve's transfer of the field from where
  it is measured to the car.

Prints per store the map-consistent RMS against the map-frame truth, at degenerate nodes, and the
error/sigma RMS at degenerate nodes / their neighbours / elsewhere (1 is honest).
"""

from __future__ import annotations

import dataclasses
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import geoalign.align.vehicle_to_map as v2m
from geoalign.align.vehicle_to_map_stage import VehicleToMapResult, align_vehicle_to_map
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report
from geoalign.geometry import wrap_angle, yaw_of
from geoalign.graph.config import GraphConfig
from geoalign.graph.nodes import fitted_scale, rescaled
from geoalign.io.store import DatasetStore
from geoalign.parallel import ExecutorConfig
from geoalign.progress import NullProgress
from geoalign.sim.truth import SimTruth

GRAPH = GraphConfig()


def registrations(store: DatasetStore) -> VehicleToMapResult:
    cache = store.root / ".v2m_scale_cache.pkl"
    if cache.is_file():
        return pickle.loads(cache.read_bytes())
    res = align_vehicle_to_map(
        store, GRAPH, v2m.VehicleToMapConfig(), NullProgress(), executor=ExecutorConfig(kind="local")
    )
    cache.write_bytes(pickle.dumps(res))
    return res


def row(store: DatasetStore, res: VehicleToMapResult, results, cfg, runs_of=None) -> str:
    """One solve; ``runs_of(sc)`` replaces the stage's odometry scale (None: the stage's own)."""
    sc = res.coarse.sc if res.coarse is not None else res.sc
    default = v2m.registration_fitted_runs
    if runs_of is not None:
        v2m.registration_fitted_runs = lambda sc_, *_rest: runs_of(sc_)
    try:
        poses, sig, _ = v2m.map_consistent_graph(sc, results, GRAPH, cfg)
    finally:
        v2m.registration_fitted_runs = default
    rep = v2m_truth_report(store, sc.runs, sc.T, poses, results, cfg.tau_s, sig)
    g = lambda k: rep.get(k, float("nan"))  # noqa: E731
    return (
        f"{g('map_consistent_rms_m'):.3f} m (degenerate {g('map_consistent_rms_m_at_degenerate'):.3f}) e/s "
        f"{g('map_consistent_error_over_sigma_at_degenerate'):.2f} / "
        f"{g('map_consistent_error_over_sigma_near_degenerate'):.2f} / "
        f"{g('map_consistent_error_over_sigma_elsewhere'):.2f}"
    )


def perfect(truth: SimTruth, sc, results, at_car: bool) -> list:
    """The accepted registrations replaced by the truth (x 0.01 covariance)."""
    names = [r.run for r in sc.runs]
    out = []
    for u in results:
        if not u.accepted:
            out.append(u)
            continue
        t = sc.runs[u.run].t[u.node]
        T_true = truth.map_poses_at(names[u.run], np.array([t]))[0]
        if at_car:
            out.append(
                dataclasses.replace(u, T_map_vehicle=T_true, feature_centre=np.zeros(3), covariance=u.covariance * 1e-2)
            )
            continue
        T = u.T_map_vehicle.copy()
        dyaw = wrap_angle(yaw_of(T_true[None])[0] - yaw_of(T[None])[0])
        c, s = np.cos(dyaw), np.sin(dyaw)
        T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ T[:3, :3]
        T[:2, 3] -= truth.point_error(names[u.run], t, T, u.feature_centre)
        out.append(dataclasses.replace(u, T_map_vehicle=T, covariance=u.covariance * 1e-2))
    return out


def main(paths: list[str]) -> None:
    for path in paths:
        store = DatasetStore.open(path)
        truth, res = SimTruth.of(store), registrations(store)
        sc, cfg = res.coarse.sc if res.coarse is not None else res.sc, res.cfg

        def true_scale(s, truth=truth):
            return [rescaled(r, fitted_scale(r.T_odom, truth.world_poses_at(r.run, r.t))) for r in s.runs]

        print(path)
        print("  scale raw           ", row(store, res, res.results, cfg, lambda s: s.runs), flush=True)
        print("  scale solved        ", row(store, res, res.results, cfg, v2m.solved_scale_runs), flush=True)
        print("  scale registrations ", row(store, res, res.results, cfg), flush=True)
        print("  scale truth         ", row(store, res, res.results, cfg, true_scale), flush=True)
        for at_car in (False, True):
            label = "car" if at_car else "centre"
            print(
                f"  truth regs at {label:7s}", row(store, res, perfect(truth, sc, res.results, at_car), cfg), flush=True
            )


if __name__ == "__main__":
    main(sys.argv[1:])
