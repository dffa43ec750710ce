"""Figures of the vehicle-to-map stage: overlay before/after, correction vectors, error vs truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.align.vehicle_to_map import NodeResult, VehicleToMapConfig, node_submap
from geoalign.geometry import transform_points
from geoalign.figures import save_png
from geoalign.io.store import DatasetStore


def draw_vehicle_to_map(store: DatasetStore, runs, T_sc, poses, results: list[NodeResult], cfg: VehicleToMapConfig,
                        out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from geoalign.sim.truth import SimTruth

    truth = SimTruth.of(store)
    fig, (ax_q, ax_e) = plt.subplots(1, 2, figsize=(17, 7.5))
    for r, run in enumerate(runs):
        ax_q.plot(poses[r][:, 0, 3], poses[r][:, 1, 3], color=f"C{r}", lw=0.8)
        T_map = truth.map_poses_at(run.run, run.t)
        ts = run.t - run.t[0]
        ax_e.plot(ts, np.linalg.norm(T_sc[r][:, :2, 3] - T_map[:, :2, 3], axis=1), color=f"C{r}", lw=0.8, ls=":",
                  label=f"{run.run} self-consistent")
        ax_e.plot(ts, np.linalg.norm(poses[r][:, :2, 3] - T_map[:, :2, 3], axis=1), color=f"C{r}", lw=1.2,
                  label=f"{run.run} map-consistent")
        deg = [u.node for u in results if u.run == r and u.degenerate]
        ax_e.plot(ts[deg], np.full(len(deg), 0.006), "|", color="k", ms=8)
    ok = [u for u in results if u.accepted]
    p = np.array([T_sc[u.run][u.node][:2, 3] for u in ok])
    d = np.array([poses[u.run][u.node][:2, 3] - T_sc[u.run][u.node][:2, 3] for u in ok])
    q = ax_q.quiver(p[:, 0], p[:, 1], d[:, 0], d[:, 1], np.linalg.norm(d, axis=1), angles="xy", scale_units="xy",
                    scale=0.02, cmap="viridis", width=0.003)
    fig.colorbar(q, ax=ax_q, label="correction (m)")
    bad = np.array([T_sc[u.run][u.node][:2, 3] for u in results if not u.accepted]).reshape(-1, 2)
    ax_q.plot(bad[:, 0], bad[:, 1], "rx", ms=5, label="rejected registration")
    ax_q.set_aspect("equal")
    ax_q.legend(fontsize=8)
    ax_q.set_title("per-node correction, self-consistent -> map-consistent (arrows x50)")
    ax_e.set_title("horizontal error against the map-frame truth (| : degenerate registration)")
    ax_e.set_xlabel("time since run start (s)")
    ax_e.set_ylabel("m")
    ax_e.set_yscale("log")
    ax_e.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_png(fig, Path(out) / "corrections_and_error.png")
    _overlay(store, runs, T_sc, poses, results, cfg, Path(out) / "overlay.png")


def _overlay(store, runs, T_sc, poses, results: list[NodeResult], cfg, path: Path) -> None:
    """DSM height with the LiDAR submap's points above 2 m, before and after alignment."""
    import matplotlib.pyplot as plt

    u = max((u for u in results if u.accepted and not u.degenerate), key=lambda u: u.inlier_ratio)
    run = runs[u.run]
    pts = node_submap(store, run.run, run.t, T_sc[u.run], u.node, cfg, u.range_m)
    pts = pts[pts[:, 2] > 2.5]  # walls and roofs: what the DSM edges show
    dsm = store.read_dsm()
    o = store.meta.origin
    c = T_sc[u.run][u.node][:2, 3]
    crop = dsm.crop(o[0] + c[0] - 35, o[1] + c[1] - 35, o[0] + c[0] + 35, o[1] + c[1] + 35)
    b = crop.bounds()
    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    for ax, T, title in ((axes[0], T_sc[u.run][u.node], "before: self-consistent pose"),
                         (axes[1], poses[u.run][u.node], "after: map-consistent pose")):
        ax.imshow(crop.data[0], extent=[b[0] - o[0], b[2] - o[0], b[1] - o[1], b[3] - o[1]], cmap="gray")
        w = transform_points(T, pts)
        ax.plot(w[:, 0], w[:, 1], ".", ms=0.6, color="orange")
        ax.set_xlim(c[0] - 35, c[0] + 35)
        ax.set_ylim(c[1] - 35, c[1] + 35)
        ax.set_title(f"{title} ({run.run} node {u.node})")
    fig.tight_layout()
    save_png(fig, path)
