"""The graph figure, drawn for every store: trajectories with their loop closures, and per run
how far the graph sits from its GNSS fixes beside its own marginal sigma (no truth needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.figures import pyplot, save_png
from geoalign.graph.build import GraphResult


def draw_graph(result: GraphResult, out: Path) -> None:
    plt = pyplot()
    fig, (ax_map, ax_gnss) = plt.subplots(1, 2, figsize=(16, 7.5), gridspec_kw={"width_ratios": [1, 1.2]})
    pruned = set(result.pruned)
    for i, lc in enumerate(result.loops):
        a, b = result.T[lc.run_a][lc.node_a, :2, 3], result.T[lc.run_b][lc.node_b, :2, 3]
        ok = lc.accepted and i not in pruned
        style = dict(
            color="red" if lc.injected else ("k" if ok else "0.7"), lw=1.2 if ok else 0.6, ls="-" if ok else ":"
        )
        ax_map.plot([a[0], b[0]], [a[1], b[1]], **style)
    for r, (run, T, sigma) in enumerate(zip(result.runs, result.T, result.sigma)):
        ax_map.plot(T[:, 0, 3], T[:, 1, 3], lw=1, color=f"C{r}", label=run.run)
        ts = run.t - run.t[0]
        g = np.isfinite(run.gnss_xyz[:, 0])
        ax_gnss.plot(
            ts[g],
            np.linalg.norm(run.gnss_xyz[g, :2] - T[g, :2, 3], axis=1),
            ".",
            color=f"C{r}",
            ms=1.5,
            alpha=0.5,
            label=f"{run.run}: GNSS fix - graph",
        )
        ax_gnss.plot(ts, np.hypot(sigma[:, 3], sigma[:, 4]), color=f"C{r}", lw=1, label=f"{run.run}: graph sigma (xy)")
    n_ok = sum(1 for i, lc in enumerate(result.loops) if lc.accepted and i not in pruned)
    ax_map.set_title(
        f"self-consistent graph: {result.nodes} nodes, {n_ok} loop closures\n"
        f"(black; grey: rejected/pruned; red: injected false)",
        fontsize=10,
    )
    ax_map.set_aspect("equal")
    ax_map.legend(fontsize=8)
    ax_map.set_xlabel("local east (m)")
    ax_map.set_ylabel("local north (m)")
    ax_gnss.set_title(
        "GNSS fixes' horizontal distance from the graph (dots)\nand the graph's marginal sigma (lines)", fontsize=10
    )
    ax_gnss.set_xlabel("time since run start (s)")
    ax_gnss.set_ylabel("m")
    ax_gnss.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_png(fig, out)
