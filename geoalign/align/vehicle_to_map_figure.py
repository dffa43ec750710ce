"""Figures of the vehicle-to-map stage (no truth needed): correction vectors and their size along
the runs, and a submap over the DSM before and after the alignment."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.align.node_result import NodeResult
from geoalign.align.vehicle_to_map import VehicleToMapConfig, node_submap
from geoalign.figures import correction_arrows, pyplot, save_png
from geoalign.geometry import transform_points
from geoalign.graph.stage import SelfConsistentGraph
from geoalign.io.store import DatasetStore


def draw_vehicle_to_map(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    poses: list[np.ndarray],
    results: list[NodeResult],
    cfg: VehicleToMapConfig,
    out: Path,
) -> None:
    """``corrections.png`` (per-node correction, where registrations were rejected or degenerate)
    and ``overlay.png`` (a submap on the DSM before and after): both without truth."""
    plt = pyplot()
    T_sc = sc.T
    fig, (ax_q, ax_c) = plt.subplots(1, 2, figsize=(17, 7.5))
    for r, run in enumerate(sc.runs):
        ax_q.plot(poses[r][:, 0, 3], poses[r][:, 1, 3], color=f"C{r}", lw=0.8)
        ts = run.t - run.t[0]
        ax_c.plot(
            ts,
            np.linalg.norm(poses[r][:, :2, 3] - T_sc[r][:, :2, 3], axis=1),
            color=f"C{r}",
            lw=1.0,
            label=f"{run.run}",
        )
        deg = [u.node for u in results if u.run == r and u.degenerate]
        ax_c.plot(ts[deg], np.full(len(deg), -0.02 * (r + 1)), "|", color=f"C{r}", ms=8)
    ok = [u for u in results if u.accepted]
    p = np.array([T_sc[u.run][u.node][:2, 3] for u in ok]).reshape(-1, 2)
    d = np.array([poses[u.run][u.node][:2, 3] - T_sc[u.run][u.node][:2, 3] for u in ok]).reshape(-1, 2)
    q = correction_arrows(ax_q, p, d)
    fig.colorbar(q, ax=ax_q, label="correction (m)")
    bad = np.array([T_sc[u.run][u.node][:2, 3] for u in results if not u.accepted]).reshape(-1, 2)
    ax_q.plot(bad[:, 0], bad[:, 1], "rx", ms=5, label="rejected registration")
    ax_q.set_aspect("equal")
    ax_q.legend(fontsize=8)
    ax_q.set_title("per-node correction, self-consistent -> map-consistent (arrows x50)")
    ax_c.set_title("size of the correction along each run (| : degenerate registration)")
    ax_c.set_xlabel("time since run start (s)")
    ax_c.set_ylabel("m")
    ax_c.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_png(fig, Path(out) / "corrections.png")
    _overlay(store, sc, poses, results, cfg, Path(out) / "overlay.png")


def _overlay(
    store: DatasetStore,
    sc: SelfConsistentGraph,
    poses: list[np.ndarray],
    results: list[NodeResult],
    cfg: VehicleToMapConfig,
    path: Path,
) -> None:
    """DSM height with the LiDAR submap's points above 2.5 m, before and after alignment."""
    plt = pyplot()
    good = [u for u in results if u.accepted and not u.degenerate] or [u for u in results if u.accepted]
    if not good:
        return  # nothing registered: nothing to show
    u = max(good, key=lambda u: u.inlier_ratio)
    run, T_sc = sc.runs[u.run], sc.T
    pts = node_submap(store, run.run, run.t, T_sc[u.run], u.node, cfg, u.range_m)
    pts = pts[pts[:, 2] > 2.5]  # walls and roofs: what the DSM edges show
    dsm = store.read_dsm()
    o = store.meta.origin
    c = T_sc[u.run][u.node][:2, 3]
    crop = dsm.crop(o[0] + c[0] - 35, o[1] + c[1] - 35, o[0] + c[0] + 35, o[1] + c[1] + 35)
    b = crop.bounds()
    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    for ax, T, title in (
        (axes[0], T_sc[u.run][u.node], "before: self-consistent pose"),
        (axes[1], poses[u.run][u.node], "after: map-consistent pose"),
    ):
        ax.imshow(crop.data[0], extent=[b[0] - o[0], b[2] - o[0], b[1] - o[1], b[3] - o[1]], cmap="gray")
        w = transform_points(T, pts)
        ax.plot(w[:, 0], w[:, 1], ".", ms=0.6, color="orange")
        ax.set_xlim(c[0] - 35, c[0] + 35)
        ax.set_ylim(c[1] - 35, c[1] + 35)
        ax.set_title(f"{title} ({run.run} node {u.node})")
    fig.tight_layout()
    save_png(fig, path)
