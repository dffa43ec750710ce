"""The graph figure: trajectories, loop closures, and error against truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.graph.build import GraphResult
from geoalign.figures import save_png
from geoalign.io.store import DatasetStore


def draw_graph(store: DatasetStore, result: GraphResult, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from geoalign.sim.truth import SimTruth

    truth = SimTruth.of(store)
    fig, (ax_map, ax_err) = plt.subplots(1, 2, figsize=(16, 7.5), gridspec_kw={"width_ratios": [1, 1.2]})
    pruned = set(result.pruned)
    for i, lc in enumerate(result.loops):
        a, b = result.T[lc.run_a][lc.node_a, :2, 3], result.T[lc.run_b][lc.node_b, :2, 3]
        ok = lc.accepted and i not in pruned
        style = dict(color="red" if lc.injected else ("k" if ok else "0.7"), lw=1.2 if ok else 0.6, ls="-" if ok else ":")
        ax_map.plot([a[0], b[0]], [a[1], b[1]], **style)
    for r, (run, T) in enumerate(zip(result.runs, result.T)):
        ax_map.plot(T[:, 0, 3], T[:, 1, 3], lw=1, color=f"C{r}", label=run.run)
        T_w = truth.world_poses_at(run.run, run.t)
        T_m = truth.map_poses_at(run.run, run.t)
        ax_err.plot(run.t - run.t[0], np.linalg.norm(T[:, :2, 3] - T_w[:, :2, 3], axis=1), color=f"C{r}", lw=1,
                    label=f"{run.run} vs world truth")
        ax_err.plot(run.t - run.t[0], np.linalg.norm(T[:, :2, 3] - T_m[:, :2, 3], axis=1), color=f"C{r}", lw=1,
                    ls="--", label=f"{run.run} vs map-frame truth")
        g = np.isfinite(run.gnss_xyz[:, 0])
        ax_err.plot((run.t - run.t[0])[g], np.linalg.norm(run.gnss_xyz[g, :2] - T_w[g, :2, 3], axis=1), ".",
                    color=f"C{r}", ms=1.5, alpha=0.4)
    n_ok = sum(1 for i, lc in enumerate(result.loops) if lc.accepted and i not in pruned)
    ax_map.set_title(f"self-consistent graph: {result.nodes} nodes, {n_ok} loop closures "
                     f"(black; grey: rejected/pruned; red: injected false)")
    ax_map.set_aspect("equal")
    ax_map.legend(fontsize=8)
    ax_map.set_xlabel("local east (m)")
    ax_map.set_ylabel("local north (m)")
    ax_err.set_title("horizontal error (dots: GNSS fixes vs world truth)")
    ax_err.set_xlabel("time since run start (s)")
    ax_err.set_ylabel("m")
    ax_err.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_png(fig, out)
