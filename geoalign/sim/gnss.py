"""Post-processed GNSS measurements of a simulated drive.

Error model (docs/simulator.md, "GNSS"): a per-run first-order Gauss-Markov bias per axis, white
noise, horizontal multipath bursts where buildings block the sky, and dropouts under overpasses.
The receiver's reported sigma is optimistic: it scales the white + multipath std and ignores the
bias, the way real receivers under-report slowly varying atmospheric and orbit errors.

Axes are the ``world`` frame: x east, y north, z up. Times are float64 seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from geoalign.config import GnssConfig
from geoalign.errors import GeoalignError
from geoalign.geometry import interpolate_poses


@dataclass(frozen=True)
class GnssMeasurements:
    t: np.ndarray  # (M,) float64 seconds
    xyz_world: np.ndarray  # (M,3) measured vehicle-origin position (antenna lever arm removed)
    sigma: np.ndarray  # (M,3) receiver-reported 1-sigma per axis (optimistic, no bias)
    true_error: np.ndarray  # (M,3) measured minus truth; for tests and evaluation only
    multipath: np.ndarray  # (M,) bool, a multipath burst was active at this sample

    def __len__(self) -> int:
        return len(self.t)


def gauss_markov(n: int, dt: float, sigma: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    """A stationary first-order Gauss-Markov series of ``n`` samples spaced ``dt``.

    Exact discretisation x[k] = phi x[k-1] + sqrt(1 - phi^2) sigma w[k], phi = exp(-dt/tau), with
    x[0] drawn from the stationary N(0, sigma^2) so the series has no start-up transient.
    ``tau = inf`` gives a random constant, ``tau = 0`` white noise.
    """
    if n <= 0:
        return np.zeros(0)
    if dt <= 0 or sigma < 0 or tau < 0:
        raise GeoalignError(f"gauss_markov needs dt > 0, sigma >= 0, tau >= 0: {dt}, {sigma}, {tau}")
    phi = float(np.exp(-dt / tau)) if tau > 0 else 0.0
    drive = rng.standard_normal(n) * sigma
    drive[1:] *= np.sqrt(1.0 - phi * phi)
    # lfilter runs the AR(1) recursion in C; a Python loop would dominate long runs
    return lfilter([1.0], [1.0, -phi], drive)


def sky_mask_directions(elevation_deg: tuple[float, ...] = (15.0, 30.0, 45.0), n_azimuth: int = 12) -> np.ndarray:
    """Unit vectors (K,3), K = len(elevation_deg) * n_azimuth, world frame (x east, y north, z up).

    Elevation-major order; azimuth starts at +x and goes counter-clockwise. The fraction of these
    rays that hit the scene from the antenna is the ``sky_blocked`` input of ``simulate_gnss``.
    """
    el = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    az = 2.0 * np.pi * np.arange(n_azimuth) / n_azimuth
    el, az = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return d.reshape(-1, 3)


def _check_inputs(t: np.ndarray, T: np.ndarray, sky: np.ndarray, cover: np.ndarray) -> None:
    n = len(t)
    if n < 2 or T.shape != (n, 4, 4) or sky.shape != (n,) or cover.shape != (n,):
        raise GeoalignError(
            f"simulate_gnss: inconsistent shapes t{t.shape} T{T.shape} sky_blocked{sky.shape} under_cover{cover.shape}"
        )
    if np.any(np.diff(t) <= 0):
        raise GeoalignError("simulate_gnss: truth times must be strictly increasing")


def _sample_times(t_truth: np.ndarray, rate_hz: float) -> np.ndarray:
    if rate_hz <= 0:
        raise GeoalignError(f"GNSS rate must be positive, got {rate_hz}")
    span = t_truth[-1] - t_truth[0]
    m = int(np.floor(span * rate_hz + 1e-6)) + 1  # tolerance so a 10 Hz grid keeps its last sample
    return t_truth[0] + np.arange(m) / rate_hz


def _nearest_index(t_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    hi = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1)
    return np.where(t - t_ref[hi - 1] <= t_ref[hi] - t, hi - 1, hi)


def _burst_mask(t: np.ndarray, dt: float, blocked: np.ndarray, cfg: GnssConfig, rng: np.random.Generator) -> np.ndarray:
    """Samples inside a multipath burst: Poisson starts where blocked, uniform durations."""
    p_start = 1.0 - np.exp(-cfg.multipath_burst_rate_hz * dt)
    starts = np.flatnonzero((rng.random(len(t)) < p_start) & blocked)
    lo, hi = cfg.multipath_burst_duration_s
    ends = np.searchsorted(t, t[starts] + rng.uniform(lo, hi, len(starts)), side="left")
    # overlapping bursts merge: count open bursts with a difference array
    depth = np.zeros(len(t) + 1, dtype=np.int64)
    np.add.at(depth, starts, 1)
    np.add.at(depth, ends, -1)
    # a burst needs the reflecting buildings: it stops where the sky opens up again
    return (np.cumsum(depth[:-1]) > 0) & blocked


def simulate_gnss(
    t_truth: np.ndarray,
    T_world_vehicle: np.ndarray,
    sky_blocked: np.ndarray,
    under_cover: np.ndarray,
    cfg: GnssConfig,
    rng: np.random.Generator,
    antenna_offset_vehicle: tuple[float, float, float] = (0.0, 0.0, 1.8),
) -> GnssMeasurements:
    """GNSS fixes at ``cfg.rate_hz`` along a truth trajectory (see the module docstring)."""
    t_truth = np.asarray(t_truth, dtype=np.float64)
    T_world_vehicle = np.asarray(T_world_vehicle, dtype=np.float64)
    sky_blocked = np.asarray(sky_blocked, dtype=np.float64)
    under_cover = np.asarray(under_cover, dtype=bool)
    _check_inputs(t_truth, T_world_vehicle, sky_blocked, under_cover)

    t = _sample_times(t_truth, cfg.rate_hz)
    if len(t) == len(t_truth) and np.allclose(t, t_truth, rtol=0.0, atol=1e-6):
        t, T, sky = t_truth, T_world_vehicle, sky_blocked  # same grid: skip the slerp, keep truth exact
    else:
        T = interpolate_poses(t, t_truth, T_world_vehicle)
        sky = np.interp(t, t_truth, sky_blocked)
    sky = np.clip(sky, 0.0, 1.0)
    covered = under_cover[_nearest_index(t_truth, t)]
    dt = 1.0 / cfg.rate_hz

    # every random draw happens on the full grid, before dropouts, so a seed fixes the whole run
    tau_b = cfg.bias_time_constant_s
    bias = np.stack([gauss_markov(len(t), dt, s, tau_b, rng) for s in cfg.bias_sigma_m], axis=1)
    white = rng.standard_normal((len(t), 3)) * np.asarray(cfg.white_sigma_m)
    blocked = sky > cfg.multipath_sky_block_threshold
    burst = _burst_mask(t, dt, blocked, cfg, rng)
    mp_std = np.where(burst, cfg.multipath_sigma_m * sky, 0.0)  # worse the more sky is hidden
    mp = np.zeros((len(t), 3))
    for axis in (0, 1):  # horizontal only: reflections mostly pull the fix sideways
        mp[:, axis] = gauss_markov(len(t), dt, 1.0, cfg.multipath_time_constant_s, rng) * mp_std
    error = bias + white + mp

    # the receiver measures the antenna; post-processing moves it to the vehicle origin with the
    # (accurate) INS attitude, so the error passes through unchanged
    lever = T[:, :3, :3] @ np.asarray(antenna_offset_vehicle, dtype=np.float64)
    antenna = T[:, :3, 3] + lever + error
    xyz = antenna - lever

    true_std = np.sqrt(np.asarray(cfg.white_sigma_m) ** 2 + (mp_std[:, None] * [1.0, 1.0, 0.0]) ** 2)
    sigma = np.maximum(cfg.reported_sigma_factor * true_std, cfg.reported_sigma_floor_m)

    keep = ~covered
    return GnssMeasurements(
        t=t[keep],
        xyz_world=xyz[keep],
        sigma=sigma[keep],
        true_error=(xyz - T[:, :3, 3])[keep],
        multipath=burst[keep],
    )
