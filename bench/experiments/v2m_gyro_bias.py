"""The odometry's gyro bias in vehicle-to-map's map-consistent graph (docs/notes/vehicle-to-map.md,
*The gyro's bias*).

    .venv/bin/python bench/experiments/v2m_gyro_bias.py STORE [STORE ...]

STORE must hold `graphs/self_consistent/` and simulator truth; the stage's first-pass registrations
(no coarse start) are run once and cached by v2m_field.py (STORE/.v2m_ladder_nodes.pkl). Per store:

1. per run, the yaw error (map frame) of the accepted registrations and of the map-consistent
   graph at the same nodes with the bias left in, and each one's correlation with the
   self-consistent heading error;
2. per run, the yaw-rate bias the scale pass fits (``registration_fitted_runs``) against the
   truth's (the same slope fitted to the odometry against the true world poses);
3. the map-consistent RMS (overall, at degenerate nodes) and heading with the bias left in
   (``scale_pass_yaw_deg_per_s: null``) and fitted (the default), each before and after the
   degenerate nodes are registered again (step 5).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_field import stage_inputs  # noqa: E402

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.geometry import wrap_angle, yaw_of  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.nodes import fitted_yaw_rate_bias  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402


def yaw_error_deg(T: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    return np.rad2deg(wrap_angle(yaw_of(T) - yaw_of(T_true)))


def main(root: Path) -> None:
    graph_cfg = GraphConfig()
    x = stage_inputs(root, graph_cfg)
    truth = SimTruth.of(x.store)
    kept = dataclasses.replace(v2m.VehicleToMapConfig(), scale_pass_yaw_deg_per_s=None)
    fitted_cfg = v2m.VehicleToMapConfig()
    poses, _, _ = v2m.map_consistent_graph(x.sc, x.results, graph_cfg, kept, with_sigmas=False)
    print(root.name)
    for r, run in enumerate(x.sc.runs):
        T_map = truth.map_poses_at(run.run, run.t)
        us = [u for u in x.results if u.run == r and u.accepted]
        k = np.array([u.node for u in us])
        e_sc = yaw_error_deg(x.sc.T[r], T_map)
        e_reg = yaw_error_deg(np.array([u.T_map_vehicle for u in us]), T_map[k])
        e_mc = yaw_error_deg(poses[r][k], T_map[k])
        print(
            f"  1. {run.run}: yaw error RMS, registrations {np.sqrt(np.mean(e_reg**2)):.3f} deg "
            f"(corr. with self-consistent {np.corrcoef(e_reg, e_sc[k])[0, 1]:+.2f}), graph with the bias left in "
            f"{np.sqrt(np.mean(e_mc**2)):.3f} deg ({np.corrcoef(e_mc, e_sc[k])[0, 1]:+.2f})"
        )
    use = [u for u in x.results if u.accepted]
    for before, after in zip(
        v2m.solved_scale_runs(x.sc), v2m.registration_fitted_runs(x.sc, use, graph_cfg, fitted_cfg)
    ):
        true = fitted_yaw_rate_bias(before.t, before.T_odom, truth.world_poses_at(before.run, before.t))
        print(
            f"  2. {before.run}: fitted bias {np.rad2deg(after.yaw_rate_bias_rps):+.4f} deg/s, true {np.rad2deg(true):+.4f}"
        )
    keys = ("map_consistent_rms_m", "map_consistent_rms_m_at_degenerate", "map_consistent_rms_deg")
    for name, cfg in (("bias left in", kept), ("bias fitted ", fitted_cfg)):
        first, _, _ = v2m.map_consistent_graph(x.sc, x.results, graph_cfg, cfg, with_sigmas=False)
        again, _ = v2m.reregister_degenerate(x.store, x.sc, x.results, first, cfg)
        final, _, _ = v2m.map_consistent_graph(x.sc, again, graph_cfg, cfg, with_sigmas=False)
        a, b = (v2m_truth_report(x.store, x.sc.runs, x.sc.T, p, x.results, cfg.tau_s) for p in (first, final))
        print(
            f"  3. {name}: first pass {a[keys[0]]:.4f} m (degenerate {a[keys[1]]:.4f}) {a[keys[2]]:.4f} deg -> "
            f"step 5 {b[keys[0]]:.4f} m (degenerate {b[keys[1]]:.4f}) {b[keys[2]]:.4f} deg",
            flush=True,
        )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for arg in sys.argv[1:]:
        main(Path(arg))
