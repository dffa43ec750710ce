"""What tree crowns do to vehicle-to-map: a DSM sees a crown from above, so its target puts a wall
(a curtain) from the crown's edge down to the ground, where the car sees the crown's underside
curving in and the trunk. An *oracle* probe (it uses the simulator's object list, which no real
store has): how far that curtain pulls the registrations, and what the stage would give without it.

    .venv/bin/python bench/experiments/v2m_tree_walls.py STORE [STORE ...] [--margin 0.5]
    .venv/bin/python bench/experiments/v2m_tree_walls.py STORE --stretch RUN K0 K1

STORE must hold `graphs/self_consistent/` (default graph config) and simulator truth.

- Default: the stage's computation (default config: coarse start, both passes, the solve) twice,
  with the target as it is and with the target's wall points within ``--margin`` m of a tree's
  crown footprint removed (``--keep-above M``: only those more than M m under the crown's
  widest circle; ``--car-side``: instead, the curtain kept and the car's points under
  each crown's widest circle left out, in this process); the truth report's RMS and error /
  sigma at each kind of node.
- ``--stretch RUN K0 K1``: every registration node of RUN with K0 <= node <= K1 registered from
  its *true* map pose (plane gate open), with the submap as it is and with the submap's points
  inside crown footprints (+ 0.5 m) removed: the body-frame error each time (along, lateral, yaw)
  is the registration's own pull.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import geoalign.align.vehicle_to_map as v2m  # noqa: E402
import geoalign.align.vehicle_to_map_stage as v2m_stage  # noqa: E402
from geoalign.evaluate.truth.vehicle_to_map import v2m_truth_report  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.stage import load_self_consistent  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.io.tables import read_table  # noqa: E402
from geoalign.parallel import ExecutorConfig  # noqa: E402
from geoalign.progress import NullProgress  # noqa: E402
from geoalign.registration import tangent_error  # noqa: E402
from geoalign.registration.dsm_target import dsm_surface_points  # noqa: E402
from geoalign.sim.scene import KINDS  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402
from geoalign.types import TrajectorySet  # noqa: E402

KEYS = ("rms_m", "rms_m_at_degenerate", "rms_m_near_degenerate", "rms_m_elsewhere")
EOS = ("error_over_sigma_at_degenerate", "error_over_sigma_near_degenerate", "error_over_sigma_elsewhere")


class Crowns:
    """The simulator's trees (local frame): each crown is an ellipsoid of radius r and half-height
    0.8 r whose top is the object's height."""

    def __init__(self, store: DatasetStore) -> None:
        obj = read_table(store.root / "truth" / "objects.parquet")
        tree = obj["kind"] == KINDS.index("tree")
        self.kd = cKDTree(np.c_[obj["x"][tree], obj["y"][tree]])
        self.radius = obj["length"][tree] / 2
        self.widest_z = obj["height"][tree] - 0.8 * self.radius  # the height of its widest circle

    def inside(self, xyz: np.ndarray, margin_m: float, below_widest_m: float | None = None) -> np.ndarray:
        """Which points lie within ``margin_m`` of a crown's footprint (and, with
        ``below_widest_m``, lower than that under its widest circle)."""
        d, j = self.kd.query(xyz[:, :2])
        near = d < self.radius[j] + margin_m
        return near if below_widest_m is None else near & (xyz[:, 2] < self.widest_z[j] - below_widest_m)


def in_local(pts: np.ndarray, T: np.ndarray) -> np.ndarray:
    """A submap's points (vehicle frame of the pose ``T``) in the local map frame."""
    return pts[:, :3] @ T[:3, :3].T + T[:3, 3]


def without_car_points_under_crowns(store: DatasetStore):
    """``node_submap`` without the car's points inside a crown's footprint (+0.25 m) lower than
    0.25 m under its widest circle (the underside and the trunk): the curtain stays in the target."""
    crowns, real = Crowns(store), v2m.node_submap

    def submap(store_, run_, t, T, k, cfg_, max_range_m=None):
        pts = real(store_, run_, t, T, k, cfg_, max_range_m)
        return pts[~crowns.inside(in_local(pts, T[k]), 0.25, below_widest_m=0.25)]

    return submap


def without_crown_walls(store: DatasetStore, margin_m: float, keep_above_m: float | None = None):
    """``dsm_target`` with the wall points within ``margin_m`` of a crown's footprint left out;
    with ``keep_above_m``, only those lower than that under the crown's widest circle (the
    curtain's top kept: the crown's side)."""
    crowns, real = Crowns(store), v2m.dsm_target

    def target(store_, poses, cfg):
        points, dsm = real(store_, poses, cfg)
        xy = np.vstack([T[:, :2, 3] for T in poses])
        lo, hi = xy.min(0) - cfg.target_margin_m, xy.max(0) + cfg.target_margin_m
        n_surface = len(dsm_surface_points(dsm.raster, store_.origin, (lo[0], lo[1], hi[0], hi[1]), with_walls=False))
        drop = np.r_[np.zeros(n_surface, bool), crowns.inside(points[n_surface:], margin_m, keep_above_m)]
        print(f"  crown walls left out: {drop.sum()} of {len(points) - n_surface} wall points", flush=True)
        return points[~drop], dsm

    return target


def stage_row(store: DatasetStore, in_process: bool = False) -> dict[str, float]:
    where = ExecutorConfig(workers=1) if in_process else ExecutorConfig()  # a patched submap: in this process
    res = v2m_stage.align_vehicle_to_map(store, GraphConfig(), v2m.VehicleToMapConfig(), NullProgress(), executor=where)
    rep = v2m_truth_report(store, res.sc.runs, res.sc.T, res.poses, res.first_pass, res.cfg.tau_s, res.sigmas)
    return {k: rep.get(f"map_consistent_{k}", float("nan")) for k in KEYS + EOS}


def compare_stage(roots: list[Path], margin_m: float, car_side: bool, keep_above_m: float | None) -> None:
    print("| store | variant | RMS | at degenerate | near | elsewhere | error/sigma degenerate / near / elsewhere |")
    print("|---|---|---|---|---|---|---|")
    for root in roots:
        store = DatasetStore.open(root)
        cut = f"no walls within {margin_m} m of crowns" + (
            f" lower than {keep_above_m} m under their widest circle" if keep_above_m is not None else ""
        )
        variants = ["as it is", "no car points under crowns" if car_side else cut]
        for name in variants:
            real_submap = v2m_stage.node_submap
            if name.startswith("no walls"):
                v2m_stage.dsm_target = without_crown_walls(store, margin_m, keep_above_m)  # the stage's reference
            elif name.startswith("no car"):
                v2m_stage.node_submap = v2m.node_submap = without_car_points_under_crowns(store)
            try:
                row = stage_row(store, in_process=name.startswith("no car"))
            finally:
                v2m_stage.dsm_target = v2m.dsm_target
                v2m_stage.node_submap = v2m.node_submap = real_submap
            eos = " / ".join(f"{row[k]:.2f}" for k in EOS)
            print(f"| {root.name} | {name} | " + " | ".join(f"{row[k]:.4f}" for k in KEYS) + f" | {eos} |", flush=True)


def stretch(root: Path, run: str, k0: int, k1: int) -> None:
    store = DatasetStore.open(root)
    base = v2m.VehicleToMapConfig()
    cfg = dataclasses.replace(base, registration=dataclasses.replace(base.registration, max_plane_rmse_m=9.0))
    sc = load_self_consistent(store, GraphConfig())
    truth = SimTruth.of(store)
    on_truth = TrajectorySet(tuple(dataclasses.replace(tr, T=truth.map_poses_at(tr.run, tr.t)) for tr in sc.poses))
    sc = dataclasses.replace(sc, poses=on_truth)
    r = [x.run for x in sc.runs].index(run)
    crowns, real = Crowns(store), v2m.node_submap

    def no_crown_points(store_, run_, t, T, k, cfg_, max_range_m=None):
        pts = real(store_, run_, t, T, k, cfg_, max_range_m)
        return pts[~crowns.inside(in_local(pts, T[k]), 0.5)]

    columns = {}
    for name, submap in (("as it is", real), ("no crown points", no_crown_points)):
        v2m.node_submap = submap  # register_all runs in this process (no executor): the patch holds
        try:
            results = v2m.register_all(store, sc, cfg, target=v2m.dsm_target(store, sc.T, cfg))
        finally:
            v2m.node_submap = real
        columns[name] = {u.node: u for u in results if u.run == r and k0 <= u.node <= k1}
    print("| node | as it is: along / lateral m, yaw ° (weak) | no crown points |")
    print("|---|---|---|")
    for k in sorted(columns["as it is"]):
        cells = []
        for name in columns:
            u = columns[name][k]
            e = tangent_error(u.T_map_vehicle, sc.T[r][k])
            cells.append(f"{e[3]:+.3f} / {e[4]:+.3f}, {np.degrees(e[2]):+.2f} ({u.weak_axes or '-'})")
        print(f"| {k} | " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", type=Path, nargs="+")
    ap.add_argument("--margin", type=float, default=0.5, help="m beyond a crown's footprint (default 0.5)")
    ap.add_argument(
        "--keep-above", type=float, default=None, help="keep crown walls down to this under the widest circle"
    )
    ap.add_argument("--car-side", action="store_true", help="instead: the car's points under crowns left out")
    ap.add_argument("--stretch", nargs=3, metavar=("RUN", "K0", "K1"), help="truth-pose registrations of one stretch")
    args = ap.parse_args()
    if args.stretch:
        stretch(args.stores[0], args.stretch[0], int(args.stretch[1]), int(args.stretch[2]))
    else:
        compare_stage(args.stores, args.margin, args.car_side, args.keep_above)


if __name__ == "__main__":
    main()
