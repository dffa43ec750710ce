"""Seams in the misregistration: constant offsets per aerial tile and per flight strip.

Real aerial products are made tile by tile from flight strips, each strip and tile carrying its
own small error; the misregistration then jumps at tile edges and strip edges. Tiles and strips
are areas of the *map* (a tile is what the file covers, a strip what one pass delivered after
its overlap was trimmed), so the map position ``q`` decides which offset applies: the map shows
at ``q`` the world point ``p`` with ``q = p + d_smooth(p) + o(q)``. No map position is left
empty and none is shown twice; features within |o| of a seam are cut or repeated, as in real
mosaics.

``SeamedField`` is a ``DisplacementField`` (its ``d`` is the total on the grid nodes, so a reader
of the stored raster alone sees the seams, smeared over one grid cell) whose ``displacement`` and
``invert`` are exact: the smooth part bilinear, the offsets piecewise constant. Its local rotation
is the smooth part's: an offset moves, it does not rotate. The truth of a pose within |o| of a
seam is ambiguous (two tiles show it); ``displacement`` takes the tile that shows ``p + d(p)``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from geoalign.config import MisregistrationConfig
from geoalign.displacement import DisplacementField


@dataclass(frozen=True)
class PiecewiseOffsets:
    """Offsets (dx, dy, dz) constant over map tiles and over map strips, summed; local map frame."""

    tile_x0: float  # a tile corner (local map frame); tiles are tile_size squares from it
    tile_y0: float
    tile_size: float  # 0: no tiles
    tile_offsets: np.ndarray  # (rows, cols, 3), row i holds y in [y0 + i s, y0 + (i+1) s)
    strip_normal: tuple[float, float]  # unit vector across the strips
    strip_c0: float  # strip j covers c = q . normal in [c0 + j w, c0 + (j+1) w)
    strip_width: float  # 0: no strips
    strip_offsets: np.ndarray  # (n_strips, 3)

    def tile_index(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rows, cols = self.tile_offsets.shape[:2]
        i = np.clip(np.floor((q[:, 1] - self.tile_y0) / self.tile_size).astype(np.int64), 0, rows - 1)
        j = np.clip(np.floor((q[:, 0] - self.tile_x0) / self.tile_size).astype(np.int64), 0, cols - 1)
        return i, j

    def strip_index(self, q: np.ndarray) -> np.ndarray:
        c = q @ np.asarray(self.strip_normal)
        n = len(self.strip_offsets)
        return np.clip(np.floor((c - self.strip_c0) / self.strip_width).astype(np.int64), 0, n - 1)

    def at(self, q: np.ndarray) -> np.ndarray:
        """(N,3) offset of the map positions ``q`` (N,2)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        out = np.zeros((len(q), 3))
        if self.tile_size > 0:
            out += self.tile_offsets[self.tile_index(q)]
        if self.strip_width > 0:
            out += self.strip_offsets[self.strip_index(q)]
        return out

    def to_json(self) -> str:
        return json.dumps(
            {
                "tile_x0": self.tile_x0,
                "tile_y0": self.tile_y0,
                "tile_size": self.tile_size,
                "tile_offsets": self.tile_offsets.tolist(),
                "strip_normal": list(self.strip_normal),
                "strip_c0": self.strip_c0,
                "strip_width": self.strip_width,
                "strip_offsets": self.strip_offsets.tolist(),
            },
            indent=1,
        )

    @staticmethod
    def from_json(text: str) -> PiecewiseOffsets:
        o = json.loads(text)
        return PiecewiseOffsets(
            float(o["tile_x0"]),
            float(o["tile_y0"]),
            float(o["tile_size"]),
            np.asarray(o["tile_offsets"], dtype=np.float64),
            (float(o["strip_normal"][0]), float(o["strip_normal"][1])),
            float(o["strip_c0"]),
            float(o["strip_width"]),
            np.asarray(o["strip_offsets"], dtype=np.float64),
        )


def _random_offsets(n: int, size: tuple[float, float], sigma_z: float, rng: np.random.Generator) -> np.ndarray:
    r = rng.uniform(size[0], size[1], n)
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), sigma_z * rng.standard_normal(n)])


def make_piecewise_offsets(
    bounds: tuple[float, float, float, float],
    origin_en: tuple[float, float],
    cfg: MisregistrationConfig,
    rng: np.random.Generator,
) -> PiecewiseOffsets | None:
    """The tiles and strips of ``cfg`` over ``bounds`` (local map frame), or None without seams.

    Tiles lie on the map CRS's grid (multiples of the tile size in absolute coordinates, as
    delivered tiles do); strips start at a random phase."""
    if cfg.tile_size_m <= 0 and cfg.strip_width_m <= 0:
        return None
    xmin, ymin, xmax, ymax = bounds
    tile_x0 = tile_y0 = 0.0
    tiles = np.zeros((1, 1, 3))
    if cfg.tile_size_m > 0:
        s = cfg.tile_size_m
        tile_x0 = np.floor((origin_en[0] + xmin) / s) * s - origin_en[0]
        tile_y0 = np.floor((origin_en[1] + ymin) / s) * s - origin_en[1]
        rows, cols = int(np.ceil((ymax - tile_y0) / s)), int(np.ceil((xmax - tile_x0) / s))
        tiles = _random_offsets(rows * cols, cfg.tile_offset_m, cfg.seam_offset_sigma_z_m, rng).reshape(rows, cols, 3)
    az = np.deg2rad(cfg.strip_azimuth_deg)
    normal = (float(np.cos(az)), float(-np.sin(az)))  # across the flight direction (sin az, cos az)
    c0, strips = 0.0, np.zeros((1, 3))
    if cfg.strip_width_m > 0:
        w = cfg.strip_width_m
        corners = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]]) @ np.asarray(normal)
        c0 = float(corners.min() - rng.uniform(0.0, w))
        n = int(np.ceil((corners.max() - c0) / w))
        strips = _random_offsets(n, cfg.strip_offset_m, cfg.seam_offset_sigma_z_m, rng)
    return PiecewiseOffsets(
        float(tile_x0), float(tile_y0), float(cfg.tile_size_m), tiles, normal, c0, float(cfg.strip_width_m), strips
    )


@dataclass(frozen=True)
class SeamedField(DisplacementField):
    """A smooth field (``smooth``) plus map-frame piecewise offsets (``pieces``); see the module."""

    smooth: DisplacementField | None = None
    pieces: PiecewiseOffsets | None = None

    @staticmethod
    def of(smooth: DisplacementField, pieces: PiecewiseOffsets) -> SeamedField:
        gx, gy = smooth.grid_xy()
        xx, yy = np.meshgrid(gx, gy)
        nodes = np.column_stack([xx.ravel(), yy.ravel()])
        field = SeamedField(smooth.x0, smooth.y0, smooth.spacing, smooth.d, smooth, pieces)
        total = field.displacement(nodes).T.reshape(smooth.d.shape)
        return SeamedField(smooth.x0, smooth.y0, smooth.spacing, total, smooth, pieces)

    def _parts(self) -> tuple[DisplacementField, PiecewiseOffsets]:
        assert self.smooth is not None and self.pieces is not None  # built by ``of`` only
        return self.smooth, self.pieces

    def displacement(self, xy: np.ndarray) -> np.ndarray:
        smooth, pieces = self._parts()
        xy = np.atleast_2d(xy)
        d = smooth.displacement(xy)
        q = xy + d[:, :2]
        o = pieces.at(q)
        o = pieces.at(q + o[:, :2])  # the tile that shows p: q = p + d(p) + o(q), once refined
        return d + o

    def invert(self, xy_to: np.ndarray, iterations: int = 6) -> np.ndarray:
        smooth, pieces = self._parts()
        xy_to = np.atleast_2d(np.asarray(xy_to, dtype=np.float64))
        return smooth.invert(xy_to - pieces.at(xy_to)[:, :2], iterations)

    def local_yaw(self, xy: np.ndarray, h: float = 2.0) -> np.ndarray:
        return self._parts()[0].local_yaw(xy, h)

    def with_smooth(self, smooth: DisplacementField) -> SeamedField:
        """The same seams over another smooth part (the RGB's field is the DSM's plus its own)."""
        return SeamedField.of(smooth, self._parts()[1])
