"""``geoalign show``: one picture of a dataset store that a person can check at a glance."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoalign.figures import pyplot, save_png
from geoalign.io.store import DatasetStore


def _extent_local(raster, origin) -> list[float]:
    xmin, ymin, xmax, ymax = raster.bounds()
    return [xmin - origin[0], xmax - origin[0], ymin - origin[1], ymax - origin[1]]


def _tracks(store: DatasetStore) -> dict[str, np.ndarray]:
    """Per run, the true positions where truth exists, else the GNSS fixes (local frame)."""
    out = {}
    for run in store.run_names:
        if store.has_truth:
            out[run] = store.read_truth_poses(run)[1][:, :2, 3]
        else:
            out[run] = store.read_gnss(run).xyz_local[:, :2]
    return out


def gnss_errors(store: DatasetStore, run: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GNSS time, horizontal error against truth (m) and reported horizontal sigma (m)."""
    g = store.read_gnss(run)
    t, T = store.read_truth_poses(run)
    truth = np.column_stack([np.interp(g.t, t, T[:, i, 3]) for i in range(2)])
    err = np.linalg.norm(g.xyz_local[:, :2] - truth, axis=1)
    return g.t, err, np.hypot(g.sigma[:, 0], g.sigma[:, 1])


def draw_dataset(store: DatasetStore, out: Path) -> None:
    """DSM and orthophoto with the drives (each only where the store holds it), a zoom, and the
    GNSS error against truth when the store has truth."""
    from matplotlib.patches import Polygon

    plt = pyplot()
    origin = store.meta.origin
    dsm = store.read_dsm() if store.has_aerial else None
    rgb = store.read_rgb() if "rgb" in store.meta.aerial else None
    tracks = _tracks(store)
    fig, axes = plt.subplots(2, 2, figsize=(15, 14))
    ax_dsm, ax_rgb, ax_zoom, ax_err = axes.ravel()
    if dsm is not None:
        height = dsm.data[0] - np.nanmin(dsm.data[0])
        im = ax_dsm.imshow(
            height,
            extent=_extent_local(dsm, origin),
            cmap="terrain",
            vmin=0,
            vmax=max(10.0, np.nanpercentile(height, 99.5)),
        )
        fig.colorbar(im, ax=ax_dsm, fraction=0.04, label="DSM height above lowest point (m)")
    if rgb is not None:
        ax_rgb.imshow(np.moveaxis(rgb.data, 0, -1), extent=_extent_local(rgb, origin))
    panels = (
        (ax_dsm, "DSM and drives" if dsm is not None else "drives (no aerial DSM yet)"),
        (ax_rgb, "orthophoto and held-out region" if rgb is not None else "no orthophoto"),
    )
    for ax, title in panels:
        for k, (run, xy) in enumerate(tracks.items()):
            ax.plot(xy[:, 0], xy[:, 1], lw=1.0, color=f"C{k}", label=run)
        if store.meta.split is not None:
            ax.add_patch(Polygon(np.asarray(store.meta.split.eval_region), fill=False, ec="red", lw=2, ls="--"))
        ax.set_title(title)
        ax.set_xlabel("local east (m)")
        ax.set_ylabel("local north (m)")
        ax.set_aspect("equal")
    if tracks:
        ax_dsm.legend(loc="lower left", fontsize=8)
        _zoom(ax_zoom, store, rgb if rgb is not None else dsm, origin, tracks)
    _gnss_panel(ax_err, store)
    fig.suptitle(f"{store.meta.name}: {len(tracks)} runs, CRS {store.meta.crs}")
    fig.tight_layout()
    save_png(fig, out)


def _zoom(ax, store: DatasetStore, background, origin, tracks) -> None:
    """A 120 m window around the busiest place (over the orthophoto, else the DSM), GNSS fixes
    over the truth."""
    xy = np.vstack(list(tracks.values()))
    centre = np.median(xy, axis=0)
    if background is not None:
        image = np.moveaxis(background.data, 0, -1) if background.n_bands == 3 else background.data[0]
        ax.imshow(image, extent=_extent_local(background, origin), cmap=None if background.n_bands == 3 else "gray")
    for k, run in enumerate(store.run_names):
        g = store.read_gnss(run).xyz_local
        ax.plot(tracks[run][:, 0], tracks[run][:, 1], color=f"C{k}", lw=1.2)
        ax.plot(g[::5, 0], g[::5, 1], ".", color=f"C{k}", ms=3)
    ax.set_xlim(centre[0] - 60, centre[0] + 60)
    ax.set_ylim(centre[1] - 60, centre[1] + 60)
    ax.set_title("zoom: " + ("true path (line) and GNSS fixes (dots)" if store.has_truth else "GNSS fixes"))


def _gnss_panel(ax, store: DatasetStore) -> None:
    if not store.has_truth:
        ax.text(0.5, 0.5, "no truth in this store:\nGNSS error cannot be shown", ha="center", va="center")
        ax.set_axis_off()
        return
    for k, run in enumerate(store.run_names):
        t, err, sigma = gnss_errors(store, run)
        ax.plot(t - t[0], err, color=f"C{k}", lw=1, label=f"{run} error")
        ax.plot(t - t[0], sigma, color=f"C{k}", lw=1, ls=":", label=f"{run} reported sigma")
    ax.set_xlabel("time since run start (s)")
    ax.set_ylabel("horizontal GNSS error (m)")
    ax.set_title("GNSS error against truth (bias, multipath bursts; gaps are outages)")
    ax.legend(fontsize=7, ncol=2)
