"""The self-consistent graph against the simulator's truth: consistency between passes, absolute
error in the world and the map frame, the truth figure, and the truth trajectories in TUM form
beside the estimates (so ``evo`` can compare them)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from geoalign.evaluate.trajectory_metrics import absolute_errors, consistency, pass_pairs, rms
from geoalign.figures import pyplot, save_png
from geoalign.graph.build import GraphResult
from geoalign.graph.export import tum_text
from geoalign.io.atomic import atomic_write_text
from geoalign.io.stage import Judge
from geoalign.io.store import DatasetStore
from geoalign.sim.truth import SimTruth


def graph_truth_report(store: DatasetStore, t: list[np.ndarray], T: list[np.ndarray]) -> dict[str, float]:
    """Consistency between passes and absolute error, against world and map-frame truth.

    ``abs_error_rms_m`` is the horizontal position error pooled over every node of every run (one
    RMS, not a mean of per-run RMS), against the true world poses; ``abs_error_map_rms_m`` the same
    against the true poses as the (misregistered) DSM shows them."""
    truth = SimTruth.of(store)
    T_world = [truth.world_poses_at(r, ti) for r, ti in zip(store.run_names, t)]
    T_map = [truth.map_poses_at(r, ti) for r, ti in zip(store.run_names, t)]
    pairs = pass_pairs(t, T_world)
    c_m, c_deg = consistency(T, T_world, pairs)
    err_w = np.concatenate([absolute_errors(Te, Tw)[0] for Te, Tw in zip(T, T_world)])
    err_m, yaw_m = (np.concatenate(x) for x in zip(*[absolute_errors(Te, Tm) for Te, Tm in zip(T, T_map)]))
    return {
        "consistency_rms_m": c_m,
        "consistency_rms_deg": c_deg,
        "consistency_pairs": len(pairs),
        "abs_error_rms_m": rms(err_w),
        "abs_error_map_rms_m": rms(err_m),
        "abs_yaw_error_map_rms_deg": rms(yaw_m),
    }


def write_truth_trajectories(store: DatasetStore, folder: Path, t: list[np.ndarray]) -> None:
    """``tum/truth_world/<run>.txt`` and ``tum/truth_map/<run>.txt`` at the estimate's times."""
    truth = SimTruth.of(store)
    for name, frame in (("truth_world", truth.world_poses_at), ("truth_map", truth.map_poses_at)):
        for run, ti in zip(store.run_names, t):
            atomic_write_text(Path(folder) / "tum" / name / f"{run}.txt", tum_text(ti, frame(run, ti)))


def judge_graph(store: DatasetStore) -> Judge:
    def judge(result: GraphResult, folder: Path) -> dict[str, Any]:
        t = [r.t for r in result.runs]
        write_truth_trajectories(store, folder, t)
        draw_graph_truth(store, result, folder / "graph_truth.png")
        return graph_truth_report(store, t, result.T)

    return judge


def draw_graph_truth(store: DatasetStore, result: GraphResult, out: Path) -> None:
    """Horizontal error of the graph against world and map-frame truth, and of the GNSS fixes."""
    plt = pyplot()
    truth = SimTruth.of(store)
    fig, ax = plt.subplots(1, 1, figsize=(10, 6))
    for r, (run, T) in enumerate(zip(result.runs, result.T)):
        T_w = truth.world_poses_at(run.run, run.t)
        T_m = truth.map_poses_at(run.run, run.t)
        ts = run.t - run.t[0]
        ax.plot(
            ts,
            np.linalg.norm(T[:, :2, 3] - T_w[:, :2, 3], axis=1),
            color=f"C{r}",
            lw=1,
            label=f"{run.run} vs world truth",
        )
        ax.plot(
            ts,
            np.linalg.norm(T[:, :2, 3] - T_m[:, :2, 3], axis=1),
            color=f"C{r}",
            lw=1,
            ls="--",
            label=f"{run.run} vs map-frame truth",
        )
        g = np.isfinite(run.gnss_xyz[:, 0])
        ax.plot(
            ts[g], np.linalg.norm(run.gnss_xyz[g, :2] - T_w[g, :2, 3], axis=1), ".", color=f"C{r}", ms=1.5, alpha=0.4
        )
    ax.set_title("self-consistent graph: horizontal error against truth (dots: GNSS fixes vs world truth)")
    ax.set_xlabel("time since run start (s)")
    ax.set_ylabel("m")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_png(fig, out)
