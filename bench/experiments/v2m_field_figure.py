"""The solved correction field beside the simulator's true misregistration (docs/img/*_correction_field.png).

    .venv/bin/python bench/experiments/v2m_field_figure.py STORE OUT.png

STORE must hold `graphs/self_consistent/` and simulator truth; the stage's registrations come from
v2m_field.py's cache (degenerate nodes registered again, as the stage does). Three panels: the
true DSM misregistration d(q) near the drives; the solved field's error f - d there (f also
carries the car's own world frame W, its GNSS level and odometry scale: an affine part that
X = E(x) ∘ W cancels, removed by a least-squares fit); the map-consistent error along the drives
with the registrations' feature centres (red: degenerate).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from v2m_field import stage_inputs  # noqa: E402

from geoalign.align.correction_field import field_at, map_poses  # noqa: E402
from geoalign.align.vehicle_to_map import VehicleToMapConfig, field_solution, with_degenerate_reregistered  # noqa: E402
from geoalign.figures import save_png  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.factors import node_key  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402


def main(root: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gcfg, cfg = GraphConfig(), VehicleToMapConfig()
    x = stage_inputs(root, gcfg)
    store, sc = x.store, x.sc
    runs, T_sc = sc.runs, sc.T
    results, _ = with_degenerate_reregistered(store, sc, x.results, gcfg, cfg)
    _, values, grid, _ = field_solution(sc, results, gcfg, cfg, marginals=False)
    truth = SimTruth.of(store)

    drive = np.vstack([T[:, :2, 3] for T in T_sc])
    lo, hi = drive.min(0) - 40, drive.max(0) + 40
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], 40.0), np.arange(lo[1], hi[1], 40.0))
    q = np.column_stack([gx.ravel(), gy.ravel()])
    q = q[cKDTree(drive).query(q)[0] < 60.0]  # where the drives constrain the field
    d_true = truth.field_dsm.displacement(q)[:, :2]
    f = np.array([field_at(values, grid, p)[:2] for p in q])
    # f also carries the car's own frame W (weak-GNSS level, odometry scale): an affine part the prior
    # leaves free and X = E(x) ∘ W cancels; what is left is the field's own error
    A = np.column_stack([q, np.ones(len(q))])
    f = f - A @ np.linalg.lstsq(A, f - d_true, rcond=None)[0]

    fig, axes = plt.subplots(1, 3, figsize=(21, 6.5), layout="constrained")
    for ax, d, scale, vmax, title, label in (
        (axes[0], d_true, 40.0, None, "true DSM misregistration d (arrows x40)", "|d| (m)"),
        (axes[1], f - d_true, 400.0, 0.2, "solved field minus truth, affine part removed (x400)", "|f - d| (m)"),
    ):
        ax.plot(drive[:, 0], drive[:, 1], ",", color="0.7")
        m = np.linalg.norm(d, axis=1)
        qv = ax.quiver(
            q[:, 0],
            q[:, 1],
            d[:, 0],
            d[:, 1],
            m,
            angles="xy",
            scale_units="xy",
            scale=1 / scale,
            cmap="viridis",
            clim=(0.0, vmax or float(m.max())),
            width=0.004,
        )
        fig.colorbar(qv, ax=ax, label=label, shrink=0.8)
        ax.set_title(title)

    ax = axes[2]
    keys = [[node_key(r, k) for k in range(len(T))] for r, T in enumerate(T_sc)]
    for r, run in enumerate(runs):
        P = map_poses(values, grid, keys[r])
        e = np.linalg.norm(P[:, :2, 3] - truth.map_poses_at(run.run, run.t)[:, :2, 3], axis=1)
        sc_plot = ax.scatter(P[:, 0, 3], P[:, 1, 3], c=e, s=2, cmap="magma_r", vmin=0.0, vmax=0.2)
    for degenerate, colour in ((False, "k"), (True, "r")):
        c = np.array(
            [
                u.T_map_vehicle[:3, :3] @ u.feature_centre + u.T_map_vehicle[:3, 3]  # map frame, as the dots
                for u in results
                if u.accepted and u.degenerate == degenerate
            ]
        ).reshape(-1, 3)
        ax.plot(
            c[:, 0],
            c[:, 1],
            "o",
            mfc="none",
            ms=3,
            color=colour,
            label=f"feature centre ({'degenerate' if degenerate else 'well constrained'})",
        )
    fig.colorbar(sc_plot, ax=ax, label="map-consistent horizontal error (m)", shrink=0.8)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("map-consistent error; registrations' feature centres")
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    save_png(fig, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
