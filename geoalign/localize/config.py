"""Configuration of the learned localizer: grid, search window, network widths, training.

``LocalizerConfig`` is frozen; presets ``tiny`` (tests), ``demo`` (2 CPU cores, minutes) and
``city`` (GPU, the reference's 0.2 m grid) list only the fields that differ from its defaults, in
``geoalign/presets/localizer_<name>.yaml``.
Derived sizes (pixels, yaw candidates) are properties, so a config never disagrees with itself.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
import yaml

from geoalign.config import from_dict
from geoalign.errors import GeoalignError

MODALITIES = ("rgb", "dsm", "rgb+dsm")


@dataclass(frozen=True)
class LocalizerConfig:
    # --- samples -------------------------------------------------------------------------------
    grid_m: float = 0.4  # cell size of the online raster, the aerial patch and the embeddings
    extent_m: float = 51.2  # side of the square online raster, centred on the vehicle
    search_m: float = 2.0  # half-width of the x/y search window (the cost volume)
    yaw_range_deg: float = 4.0  # yaw candidates span [-range, +range]
    yaw_candidates: int = 9
    spins: int = 5  # spins accumulated into one online raster ...
    window_s: float = 0.5  # ... taken from the last window_s seconds
    height_range_m: tuple[float, float] = (-3.0, 12.0)  # online heights are clipped to this
    dsm_range_m: tuple[float, float] = (-3.0, 24.0)  # DSM heights above the vehicle, clipped
    height_scale_m: float = 4.0  # heights are divided by this before entering a network
    max_nodata_fraction: float = 0.25  # more missing DSM in a patch than this is an error
    sample_stride: int = 2  # use every n-th spin as a sample
    perturb_xy_m: float = 1.0  # training/evaluation prior: uniform within +-this ...
    perturb_yaw_deg: float = 3.0  # ... and +-this
    # training items mirrored left-right (y -> -y in the vehicle and prior frames: both inputs'
    # columns reversed, the target's y and yaw negated) with this probability, and turned by 180°
    # (x, y -> -x, -y: rows and columns reversed, the target's x and y negated) with the other: a
    # mirrored or turned street is another plausible street, so one world's look goes further
    # (docs/notes/localizer.md)
    mirror_probability: float = 0.0
    turn_probability: float = 0.0
    # --- model ---------------------------------------------------------------------------------
    widths: tuple[int, ...] = (8, 16, 32)  # U-Net widths per level (len - 1 downsamplings)
    embed_dim: int = 8  # D: channels of both embeddings
    correlation: str = "auto"  # "fft", "conv" or "auto": FFT to train, conv2d to infer (bench measures)
    # yaw candidates by "rotated" templates (one x-y correlation each) or by the "polar"
    # representation (one circular correlation on rings; polar.py); docs/localizer.md compares them
    yaw_representation: str = "rotated"
    polar_min_radius_m: float = 2.0  # rings start here: the innermost few cells say nothing about yaw
    # --- loss ----------------------------------------------------------------------------------
    alpha_xy: float = 0.04  # weight of |sigma - sigma_hat| for x and y (loss in metres)
    alpha_yaw: float = 0.2  # weight of |sigma - sigma_hat| for yaw (loss in degrees)
    sigma_floor_px: float = 0.5  # sigma_hat >= this many cells (x, y) ...
    sigma_floor_yaw_steps: float = 0.5  # ... and this many yaw steps
    # what sigma_hat is: "labels" (the label's sigma, floored: the reference's loss) or "error"
    # (the model's own error, 1.4826 |mu - mu_hat| without gradient, floored: sigma then learns
    # where the model is wrong; the L1 optimum is the error's Gaussian-equivalent sigma). The
    # demo preset uses "error" (better on three demo worlds, docs/tracking.md); on the tiny
    # preset it trained a worse mean (600 steps: 0.80 m against 0.62 m, prior 0.83 m)
    sigma_target: str = "labels"
    # --- training ------------------------------------------------------------------------------
    lr: float = 2e-3
    weight_decay: float = 1e-4
    steps: int = 1200
    batch: int = 8
    seed: int = 0
    val_every: int = 200
    val_samples: int = 64
    val_fraction: float = 0.1  # of the training-region samples, in blocks along each run
    checkpoint_every: int = 200
    workers: int = 1  # DataLoader worker processes (0: load in the training process)
    # torch CPU threads while training/evaluating (0: torch's default). One, because on a
    # shared 2-core machine a second OpenMP thread that loses its core stalls every op (measured
    # 4x slower steps, 70x on tiny tensors; see docs/localizer.md).
    cpu_threads: int = 1

    def __post_init__(self) -> None:
        problems = _problems(self)
        if problems:
            raise GeoalignError("invalid localizer config: " + "; ".join(problems))

    @property
    def raster_px(self) -> int:
        """Side of the online raster in cells."""
        return round(self.extent_m / self.grid_m)

    @property
    def search_px(self) -> int:
        """Half-width s of the search window in cells: shifts -s..s."""
        return math.ceil(self.search_m / self.grid_m - 1e-9)

    @property
    def patch_px(self) -> int:
        """Side of the aerial patch: the raster plus the search window on each side."""
        return self.raster_px + 2 * self.search_px

    @property
    def yaw_step_rad(self) -> float:
        if self.yaw_candidates == 1:
            return 0.0
        return math.radians(2 * self.yaw_range_deg) / (self.yaw_candidates - 1)

    def yaws_rad(self) -> np.ndarray:
        """The yaw candidates, radians, ascending, symmetric about 0."""
        return np.linspace(-1, 1, self.yaw_candidates) * math.radians(self.yaw_range_deg)

    def sigma_floor(self) -> np.ndarray:
        """Lower bound of the target sigma (x m, y m, yaw rad)."""
        yaw = self.sigma_floor_yaw_steps * self.yaw_step_rad
        xy = self.sigma_floor_px * self.grid_m
        return np.array([xy, xy, yaw])

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @staticmethod
    def from_dict(data: dict[str, Any]) -> LocalizerConfig:
        """Over the defaults, as every stage config: unknown keys and values of the wrong kind
        are errors naming the key (``geoalign.config.from_dict``)."""
        return from_dict(LocalizerConfig, data, "localizer")

    def sample_key(self) -> str:
        """Digest of the fields that shape an online raster (the cache key)."""
        fields = ("grid_m", "extent_m", "spins", "window_s", "height_range_m", "sample_stride")
        text = json.dumps({k: self.to_dict()[k] for k in fields}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def _problems(c: LocalizerConfig) -> list[str]:
    p = []
    if c.grid_m <= 0 or c.extent_m <= 2 * c.grid_m:
        p.append(f"grid_m ({c.grid_m}) must be > 0 and extent_m ({c.extent_m}) several cells")
    if c.search_m <= 0:
        p.append("search_m must be > 0")
    if c.yaw_candidates < 1 or c.yaw_range_deg < 0:
        p.append("yaw_candidates must be >= 1 and yaw_range_deg >= 0")
    if c.perturb_xy_m >= c.search_m:
        p.append(f"perturb_xy_m ({c.perturb_xy_m}) must be inside the search window ({c.search_m})")
    if c.yaw_candidates > 1 and c.perturb_yaw_deg > c.yaw_range_deg:
        p.append(f"perturb_yaw_deg ({c.perturb_yaw_deg}) exceeds yaw_range_deg ({c.yaw_range_deg})")
    for name in ("mirror_probability", "turn_probability"):
        if not 0.0 <= getattr(c, name) <= 1.0:
            p.append(f"{name} ({getattr(c, name)}) must lie in [0, 1]")
    if c.correlation not in ("auto", "fft", "conv"):
        p.append(f"correlation must be 'auto', 'fft' or 'conv', got {c.correlation!r}")
    if c.sigma_target not in ("labels", "error"):
        p.append(f"sigma_target must be 'labels' or 'error', got {c.sigma_target!r}")
    if c.yaw_representation not in ("rotated", "polar"):
        p.append(f"yaw_representation must be 'rotated' or 'polar', got {c.yaw_representation!r}")
    elif c.yaw_representation == "polar":
        p += _polar_problems(c)
    if not c.widths or min(c.widths) < 1 or c.embed_dim < 1:
        p.append("widths and embed_dim must be positive")
    if c.spins < 1 or c.window_s <= 0 or c.sample_stride < 1:
        p.append("spins, window_s and sample_stride must be positive")
    if c.steps < 0 or c.batch < 1 or c.lr <= 0:
        p.append("steps >= 0, batch >= 1 and lr > 0 required")
    return p


def angular_bins(yaw_step_rad: float) -> int:
    """Angular bins per turn of the polar yaw representation: every yaw candidate a whole number
    of bins, so the step must divide 360°."""
    if yaw_step_rad <= 0:
        raise GeoalignError("the polar yaw representation needs at least 2 yaw candidates")
    m = round(2 * math.pi / yaw_step_rad)
    if abs(m * yaw_step_rad - 2 * math.pi) > 1e-6 * m:
        raise GeoalignError(
            f"polar yaw: the yaw step {math.degrees(yaw_step_rad):.4f}° (2·yaw_range_deg / "
            f"(yaw_candidates - 1)) must divide 360°"
        )
    return m


def _polar_problems(c: LocalizerConfig) -> list[str]:
    if c.yaw_candidates < 2 or c.yaw_range_deg <= 0:
        return ["the polar yaw representation needs yaw_candidates >= 2 and yaw_range_deg > 0"]
    try:
        angular_bins(c.yaw_step_rad)
    except GeoalignError as exc:
        return [str(exc)]
    if not 0 <= c.polar_min_radius_m < c.extent_m / 2 - 2 * c.grid_m:
        return [f"polar_min_radius_m ({c.polar_min_radius_m}) must leave rings inside the raster"]
    return []


PRESETS = ("tiny", "demo", "city")  # geoalign/presets/localizer_<name>.yaml


def localizer_preset(name: str, **overrides: Any) -> LocalizerConfig:
    """The preset ``name`` (tiny, demo, city) with optional field overrides."""
    if name not in PRESETS:
        raise GeoalignError(f"unknown localizer preset {name!r}; choose one of {', '.join(PRESETS)}")
    text = resources.files("geoalign.presets").joinpath(f"localizer_{name}.yaml").read_text()
    return LocalizerConfig.from_dict({**(yaml.safe_load(text) or {}), **overrides})


def check_modality(modality: str) -> str:
    if modality not in MODALITIES:
        raise GeoalignError(f"unknown modality {modality!r}; choose one of {', '.join(MODALITIES)}")
    return modality
