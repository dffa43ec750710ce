"""The smooth misregistration field of the aerial products.

The aerial data depicts the world point ``p`` at the map position ``E(p) = p + d(p)``, with
``d = (dx, dy, dz)`` a smooth field: a constant offset, a small rigid rotation about the area
centre, and a random part with a Gaussian correlation of length ``correlation_length_m``.
The correct label of a vehicle at ``T_world_vehicle`` is ``T_map_vehicle = E(x) ∘ T_world_vehicle``,
where ``E(x)`` is the local rigid transform of the field at the vehicle position ``x``.
``add_datum_and_seams`` adds a constant datum shift and the seams of aerial tiles and flight
strips (seams.py) on top.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from geoalign.config import MisregistrationConfig
from geoalign.displacement import DisplacementField
from geoalign.sim.seams import SeamedField, make_piecewise_offsets


def smooth_random_field(shape: tuple[int, int], spacing: float, length: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std random field with Gaussian correlation of length ``length`` metres."""
    noise = rng.standard_normal(shape)
    f = gaussian_filter(noise, sigma=length / spacing / np.sqrt(2), mode="wrap")
    return (f - f.mean()) / max(f.std(), 1e-12)


def make_misregistration(
    bounds: tuple[float, float, float, float], cfg: MisregistrationConfig, rng: np.random.Generator
) -> tuple[DisplacementField, DisplacementField]:
    """The DSM field and the RGB field (the DSM's plus RGB's own extra field), over ``bounds``."""
    xmin, ymin, xmax, ymax = bounds
    s = cfg.grid_spacing_m
    # pad so the correlation is not cut at the edges (the filter wraps)
    pad = int(np.ceil(2 * cfg.correlation_length_m / s))
    w = int(np.ceil((xmax - xmin) / s)) + 1
    h = int(np.ceil((ymax - ymin) / s)) + 1
    x0, y0 = xmin, ymin

    def field(sigma: float) -> np.ndarray:
        big = smooth_random_field((h + 2 * pad, w + 2 * pad), s, cfg.correlation_length_m, rng)
        return sigma * big[pad : pad + h, pad : pad + w]

    gx, gy = np.meshgrid(x0 + s * np.arange(w), y0 + s * np.arange(h))
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    th = np.deg2rad(cfg.rotation_deg)
    rot_dx = (np.cos(th) - 1) * (gx - cx) - np.sin(th) * (gy - cy)
    rot_dy = np.sin(th) * (gx - cx) + (np.cos(th) - 1) * (gy - cy)
    dsm = np.stack(
        [
            cfg.offset_m[0] + rot_dx + field(cfg.field_sigma_m),
            cfg.offset_m[1] + rot_dy + field(cfg.field_sigma_m),
            cfg.vertical_offset_m + field(cfg.vertical_sigma_m),
        ]
    )
    extra = np.stack(
        [
            cfg.rgb_extra_offset_m[0] + field(cfg.rgb_extra_sigma_m),
            cfg.rgb_extra_offset_m[1] + field(cfg.rgb_extra_sigma_m),
            np.zeros((h, w)),
        ]
    )
    return DisplacementField(x0, y0, s, dsm), DisplacementField(x0, y0, s, dsm + extra)


def datum_shift(cfg: MisregistrationConfig, rng: np.random.Generator) -> np.ndarray:
    """The constant (dx, dy, dz) datum shift: the fixed part plus a random-direction horizontal
    part whose size is uniform in ``datum_shift_random_m`` (no draws when that range is 0)."""
    shift = np.asarray(cfg.datum_shift_m, dtype=np.float64).copy()
    lo, hi = cfg.datum_shift_random_m
    if hi > 0:
        size, angle = rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * np.pi)
        shift[:2] += size * np.array([np.cos(angle), np.sin(angle)])
    return shift


def add_datum_and_seams(
    fields: tuple[DisplacementField, DisplacementField],
    cfg: MisregistrationConfig,
    origin_en: tuple[float, float],
    rng: np.random.Generator,
) -> tuple[DisplacementField, DisplacementField]:
    """The DSM and RGB fields with the datum shift added to both and the tile and strip seams laid
    over both (the orthophoto is cut into the same tiles). Unchanged objects without these knobs."""
    shift = datum_shift(cfg, rng)
    dsm, rgb = fields
    if np.any(shift != 0):
        dsm = DisplacementField(dsm.x0, dsm.y0, dsm.spacing, dsm.d + shift[:, None, None])
        rgb = DisplacementField(rgb.x0, rgb.y0, rgb.spacing, rgb.d + shift[:, None, None])
    xs, ys = dsm.grid_xy()
    pieces = make_piecewise_offsets((xs[0], ys[0], xs[-1], ys[-1]), origin_en, cfg, rng)
    if pieces is None:
        return dsm, rgb
    return SeamedField.of(dsm, pieces), SeamedField.of(rgb, pieces)
