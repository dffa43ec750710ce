"""The smooth misregistration field of the aerial products (DESIGN §4, §6).

The aerial data depicts the world point ``p`` at the map position ``E(p) = p + d(p)``, with
``d = (dx, dy, dz)`` a smooth field: a constant offset, a small rigid rotation about the area
centre, and a random part with a Gaussian correlation of length ``correlation_length_m``.
The correct label of a vehicle at ``T_world_vehicle`` is ``T_map_vehicle = E(x) ∘ T_world_vehicle``,
where ``E(x)`` is the local rigid transform of the field at the vehicle position ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from geoalign.config import MisregistrationConfig


@dataclass(frozen=True)
class MisregistrationField:
    x0: float  # world x of grid column 0
    y0: float  # world y of grid row 0 (rows go up in y)
    spacing: float
    d: np.ndarray  # (3, H, W) float64: dx, dy, dz at the grid nodes

    def displacement(self, xy: np.ndarray) -> np.ndarray:
        """d(p) at world positions (N,2), bilinear between grid nodes, (N,3)."""
        xy = np.atleast_2d(xy)
        coords = np.stack([(xy[:, 1] - self.y0) / self.spacing, (xy[:, 0] - self.x0) / self.spacing])
        return np.stack([map_coordinates(b, coords, order=1, mode="nearest") for b in self.d], axis=1)

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """Map positions of world points (N,3): where the aerial data shows them."""
        return xyz + self.displacement(xyz[:, :2])

    def invert(self, xy_map: np.ndarray, iterations: int = 6) -> np.ndarray:
        """World xy (N,2) shown at map xy: fixed point of p = q - d(p) (|grad d| << 1 converges)."""
        p = np.array(xy_map, dtype=np.float64)
        for _ in range(iterations):
            p = xy_map - self.displacement(p)[:, :2]
        return p

    def local_yaw(self, xy: np.ndarray, h: float = 2.0) -> np.ndarray:
        """Rotation angle of the map p -> p + d(p) at world positions xy (N,2), radians."""
        ex, ey = np.array([h, 0.0]), np.array([0.0, h])
        dxdx = (self.displacement(xy + ex) - self.displacement(xy - ex))[:, :2] / (2 * h)
        dxdy = (self.displacement(xy + ey) - self.displacement(xy - ey))[:, :2] / (2 * h)
        # Jacobian J = I + grad d; its rotation part is atan2(J10 - J01, J00 + J11)
        return np.arctan2(dxdx[:, 1] - dxdy[:, 0], 2.0 + dxdx[:, 0] + dxdy[:, 1])

    def local_transform(self, xy: np.ndarray) -> np.ndarray:
        """E(x) as rigid transforms (N,4,4): rotate by the local yaw about x, then move x to E(x)."""
        xy = np.atleast_2d(xy)
        yaw = self.local_yaw(xy)
        d = self.displacement(xy)
        c, s = np.cos(yaw), np.sin(yaw)
        E = np.tile(np.eye(4), (len(xy), 1, 1))
        E[:, 0, 0], E[:, 0, 1], E[:, 1, 0], E[:, 1, 1] = c, -s, s, c
        rotated = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], 1)
        E[:, :2, 3] = xy + d[:, :2] - rotated
        E[:, 2, 3] = d[:, 2]
        return E

    def map_frame_truth(self, T_world_vehicle: np.ndarray) -> np.ndarray:
        """T_map_vehicle_true = E(x) ∘ T_world_vehicle for poses (N,4,4) (local map frame)."""
        return self.local_transform(T_world_vehicle[:, :2, 3]) @ T_world_vehicle

    def grid_xy(self) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.d.shape[1:]
        return self.x0 + self.spacing * np.arange(w), self.y0 + self.spacing * np.arange(h)


def smooth_random_field(shape: tuple[int, int], spacing: float, length: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std random field with Gaussian correlation of length ``length`` metres."""
    noise = rng.standard_normal(shape)
    f = gaussian_filter(noise, sigma=length / spacing / np.sqrt(2), mode="wrap")
    return (f - f.mean()) / max(f.std(), 1e-12)


def make_misregistration(
    bounds: tuple[float, float, float, float], cfg: MisregistrationConfig, rng: np.random.Generator
) -> tuple[MisregistrationField, MisregistrationField]:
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
        return sigma * big[pad:pad + h, pad:pad + w]

    gx, gy = np.meshgrid(x0 + s * np.arange(w), y0 + s * np.arange(h))
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    th = np.deg2rad(cfg.rotation_deg)
    rot_dx = (np.cos(th) - 1) * (gx - cx) - np.sin(th) * (gy - cy)
    rot_dy = np.sin(th) * (gx - cx) + (np.cos(th) - 1) * (gy - cy)
    dsm = np.stack([
        cfg.offset_m[0] + rot_dx + field(cfg.field_sigma_m),
        cfg.offset_m[1] + rot_dy + field(cfg.field_sigma_m),
        cfg.vertical_offset_m + field(cfg.vertical_sigma_m),
    ])
    extra = np.stack([
        cfg.rgb_extra_offset_m[0] + field(cfg.rgb_extra_sigma_m),
        cfg.rgb_extra_offset_m[1] + field(cfg.rgb_extra_sigma_m),
        np.zeros((h, w)),
    ])
    return MisregistrationField(x0, y0, s, dsm), MisregistrationField(x0, y0, s, dsm + extra)


def field_from_raster(data: np.ndarray, transform, origin_en: tuple[float, float]) -> MisregistrationField:
    """The field stored under truth/ as a north-up 3-band GeoTIFF (map CRS) back in world terms."""
    res = float(transform.a)
    h = data.shape[1]
    x0 = float(transform.c) - origin_en[0] + res / 2
    y0 = float(transform.f) - origin_en[1] - (h - 0.5) * res
    return MisregistrationField(x0, y0, res, np.asarray(data, dtype=np.float64)[:, ::-1].copy())
