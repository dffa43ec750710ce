"""The tracked run over the orthophoto: the path coloured by its error (when the caller has truth
to give) with per-frame sigma ellipses, and the errors against the filter's sigma over time."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geoalign.figures import pyplot, save_png
from geoalign.localize.raster import AerialMaps
from geoalign.track.log import TrackLog


def _background(ax, maps: AerialMaps, lo: np.ndarray, hi: np.ndarray) -> None:
    """The orthophoto (else the DSM in grey) cropped to [lo, hi] (local frame)."""
    raster = maps.rgb if maps.rgb is not None else maps.dsm
    ox, oy = maps.origin[0], maps.origin[1]
    rows, cols = raster.xy_to_rowcol(np.array([lo[0] + ox, hi[0] + ox]), np.array([hi[1] + oy, lo[1] + oy]))
    h, w = raster.shape
    r0, r1 = int(np.clip(np.floor(rows.min()), 0, h)), int(np.clip(np.ceil(rows.max()) + 1, 0, h))
    c0, c1 = int(np.clip(np.floor(cols.min()), 0, w)), int(np.clip(np.ceil(cols.max()) + 1, 0, w))
    if r1 <= r0 or c1 <= c0:
        return
    t = raster.transform
    x0, y0 = t.c + c0 * t.a - ox, t.f + r0 * t.e - oy
    extent = (x0, x0 + (c1 - c0) * t.a, y0 + (r1 - r0) * t.e, y0)
    if maps.rgb is not None:
        img = np.clip(raster.data[:3, r0:r1, c0:c1].transpose(1, 2, 0) / 255.0, 0, 1)
        ax.imshow(img, extent=extent, interpolation="bilinear")
    else:
        ax.imshow(raster.data[0, r0:r1, c0:c1], extent=extent, cmap="gray", interpolation="bilinear")


def _ellipse(cov_xy: np.ndarray, yaw: float, n_sigma: float, scale: float) -> np.ndarray:
    """(2, 64) outline of the n-sigma ellipse of a body-frame 2x2 covariance, in the map frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    vals, vecs = np.linalg.eigh(rot @ cov_xy @ rot.T)
    a = np.linspace(0, 2 * np.pi, 64)
    unit = np.stack([np.cos(a), np.sin(a)])
    return (vecs * (n_sigma * scale * np.sqrt(np.maximum(vals, 0)))) @ unit


def track_figure(
    log: TrackLog,
    maps: AerialMaps,
    path: str | os.PathLike,
    *,
    errors: np.ndarray | None = None,
    title: str = "",
    ellipse_every: int = 0,
    ellipse_scale: float = 0.0,
    region: np.ndarray | None = None,
) -> Path:
    """A PNG: left, the path over the orthophoto (colour: horizontal error in m if ``errors``
    (N,3) [lon m, lat m, yaw rad] are given, else the filter's 1-sigma), 3-sigma ellipses of the
    position every ``ellipse_every`` frames, magnified ``ellipse_scale`` times (defaults chosen
    so they read at the run's scale), lost frames as red crosses; right (with ``errors``): the
    lateral, longitudinal and yaw errors over time inside the filter's ±3-sigma band. ``region``
    (M,2), local frame: a polygon (the held-out region) drawn dashed."""
    plt = pyplot()
    xy = log.pose[:, :2]
    lo, hi = xy.min(0) - 25.0, xy.max(0) + 25.0
    span = float(np.max(hi - lo))
    ellipse_every = ellipse_every or max(1, len(log) // 60)
    if not ellipse_scale:  # a typical ellipse a fiftieth of the map wide
        typical = float(np.median(log.sigma[~log.lost, :2])) if (~log.lost).any() else 1.0
        ellipse_scale = max(1.0, round(0.02 * span / max(3.0 * typical, 1e-3)))
    panels = 2 if errors is not None else 1
    fig = plt.figure(figsize=(8.5 + 6.5 * (panels - 1), 8.0))
    ax = fig.add_subplot(1, panels, 1) if panels == 1 else fig.add_axes((0.06, 0.16, 0.5, 0.78))
    _background(ax, maps, lo, hi)
    if errors is not None:
        value, label = np.hypot(errors[:, 0], errors[:, 1]), "horizontal error vs truth (m)"
    else:
        value, label = np.hypot(log.sigma[:, 0], log.sigma[:, 1]), "filter 1-sigma, horizontal (m)"
    vmax = float(np.percentile(value, 99)) or 1.0
    ax.plot(xy[:, 0], xy[:, 1], "-", color="white", lw=2.5, alpha=0.6, zorder=2)
    pts = ax.scatter(xy[:, 0], xy[:, 1], c=value, cmap="plasma", vmin=0, vmax=vmax, s=10, zorder=3)
    if panels == 1:
        fig.colorbar(pts, ax=ax, fraction=0.04, pad=0.01, label=label)
    else:
        fig.colorbar(pts, cax=fig.add_axes((0.12, 0.06, 0.38, 0.018)), orientation="horizontal", label=label)
    if region is not None and len(region) > 2:
        ring = np.vstack([region, region[:1]])
        ax.plot(ring[:, 0], ring[:, 1], "--", color="white", lw=1.2, zorder=2, label="held-out region")
    for i in range(0, len(log), ellipse_every):
        if log.lost[i]:  # the prior's or a lost track's ellipse would cover the map
            continue
        e = _ellipse(log.cov[i, :2, :2], float(log.pose[i, 2]), 3.0, ellipse_scale)
        ax.plot(xy[i, 0] + e[0], xy[i, 1] + e[1], color="cyan", lw=0.8, zorder=4)
    lost = log.lost
    if lost.any():
        ax.scatter(xy[lost, 0], xy[lost, 1], marker="x", color="red", s=30, zorder=5, label="lost / acquiring")
    if lost.any() or region is not None:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, local)"), ax.set_ylabel("y (m, local)")
    ax.set_title(f"{title or log.run}: cyan = 3-sigma position ellipses x{ellipse_scale:g}", fontsize=10)
    if errors is not None:
        _time_panels(fig, log, errors)
    return save_png(fig, path, dpi=110)


def _time_panels(fig, log: TrackLog, errors: np.ndarray) -> None:
    t = log.t - log.t[0]
    sig = log.sigma
    axes = [fig.add_axes((0.62, 0.07 + k * 0.31, 0.36, 0.25)) for k in range(3)]
    # the filter's body-frame x and y sigma: along and across the estimated (≈ true) heading
    rows = [
        ("yaw (deg)", np.degrees(errors[:, 2]), np.degrees(sig[:, 2])),
        ("longitudinal (m)", errors[:, 0], sig[:, 0]),
        ("lateral (m)", errors[:, 1], sig[:, 1]),
    ]
    for ax, (name, err, s) in zip(axes, rows):
        ax.fill_between(t, -3 * s, 3 * s, color="tab:blue", alpha=0.2, lw=0, label="±3 sigma (filter)")
        ax.plot(t, err, color="black", lw=0.8, label="error vs truth")
        if log.lost.any():
            ax.plot(t[log.lost], err[log.lost], "x", color="red", ms=4)
        ax.axhline(0, color="grey", lw=0.5)
        lim = float(np.percentile(np.abs(np.concatenate([err, 3 * s])), 99)) * 1.2 or 1.0
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(name, fontsize=9)
        ax.tick_params(labelsize=8)
    axes[0].set_xlabel("time (s)", fontsize=9)
    axes[2].legend(loc="upper right", fontsize=8)
