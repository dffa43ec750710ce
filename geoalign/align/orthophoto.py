"""The orthophoto aligned to the drives' frame, from the road markings both of them see.

The DSM alignments (vehicle-to-map, map-to-vehicle) bring the DSM and the drives into one frame.
An orthophoto is a separate product with its own misregistration: on the simulated worlds it is
0.1-1.1 m off the DSM (0.6 m on demo), and on real data it often comes from another provider. A model fed the
orthophoto beside labels that agree only with the DSM learns imagery cues that are off by that
much, and where the DSM shows nothing (an open road) it follows them.

The LiDAR sees what the orthophoto sees on the ground: paint, kerbs, asphalt against concrete
and grass. So the ground returns of the drives, placed with the labels' poses, give an intensity
image in the labels' frame; the orthophoto is correlated against it tile by tile (normalised
cross-correlation of gradient magnitudes, which does not care whether paint or grass is the
brighter one in each modality), each tile's shift weighted by the sharpness of its peak (a road
with lines along it only fixes the offset across it), and a smooth field of the shifts warps the
orthophoto (``warp.warp_raster``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.signal import fftconvolve

from geoalign.align.correction_field import FieldGrid
from geoalign.align.warp import field_raster, warp_raster
from geoalign.displacement import DisplacementField
from geoalign.errors import GeoalignError
from geoalign.figures import pyplot, save_png
from geoalign.io.raster import Raster, read_raster, write_raster
from geoalign.io.store import DatasetStore
from geoalign.io.tables import write_table
from geoalign.progress import NullProgress, Progress
from geoalign.registration.submaps import poses_at

_FOLD_SPINS = 64  # spins whose ground returns are binned together
ALIGNED_RGB, SHIFT, WINDOWS, FIGURE = "rgb.tif", "orthophoto_shift.tif", "orthophoto_windows.parquet", "orthophoto.png"


@dataclass(frozen=True)
class OrthophotoConfig:
    enabled: bool = True  # off: the labels keep the orthophoto as delivered
    cell_m: float = 0.0  # working grid; 0: half the orthophoto's pixel, at least 0.2 m
    tile_m: float = 48.0  # side of one correlation window
    step_m: float = 24.0  # between window centres
    search_m: float = 3.0  # shifts searched, +- in x and y
    spin_stride: int = 4  # every 4th spin (~4 m apart at city speed)
    max_range_m: float = 25.0  # ground returns farther than this are sparse and grazing
    ground_band_m: float = 0.3  # |height above the car's ground plane| of a ground return
    min_coverage: float = 0.15  # share of a window's cells with ground returns
    min_peak: float = 0.25  # normalised cross-correlation at the best shift
    min_margin: float = 0.05  # over the best shift more than ``separation_m`` from it
    separation_m: float = 1.0
    gradient_sigma_m: float = 0.6  # smoothing before the gradients: about the orthophoto's pixel
    field_spacing_m: float = 8.0
    field_reach_m: float = 60.0  # Gaussian kernel of the field's weighted mean of tile shifts
    outlier_chi2: float = 9.0  # a tile's weighted residual over the robust scale, to drop it
    outlier_passes: int = 3

    def __post_init__(self) -> None:
        if not (self.tile_m > 0 and 0 < self.step_m and 0 < self.search_m < self.tile_m / 2):
            raise GeoalignError(f"invalid OrthophotoConfig: {self}")


def cell_index(grid: FieldGrid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the working grid's cell that holds each of the points (N,2) (rows go up in y)."""
    return (
        np.rint((xy[:, 1] - grid.y0) / grid.spacing).astype(np.int64),
        np.rint((xy[:, 0] - grid.x0) / grid.spacing).astype(np.int64),
    )


def cell_centres(grid: FieldGrid) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = grid.shape
    return np.meshgrid(grid.x0 + grid.spacing * np.arange(cols), grid.y0 + grid.spacing * np.arange(rows))


@dataclass(frozen=True)
class TileShift:
    centre: np.ndarray  # (2,) local x, y
    shift: np.ndarray  # (2,) where the orthophoto shows what the drives see at ``centre``, minus it
    information: np.ndarray  # (2,2) curvature of the correlation peak (1/m^2): the weight
    peak: float
    margin: float
    coverage: float
    accepted: bool
    reason: str


def ground_intensity(
    store: DatasetStore,
    poses: Mapping[str, tuple[np.ndarray, np.ndarray]],
    grid: FieldGrid,
    cfg: OrthophotoConfig,
    progress: Progress | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(mean intensity, count) per cell of ``grid`` over the ground returns of every run in
    ``poses`` ({run: (t, T_local_vehicle)}), every ``spin_stride``-th spin."""
    progress = progress or NullProgress()
    rows, cols = grid.shape
    total = np.zeros(rows * cols)
    count = np.zeros(rows * cols)
    plan: dict[str, np.ndarray] = {}
    for run, (t, _) in poses.items():
        ts = store.spins(run).timestamps
        inside = (ts >= t[0]) & (ts <= t[-1]) if len(t) else np.zeros(len(ts), dtype=bool)
        plan[run] = np.flatnonzero(inside)[:: cfg.spin_stride]
    T_vl = np.asarray(store.meta.T_vehicle_lidar, dtype=np.float64)
    cells: list[np.ndarray] = []
    values: list[np.ndarray] = []

    def fold() -> None:  # one pass over the grid per chunk of spins, not per spin
        nonlocal total, count
        flat, w = np.concatenate(cells), np.concatenate(values)
        total += np.bincount(flat, weights=w, minlength=total.size)
        count += np.bincount(flat, minlength=count.size)
        cells.clear()
        values.clear()

    with progress.stage("orthophoto: ground intensity", sum(len(p) for p in plan.values())) as bar:
        for run, idx in plan.items():
            reader = store.spins(run)
            t, T = poses[run]
            T_spins = poses_at(reader.timestamps[idx], t, T) if len(idx) else np.zeros((0, 4, 4))
            for k, T_lv in zip(idx, T_spins):
                spin = reader[int(k)]
                xyz = spin.xyz.astype(np.float64) @ T_vl[:3, :3].T + T_vl[:3, 3]  # vehicle frame
                r = np.hypot(xyz[:, 0], xyz[:, 1])
                ground = (r > 2.0) & (r < cfg.max_range_m) & (np.abs(xyz[:, 2]) < cfg.ground_band_m)
                p = xyz[ground] @ T_lv[:3, :3].T + T_lv[:3, 3]
                i, j = cell_index(grid, p)
                inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
                cells.append(i[inside] * cols + j[inside])
                values.append(spin.intensity[ground][inside].astype(np.float64))
                if len(cells) == _FOLD_SPINS:
                    fold()
                bar.advance()
    if cells:
        fold()
    mean = np.divide(total, count, out=np.full_like(total, np.nan), where=count > 0)
    return mean.reshape(rows, cols), count.reshape(rows, cols)


def luminance_on(
    rgb: Raster, grid: FieldGrid, origin: np.ndarray, start: DisplacementField | None = None
) -> np.ndarray:
    """The orthophoto's mean of its bands sampled (bilinear) at the grid's cell centres, NaN off
    it; with ``start``, the orthophoto as that warp moves it (sampled where it pulls each centre from)."""
    x, y = cell_centres(grid)
    xy = np.column_stack([x.ravel(), y.ravel()])
    if start is not None:
        xy = start.invert(xy)
    xs, ys = xy[:, 0] + origin[0], xy[:, 1] + origin[1]
    bands = [rgb.sample(xs, ys, band=b) for b in range(rgb.n_bands)]
    return np.mean(bands, axis=0).reshape(grid.shape)


def gradient_magnitude(image: np.ndarray, valid: np.ndarray, sigma_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """|grad| of ``image`` smoothed by ``sigma_px`` (normalised convolution over the valid cells),
    and where it is defined (the valid cells whose neighbours are valid too)."""
    v = valid.astype(np.float64)
    filled = np.where(valid, image, 0.0)
    smooth = gaussian_filter(filled, sigma_px) / np.maximum(gaussian_filter(v, sigma_px), 1e-6)
    gy, gx = np.gradient(smooth)
    ok = valid & (gaussian_filter(v, sigma_px) > 0.9)
    return np.where(ok, np.hypot(gx, gy), 0.0), ok


def masked_ncc(template: np.ndarray, mask: np.ndarray, image: np.ndarray, image_mask: np.ndarray) -> np.ndarray:
    """NCC of ``template`` (over ``mask``) at every placement inside ``image``: (H-h+1, W-w+1).
    Entry (a, b) compares template cell (i, j) with image cell (a + i, b + j)."""
    m = mask.astype(np.float64)
    n = m.sum()
    t = np.where(mask, template - (template * m).sum() / max(n, 1.0), 0.0)
    t_norm = np.sqrt((t * t).sum())
    im = np.where(image_mask, image, 0.0)
    flip = (slice(None, None, -1), slice(None, None, -1))
    # correlations as convolutions with the flipped kernels ('valid': the template wholly inside)
    s_ti = fftconvolve(im, t[flip], mode="valid")
    s_i = fftconvolve(im, m[flip], mode="valid")
    s_ii = fftconvolve(im * im, m[flip], mode="valid")
    s_n = fftconvolve(image_mask.astype(np.float64), m[flip], mode="valid")
    var_i = np.maximum(s_ii - s_i * s_i / np.maximum(s_n, 1.0), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = s_ti / (t_norm * np.sqrt(var_i))
    # placements where part of the template falls off the image's data are not comparable
    return np.where((s_n > 0.99 * n) & (var_i > 0), ncc, np.nan)


def tile_shifts(
    intensity: np.ndarray, counts: np.ndarray, luminance: np.ndarray, grid: FieldGrid, cfg: OrthophotoConfig
) -> list[TileShift]:
    """Every window with enough ground returns: the shift of the orthophoto's gradients against
    the drives' (sub-cell, by a quadratic fit at the peak) and how sharp the peak is."""
    sigma_px = cfg.gradient_sigma_m / grid.spacing
    g_lidar, ok_lidar = gradient_magnitude(intensity, counts > 0, sigma_px)
    g_ortho, ok_ortho = gradient_magnitude(luminance, np.isfinite(luminance), sigma_px)
    half, reach = int(round(cfg.tile_m / 2 / grid.spacing)), int(np.ceil(cfg.search_m / grid.spacing))
    step = max(1, int(round(cfg.step_m / grid.spacing)))
    rows, cols = grid.shape
    out = []
    for ci in range(half + reach, rows - half - reach, step):
        for cj in range(half + reach, cols - half - reach, step):
            win = (slice(ci - half, ci + half + 1), slice(cj - half, cj + half + 1))
            coverage = float(ok_lidar[win].mean())
            centre = np.array([grid.x0 + cj * grid.spacing, grid.y0 + ci * grid.spacing])
            if coverage < cfg.min_coverage:
                continue
            big = (slice(ci - half - reach, ci + half + reach + 1), slice(cj - half - reach, cj + half + reach + 1))
            ncc = masked_ncc(g_lidar[win], ok_lidar[win], g_ortho[big], ok_ortho[big])
            out.append(_peak(ncc, reach, centre, coverage, grid.spacing, cfg))
    return out


def _peak(
    ncc: np.ndarray, reach: int, centre: np.ndarray, coverage: float, cell: float, cfg: OrthophotoConfig
) -> TileShift:
    none = np.zeros(2)
    if not np.isfinite(ncc).any():
        return TileShift(centre, none, np.zeros((2, 2)), np.nan, np.nan, coverage, False, "no orthophoto")
    filled = np.nan_to_num(ncc, nan=-1.0)
    a, b = np.unravel_index(np.argmax(filled), filled.shape)
    peak = float(filled[a, b])
    rr, cc = np.meshgrid(np.arange(filled.shape[0]), np.arange(filled.shape[1]), indexing="ij")
    far = np.hypot(rr - a, cc - b) * cell > cfg.separation_m
    margin = peak - float(filled[far].max()) if far.any() else 0.0
    if not (0 < a < filled.shape[0] - 1 and 0 < b < filled.shape[1] - 1):
        return TileShift(centre, none, np.zeros((2, 2)), peak, margin, coverage, False, "peak at the search's edge")
    # quadratic fit over the 3x3 around the peak: f = c + g.u + u'Hu/2 in cells (u = (row, col))
    patch = filled[a - 1 : a + 2, b - 1 : b + 2]
    g = np.array([(patch[2, 1] - patch[0, 1]) / 2, (patch[1, 2] - patch[1, 0]) / 2])
    H = np.array(
        [
            [patch[2, 1] - 2 * patch[1, 1] + patch[0, 1], (patch[2, 2] - patch[2, 0] - patch[0, 2] + patch[0, 0]) / 4],
            [0.0, patch[1, 2] - 2 * patch[1, 1] + patch[1, 0]],
        ]
    )
    H[1, 0] = H[0, 1]
    w, V = np.linalg.eigh(-H)
    w = np.maximum(w, 1e-6)
    u = np.clip(V @ ((V.T @ g) / w), -1.0, 1.0)  # Newton step from the integer peak
    offset_rc = np.array([a, b]) + u - reach  # (row, col) = (y, x) shift in cells
    shift = np.array([offset_rc[1], offset_rc[0]]) * cell
    info_rc = V @ np.diag(w) @ V.T / cell**2
    information = info_rc[::-1, ::-1]  # (x, y) order
    if peak < cfg.min_peak:
        return TileShift(centre, shift, information, peak, margin, coverage, False, f"peak {peak:.2f} < {cfg.min_peak}")
    if margin < cfg.min_margin:
        return TileShift(centre, shift, information, peak, margin, coverage, False, "ambiguous: a second peak")
    return TileShift(centre, shift, information, peak, margin, coverage, True, "")


def shift_field(
    tiles: list[TileShift], extent: tuple[float, float, float, float], cfg: OrthophotoConfig
) -> tuple[DisplacementField, list[TileShift]]:
    """The warp of the orthophoto into the drives' frame, a -> a + d(a), on a regular grid over
    ``extent`` (local xmin, ymin, xmax, ymax): at each node the kernel-weighted mean of the accepted
    tiles' shifts, each weighted by its peak's information (so a tile that fixes only the offset
    across a road adds nothing along it), with the weighted mean of all of them as a weak prior
    where no tile is near. A tile the field of the others contradicts (an outlier of the weighted
    residuals, robust scale) is dropped and the field solved again. Returns the field and the
    tiles with the dropped ones marked."""
    tiles = list(tiles)
    for _ in range(cfg.outlier_passes + 1):
        good = [i for i, t in enumerate(tiles) if t.accepted]
        if not good:
            raise GeoalignError("no orthophoto window matched the drives' ground returns")
        C = np.array([tiles[i].centre for i in good])
        S = np.array([-tiles[i].shift for i in good])  # the warp moves the orthophoto back
        W = np.array([tiles[i].information for i in good])
        field = _weighted_field(C, S, W, extent, cfg)
        r = S - field.displacement(C)[:, :2]
        z2 = np.einsum("ki,kij,kj->k", r, W, r)
        scale = np.median(z2) / 1.386  # the median of chi-square with 2 dof
        out = z2 > cfg.outlier_chi2 * max(scale, 1e-12)
        if not out.any():
            break
        for i in np.asarray(good)[out]:
            tiles[i] = dataclasses.replace(tiles[i], accepted=False, reason="contradicted by its neighbours")
    return field, tiles


def _weighted_field(
    C: np.ndarray, S: np.ndarray, W: np.ndarray, extent: tuple[float, float, float, float], cfg: OrthophotoConfig
) -> DisplacementField:
    # a direction no window measures (every road one way) gets a trace's thousandth, so that the
    # solves stay regular and the field there is the weighted mean of the others
    total_W = W.sum(axis=0)
    total_W = total_W + 1e-3 * np.trace(total_W) * np.eye(2)
    global_d = np.linalg.solve(total_W, np.einsum("kij,kj->i", W, S))
    prior = 1e-3 * total_W / len(C)  # a thousandth of one average tile
    x0, y0, x1, y1 = extent
    s = cfg.field_spacing_m
    xs, ys = np.arange(x0, x1 + s, s), np.arange(y0, y1 + s, s)
    gx, gy = np.meshgrid(xs, ys)
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    d2 = ((nodes[:, None, :] - C[None, :, :]) ** 2).sum(-1)
    k = np.exp(-0.5 * d2 / cfg.field_reach_m**2)  # (nodes, tiles)
    A = np.einsum("nk,kij->nij", k, W) + prior
    b = np.einsum("nk,kij,kj->ni", k, W, S) + prior @ global_d
    d = np.linalg.solve(A, b[..., None])[..., 0]
    bands = np.zeros((3, len(ys), len(xs)))
    bands[0], bands[1] = d[:, 0].reshape(gx.shape), d[:, 1].reshape(gx.shape)
    return DisplacementField(float(xs[0]), float(ys[0]), s, bands)


def working_grid(rgb: Raster, around: np.ndarray, cfg: OrthophotoConfig) -> FieldGrid:
    """The grid over the drives' positions ``around`` (N,2 local) plus a window and the search."""
    # finer than the orthophoto: the LiDAR resolves the paint that its pixels blur
    cell = cfg.cell_m if cfg.cell_m > 0 else max(min(rgb.resolution) / 2, 0.2)
    return FieldGrid.covering(around, cfg.tile_m + cfg.search_m, cell)


@dataclass(frozen=True)
class OrthophotoAlignment:
    """The orthophoto's warp into the poses' frame (None where no window matched: the labels then
    keep the orthophoto as delivered), the windows behind it, and how far it moved the orthophoto
    where the drives went."""

    field: DisplacementField | None
    tiles: list[TileShift]
    at_poses: np.ndarray  # (N,2) the field's displacement at the poses (empty without a field)
    reason: str = ""
    # what the windows measured on top of the start warp (the field itself without a start)
    own: DisplacementField | None = None

    def report(self) -> dict[str, Any]:
        accepted = [t for t in self.tiles if t.accepted]
        out: dict[str, Any] = {
            "orthophoto_aligned": self.field is not None,
            "orthophoto_windows": len(self.tiles),
            "orthophoto_windows_accepted": len(accepted),
        }
        if self.field is None:
            return {**out, "orthophoto_reason": self.reason}
        own = self.own or self.field
        fitted = own.displacement(np.array([t.centre for t in accepted]))[:, :2]
        misfit = np.array([-t.shift for t in accepted]) - fitted
        return {
            **out,
            "orthophoto_shift_rms_m": float(np.sqrt(np.mean(np.sum(self.at_poses**2, axis=1)))),
            "orthophoto_shift_max_m": float(np.max(np.hypot(*self.at_poses.T))),
            "orthophoto_window_misfit_rms_m": float(np.sqrt(np.mean(np.sum(misfit**2, axis=1)))),
        }


def align_orthophoto(
    store: DatasetStore,
    poses: Mapping[str, tuple[np.ndarray, np.ndarray]],
    cfg: OrthophotoConfig | None = None,
    progress: Progress | None = None,
    start: DisplacementField | None = None,
) -> OrthophotoAlignment:
    """The warp that moves the store's orthophoto into the frame of ``poses`` ({run: (t, T)}).
    ``start``: a warp it is known to need already (map-to-vehicle's DSM warp: the orthophoto's
    misregistration is partly the DSM's); the windows then measure what is left, and the result
    is the two composed."""
    cfg = cfg or OrthophotoConfig()
    rgb, origin = store.read_rgb(), np.asarray(store.origin, dtype=np.float64)
    around = np.vstack([T[:, :2, 3] for _, T in poses.values()])
    grid = working_grid(rgb, around, cfg)
    intensity, counts = ground_intensity(store, poses, grid, cfg, progress)
    tiles = tile_shifts(intensity, counts, luminance_on(rgb, grid, origin, start), grid, cfg)
    xmin, ymin, xmax, ymax = rgb.bounds()
    extent = (xmin - origin[0], ymin - origin[1], xmax - origin[0], ymax - origin[1])
    try:
        own, tiles = shift_field(tiles, extent, cfg)
    except GeoalignError as exc:  # no road marking matched: say so, keep the orthophoto as it is
        return OrthophotoAlignment(None, tiles, np.zeros((0, 2)), str(exc))
    field = own if start is None else composed(start, own)
    return OrthophotoAlignment(field, tiles, field.displacement(around)[:, :2], own=own)


def composed(first: DisplacementField, then: DisplacementField) -> DisplacementField:
    """a -> a + d1(a) -> (a + d1(a)) + d2(a + d1(a)), on ``first``'s grid."""
    xs, ys = first.grid_xy()
    gx, gy = np.meshgrid(xs, ys)
    a = np.column_stack([gx.ravel(), gy.ravel()])
    d1 = first.displacement(a)
    d2 = then.displacement(a + d1[:, :2])
    d = (d1 + d2).T.reshape(3, *gx.shape)
    return DisplacementField(first.x0, first.y0, first.spacing, d)


def write_orthophoto_alignment(store: DatasetStore, alignment: OrthophotoAlignment, folder: Path) -> None:
    """``rgb.tif`` (the orthophoto warped; only where a field was found), ``orthophoto_shift.tif``,
    ``orthophoto_windows.parquet`` and ``orthophoto.png`` into ``folder``."""
    write_table(folder / WINDOWS, window_table(alignment.tiles))
    if alignment.field is None:
        return
    rgb, origin = store.read_rgb(), np.asarray(store.origin, dtype=np.float64)
    write_raster(folder / ALIGNED_RGB, warp_raster(rgb, alignment.field, origin, add_dz=False))
    write_raster(folder / SHIFT, field_raster(alignment.field, origin, rgb.crs))
    draw_orthophoto_alignment(alignment, folder / FIGURE)


def window_table(tiles: list[TileShift]) -> dict[str, np.ndarray]:
    c = np.array([t.centre for t in tiles]).reshape(-1, 2)
    d = np.array([t.shift for t in tiles]).reshape(-1, 2)
    return {
        "x": c[:, 0],
        "y": c[:, 1],
        "shift_x_m": d[:, 0],
        "shift_y_m": d[:, 1],
        "peak_ncc": np.array([t.peak for t in tiles], dtype=np.float64),
        "margin": np.array([t.margin for t in tiles], dtype=np.float64),
        "coverage": np.array([t.coverage for t in tiles], dtype=np.float64),
        "accepted": np.array([t.accepted for t in tiles], dtype=bool),
        "reason": np.array([t.reason for t in tiles], dtype=object),
    }


def draw_orthophoto_alignment(alignment: OrthophotoAlignment, out: Path) -> None:
    """The windows' corrections (accepted in colour, unused grey) over the field's magnitude."""
    assert alignment.field is not None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(11, 8))
    f = alignment.field
    xs, ys = f.grid_xy()
    im = ax.imshow(
        np.hypot(f.d[0], f.d[1]),
        origin="lower",
        extent=[xs[0], xs[-1], ys[0], ys[-1]],
        cmap="Greys",
        alpha=0.6,
    )
    fig.colorbar(im, ax=ax, label="warp of the orthophoto (m)")
    ok = np.array([t.accepted for t in alignment.tiles], dtype=bool)
    c = np.array([t.centre for t in alignment.tiles]).reshape(-1, 2)
    d = -np.array([t.shift for t in alignment.tiles]).reshape(-1, 2)
    # arrows as long as the windows are apart at the largest correction, so that they do not cross
    spacing = float(np.min(np.diff(np.unique(c[:, 0])))) if len(np.unique(c[:, 0])) > 1 else 10.0
    gain = spacing / max(float(np.hypot(*d[ok].T).max()) if ok.any() else 1.0, 1e-3)
    if ok.any():
        q = ax.quiver(
            *c[ok].T, *d[ok].T, np.hypot(*d[ok].T), angles="xy", scale_units="xy", scale=1 / gain, width=0.004
        )
        fig.colorbar(q, ax=ax, label="window's correction (m)")
    ax.plot(c[~ok, 0], c[~ok, 1], ".", color="0.6", ms=3, label="window not used")
    ax.set_aspect("equal")
    ax.set_title(f"orthophoto onto the drives: {int(ok.sum())}/{len(ok)} windows used, arrows x{gain:.0f}")
    ax.legend(loc="lower right")
    save_png(fig, out)


def read_aligned_orthophoto(folder: Path) -> Raster | None:
    """The aligned orthophoto a stage wrote into ``folder``, or None."""
    path = folder / ALIGNED_RGB
    return read_raster(path) if path.is_file() else None
