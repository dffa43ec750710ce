"""The map-consistent graph against the simulator's truth: error in the map frame (everywhere, at
degenerate places, near them, elsewhere), how honest the marginal sigmas are, and the error figure."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from geoalign.align.node_result import NodeResult
from geoalign.align.vehicle_to_map import degenerate_nodes
from geoalign.align.vehicle_to_map_stage import VehicleToMapResult
from geoalign.displacement import DisplacementField
from geoalign.evaluate.metrics import vehicle_frame_errors
from geoalign.evaluate.trajectory_metrics import absolute_errors, rms
from geoalign.figures import pyplot, save_png
from geoalign.geometry import arc_length
from geoalign.graph.nodes import RunNodes
from geoalign.io.stage import Judge
from geoalign.io.store import DatasetStore
from geoalign.sim.truth import SimTruth

NEIGHBOURS_M = 100.0  # "their neighbours": well-constrained nodes this far along the drive from a degenerate one


def v2m_truth_report(
    store: DatasetStore,
    runs: list[RunNodes],
    T_sc: list[np.ndarray],
    poses: list[np.ndarray],
    results: list[NodeResult],
    tau_s: float,
    sigmas: list[np.ndarray] | None = None,
) -> dict[str, float]:
    """Errors against the truth in the map frame; with ``sigmas`` also how honest they are: the RMS
    of horizontal error / marginal sigma (body-frame x and y; 1 for honest sigmas). ``results``
    name the degenerate places (a registration speaks for its submap window of ``tau_s``)."""
    truth = SimTruth.of(store)
    T_map = [truth.map_poses_at(r.run, r.t) for r in runs]
    mc = [absolute_errors(P, Tm) for P, Tm in zip(poses, T_map)]
    sc = [absolute_errors(P, Tm) for P, Tm in zip(T_sc, T_map)]
    degenerate = degenerate_nodes(runs, results, tau_s)
    err = np.concatenate([e for e, _ in mc])
    deg = np.concatenate(degenerate)
    near = np.concatenate([near_flagged(T[:, :3, 3], d, NEIGHBOURS_M) for T, d in zip(T_sc, degenerate)])
    return {
        "map_consistent_rms_m": rms(err),
        "map_consistent_rms_deg": rms(np.concatenate([y for _, y in mc])),
        "self_consistent_rms_m": rms(np.concatenate([e for e, _ in sc])),
        "self_consistent_rms_deg": rms(np.concatenate([y for _, y in sc])),
        "map_consistent_rms_m_at_degenerate": rms(err[deg]),
        "map_consistent_rms_m_elsewhere": rms(err[~deg]),
        "map_consistent_rms_m_near_degenerate": rms(err[near]),
        # how many nodes each kind holds, so that error/sigma can be pooled over seeds by node
        **{f"nodes_{KIND_SUFFIX[k]}": int(m.sum()) for k, m in node_kinds(deg, near).items()},
        **sigma_honesty(T_map, poses, sigmas, deg, near),
    }


KIND_SUFFIX = {"degenerate": "at_degenerate", "near": "near_degenerate", "elsewhere": "elsewhere"}


def node_kinds(deg: np.ndarray, near: np.ndarray) -> dict[str, np.ndarray]:
    """The three kinds of node error/sigma is judged at: degenerate, their neighbours (``near``)
    and elsewhere (neither)."""
    return {"degenerate": deg, "near": near, "elsewhere": ~deg & ~near}


def sigma_honesty(
    T_map: list[np.ndarray],
    poses: list[np.ndarray],
    sigmas: list[np.ndarray] | None,
    deg: np.ndarray,
    near: np.ndarray,
) -> dict[str, float]:
    """RMS of error / marginal sigma (body x and y) everywhere and per kind of node: at degenerate
    places, near them (``near``), elsewhere (1 for honest sigmas)."""
    if sigmas is None:
        return {}
    e = np.concatenate([vehicle_frame_errors(Tm, P)[:, :2] for Tm, P in zip(T_map, poses)])  # along, lateral
    ratio = e / np.concatenate([s[:, 3:5] for s in sigmas])
    return {
        "map_consistent_error_over_sigma": rms(ratio),
        **{
            f"map_consistent_error_over_sigma_{KIND_SUFFIX[k]}": rms(ratio[m]) for k, m in node_kinds(deg, near).items()
        },
    }


def near_flagged(xyz: np.ndarray, flagged: np.ndarray, within_m: float) -> np.ndarray:
    """Unflagged nodes within ``within_m`` of driving distance of a flagged node of the same run."""
    s = arc_length(xyz)
    if not flagged.any():
        return np.zeros(len(s), dtype=bool)
    fs = s[flagged]
    i = np.clip(np.searchsorted(fs, s), 1, len(fs) - 1) if len(fs) > 1 else np.zeros(len(s), dtype=int)
    gap = np.minimum(np.abs(s - fs[i]), np.abs(s - fs[np.maximum(i - 1, 0)]))
    return ~flagged & (gap <= within_m)


def judge_vehicle_to_map(store: DatasetStore) -> Judge:
    def judge(result: VehicleToMapResult, folder: Path) -> dict[str, Any]:
        draw_error_vs_truth(store, result, folder / "error_vs_truth.png")
        report = v2m_truth_report(
            store, result.sc.runs, result.sc.T, result.poses, result.first_pass, result.cfg.tau_s, result.sigmas
        )
        if result.orthophoto is not None:
            report.update(orthophoto_truth_report(store, result.sc.runs, result.orthophoto.field))
        return report

    return judge


def orthophoto_truth_report(
    store: DatasetStore, runs: list[RunNodes], field: DisplacementField | None
) -> dict[str, float]:
    """How far the orthophoto is off the DSM at the graph nodes, as delivered and once warped by
    ``field`` (the true pose as the orthophoto shows it against the true pose as the DSM shows it)."""
    truth = SimTruth.of(store)
    delivered, aligned = [], []
    for run in runs:
        world = truth.world_poses_at(run.run, run.t)
        in_dsm, in_rgb = truth.field_dsm.transform_poses(world), truth.field_rgb.transform_poses(world)
        delivered.append(absolute_errors(in_dsm, in_rgb)[0])
        if field is not None:
            aligned.append(absolute_errors(in_dsm, field.transform_poses(in_rgb))[0])
    out = {"orthophoto_unaligned_rms_m": rms(np.concatenate(delivered))}
    if field is not None:
        out["orthophoto_residual_rms_m"] = rms(np.concatenate(aligned))
    return out


def draw_error_vs_truth(store: DatasetStore, result: VehicleToMapResult, out: Path) -> None:
    """Horizontal error of the self- and map-consistent poses against the map-frame truth."""
    plt = pyplot()
    truth = SimTruth.of(store)
    fig, ax = plt.subplots(1, 1, figsize=(10, 6))
    for r, run in enumerate(result.sc.runs):
        T_map = truth.map_poses_at(run.run, run.t)
        ts = run.t - run.t[0]
        ax.plot(
            ts,
            np.linalg.norm(result.sc.T[r][:, :2, 3] - T_map[:, :2, 3], axis=1),
            color=f"C{r}",
            lw=0.8,
            ls=":",
            label=f"{run.run} self-consistent",
        )
        ax.plot(
            ts,
            np.linalg.norm(result.poses[r][:, :2, 3] - T_map[:, :2, 3], axis=1),
            color=f"C{r}",
            lw=1.2,
            label=f"{run.run} map-consistent",
        )
        deg = [u.node for u in result.first_pass if u.run == r and u.degenerate]
        ax.plot(ts[deg], np.full(len(deg), 0.006), "|", color="k", ms=8)
    ax.set_title("horizontal error against the map-frame truth (| : degenerate registration)")
    ax.set_xlabel("time since run start (s)")
    ax.set_ylabel("m")
    ax.set_yscale("log")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_png(fig, out)
