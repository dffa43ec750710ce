"""A tracked run against the truth: per-axis RMS / P50 / P99 of the filtered and of the raw
per-window poses, the share of frames lost, the time to (re-)acquire, NEES, and the rate.

Errors are in the true vehicle frame (``vehicle_frame_errors``: longitudinal, lateral, yaw) in
the frame the labels are judged in (``truth_se2``), as the per-window evaluation scores them.
Accuracy counts every frame from the first acquisition on (lost frames included: their pose is
the odometry's prediction, which is what a user of the track gets); the frames before it carry
the cold-start prior and are counted by ``acquire_s``. NEES: the filtered error under the
filter's covariance (tracking frames), the raw error under the model's sigma as the filter used
it (frames with a measurement); both have 3 degrees of freedom.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.evaluate.metrics import vehicle_frame_errors, write_metrics_json
from geoalign.evaluate.truth.labels import truth_se2
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.config import LocalizerConfig
from geoalign.localize.labels import LabelSource
from geoalign.localize.raster import AerialMaps
from geoalign.localize.train import torch_threads
from geoalign.progress import NullProgress, Progress
from geoalign.track.calibration import (
    calibrate_sigma,
    calibration_correlation,
    read_calibration,
    write_calibration,
)
from geoalign.track.config import TrackerConfig
from geoalign.track.figure import track_figure
from geoalign.track.log import TrackLog
from geoalign.track.tracker import Tracker, sigma_floor
from geoalign.track.window import replay_windows

if TYPE_CHECKING:
    from geoalign.localize.baseline import NCCBaseline
    from geoalign.localize.model import Localizer

AXES = (("longitudinal", 0, 1.0, "m"), ("lateral", 1, 1.0, "m"), ("yaw", 2, 180.0 / np.pi, "deg"))


def track_truth(store: DatasetStore, labels: LabelSource, modality: str, log: TrackLog) -> np.ndarray:
    """(N,3) SE(2) truth at the window times, in the labels' truth frame."""
    return truth_se2(store, labels, modality, np.full(len(log), log.run), log.t)


def axis_stats(errors: np.ndarray) -> dict[str, float]:
    """``rms_<axis>_<unit>``, ``p50_…``, ``p99_…``, ``max_…`` of (N,3) [lon m, lat m, yaw rad]."""
    out: dict[str, float] = {"n": int(len(errors))}
    for name, i, k, unit in AXES:
        v = errors[:, i] * k
        a = np.abs(v)
        out[f"rms_{name}_{unit}"] = float(np.sqrt(np.mean(v**2)))
        out[f"p50_{name}_{unit}"] = float(np.percentile(a, 50))
        out[f"p99_{name}_{unit}"] = float(np.percentile(a, 99))
        out[f"max_{name}_{unit}"] = float(a.max())
    return out


def nees(errors: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N,) eᵀ P⁻¹ e per frame."""
    return np.einsum("ni,nij,nj->n", errors, np.linalg.inv(cov), errors)


def _episodes(log: TrackLog) -> tuple[float | None, list[float]]:
    """(seconds from the first window to the first tracking one, [seconds of each later loss
    from the window that declared it to the one that re-acquired])."""
    tracking = ~log.lost
    if not tracking.any():
        return None, []
    first = int(np.argmax(tracking))
    acquire = float(log.t[first] - log.t[0])
    episodes, since = [], None
    for i in range(first, len(log)):
        if log.lost[i] and since is None:
            since = i
        elif not log.lost[i] and since is not None:
            episodes.append(float(log.t[i] - log.t[since]))
            since = None
    if since is not None:  # still lost at the end: counted to the last window
        episodes.append(float(log.t[-1] - log.t[since]))
    return acquire, episodes


def _clean(value: Any) -> Any:
    """NaN/inf to None, recursively (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def track_report(
    log: TrackLog,
    sigma_scale: np.ndarray,
    truth: np.ndarray | None = None,
    held_out: np.ndarray | None = None,
) -> tuple[dict[str, Any], np.ndarray | None]:
    """(report, filtered errors (N,3) or None) of a tracked run; the accuracy and NEES keys need
    ``truth`` (N,3); ``held_out`` (N,) marks the frames in the held-out region."""
    acquire, episodes = _episodes(log)
    tracking = ~log.lost
    first = int(np.argmax(tracking)) if tracking.any() else len(log)
    after = np.arange(len(log)) >= first
    step_ms = 1000.0 * log.seconds
    report: dict[str, Any] = {
        "run": log.run,
        "frames": len(log),
        "window_s": float(np.median(np.diff(log.t))) if len(log) > 1 else 0.0,
        "lost_fraction": float(log.lost.mean()),
        "lost_fraction_after_acquisition": float(log.lost[after].mean()) if after.any() else 1.0,
        "acquire_s": acquire,
        "losses": len(episodes),
        "reacquire_s": episodes,
        "reacquire_mean_s": float(np.mean(episodes)) if episodes else 0.0,
        "reacquire_max_s": float(np.max(episodes)) if episodes else 0.0,
        "accepted_fraction": float(log.accepted.mean()),
        "sigma_scale": [float(v) for v in sigma_scale],
        "hz": float(1.0 / np.mean(log.seconds)),
        "step_ms_p50": float(np.percentile(step_ms, 50)),
        "step_ms_p99": float(np.percentile(step_ms, 99)),
        "wide_searches": int(log.wide.sum()),
        "verifications": int(log.verified.sum()),
    }
    if truth is None:
        return _clean(report), None
    err = vehicle_frame_errors(truth, log.pose)
    has_raw = np.isfinite(log.measurement).all(axis=1)
    raw_err = np.full_like(err, np.nan)
    raw_err[has_raw] = vehicle_frame_errors(truth[has_raw], log.measurement[has_raw])
    raw_z2 = np.sum((raw_err[has_raw] / log.measurement_sigma[has_raw]) ** 2, axis=1)
    raw_z2_uncal = np.sum((raw_err[has_raw] / (log.measurement_sigma[has_raw] / sigma_scale)) ** 2, axis=1)
    filt_nees = nees(err[tracking], log.cov[tracking]) if tracking.any() else np.array([np.nan])
    none = np.array([np.nan])
    if held_out is not None:  # where the model never trained: the consistency that counts
        ho = held_out & tracking
        report["nees_filtered_held_out"] = float(np.mean(nees(err[ho], log.cov[ho]))) if ho.any() else float("nan")
        ho_raw = held_out[has_raw]
        report["nees_raw_held_out"] = float(np.mean(raw_z2[ho_raw])) if ho_raw.any() else float("nan")
    report.update(
        {
            "nees_filtered": float(np.mean(filt_nees)),
            "nees_filtered_p50": float(np.median(filt_nees)),
            "nees_raw": float(np.mean(raw_z2 if len(raw_z2) else none)),
            "nees_raw_p50": float(np.median(raw_z2 if len(raw_z2) else none)),
            "nees_raw_uncalibrated": float(np.mean(raw_z2_uncal if len(raw_z2) else none)),
            "nees_dof": 3,
        }
    )
    nan_stats = {k: float("nan") for k in axis_stats(np.zeros((1, 3)))}
    report.update(axis_stats(err[after]) if after.any() else nan_stats)
    report["raw"] = axis_stats(raw_err[after & has_raw]) if (after & has_raw).any() else nan_stats
    if held_out is not None:
        report["held_out_frames"] = int((held_out & after).sum())
        if (held_out & after).any():
            report["held_out"] = axis_stats(err[held_out & after])
            ho_raw = held_out & after & has_raw
            report["held_out_raw"] = axis_stats(raw_err[ho_raw]) if ho_raw.any() else nan_stats
    return _clean(report), err


@dataclass(frozen=True)
class TrackRunResult:
    log: TrackLog
    report: dict[str, Any]
    out_dir: Path
    files: dict[str, Path]
    errors: np.ndarray | None = None  # (N,3) filtered pose vs truth [lon m, lat m, yaw rad]; None without truth
    held_out: np.ndarray | None = None  # (N,) frames in the held-out region

    def held_out_errors(self) -> np.ndarray:
        """(M,3) errors of the held-out frames from the first acquisition on (as the report scores)."""
        if self.errors is None or self.held_out is None:
            raise GeoalignError("this track has no truth to score against")
        tracking = ~self.log.lost
        after = np.arange(len(self.log)) >= (int(np.argmax(tracking)) if tracking.any() else len(self.log))
        return self.errors[self.held_out & after]


def _sigma_scale(
    store: DatasetStore,
    model: Localizer | NCCBaseline,
    model_dir: Path | None,
    labels: LabelSource,
    sigma: str,
    config: TrackerConfig,
) -> tuple[np.ndarray, dict[str, Any] | None]:
    """The per-axis sigma scale and the calibration it comes from (computed and stored beside
    the model when it has none yet)."""
    if sigma not in ("calibrated", "raw"):
        raise GeoalignError(f"sigma must be 'calibrated' or 'raw', got {sigma!r}")
    if sigma == "raw":
        return np.ones(3), None
    stored = read_calibration(model_dir) if model_dir is not None else None
    if stored is None or "correlated_share" not in stored:  # none, or made before correlations were
        cal = calibrate_sigma(store, model, labels, floor=sigma_floor(model.cfg, config))
        if model_dir is not None:
            write_calibration(model_dir, cal)
        stored = cal.to_dict()
    return np.asarray(stored["sigma_scale"], dtype=np.float64), stored


def _figure_maps(store: DatasetStore, maps: AerialMaps) -> AerialMaps:
    """The maps with the store's orthophoto as the figure's background where the labels bring none."""
    if maps.rgb is not None or "rgb" not in store.meta.aerial:
        return maps
    return AerialMaps(maps.dsm, store.read_rgb(), maps.origin)


def run_track(
    store: DatasetStore,
    model: Localizer | NCCBaseline,
    labels: LabelSource,
    run: str,
    out_dir: Path,
    *,
    model_dir: Path | None = None,
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    sigma: str = "calibrated",
    config: TrackerConfig | None = None,
    first_spin: int | None = None,
    last_spin: int | None = None,
    figure: bool = True,
    progress: Progress | None = None,
    error_correlation: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrackRunResult:
    """Track ``run`` from the label pose at its first window moved by ``start_offset`` (m, m,
    deg), write the trajectory, the report and the figure into ``out_dir``."""
    progress = progress or NullProgress()
    cfg: LocalizerConfig = model.cfg
    modality: str = model.modality
    if run not in store.run_names:
        raise GeoalignError(f"unknown run {run!r}; the store has {', '.join(store.run_names)}")
    config = config or TrackerConfig()
    scale, calibration = _sigma_scale(store, model, model_dir, labels, sigma, config)
    if error_correlation is None and calibration is not None:
        error_correlation = calibration_correlation(calibration)
    windows = list(replay_windows(store, run, cfg, first_spin=first_spin, last_spin=last_spin))
    if not windows:
        raise GeoalignError(f"run {run}: no complete window with odometry between the given spins")
    T0, _, inside = labels.run(run).at(np.array([windows[0].t]))
    if not inside[0]:
        raise GeoalignError(f"run {run}: the first window (t {windows[0].t:.1f}) lies outside the labels' time span")
    dx, dy, dyaw = start_offset
    prior = se2.compose(se2.from_se3(T0[0]), np.array([dx, dy, np.radians(dyaw)]))
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    tracker = Tracker(
        model,
        maps,
        store.meta.T_vehicle_lidar,
        prior=prior,
        cfg=config,
        sigma_scale=scale,
        error_correlation=error_correlation,
    )
    estimates = []
    with torch_threads(cfg.cpu_threads), progress.stage(f"track {run}", total=len(windows)) as bar:
        for w in windows:
            estimates.append(tracker.step(w))
            bar.advance()
    log = TrackLog.collect(run, estimates)
    parquet, tum = log.write(out_dir, labels.origin)
    files = {"parquet": parquet, "tum": tum}
    truth = None
    if store.has_truth and labels.truth_frame in ("map", "world"):
        truth = track_truth(store, labels, modality, log)
    held_out = store.in_eval_region(truth[:, :2] if truth is not None else log.pose[:, :2])
    report, err = track_report(log, scale, truth, held_out)
    report.update(
        {
            "labels": labels.name,
            "modality": modality,
            "start_offset": [float(dx), float(dy), float(dyaw)],
            "sigma": sigma,
            "calibration": _clean(calibration),
            "tracker": tracker.cfg.to_dict(),
            "error_correlation": None
            if error_correlation is None or not tracker.cfg.correlated_errors
            else {
                "share": [float(v) for v in np.broadcast_to(np.asarray(error_correlation[0], dtype=float), (3,))],
                "length_m": [
                    float(v) if np.isfinite(v) else None
                    for v in np.broadcast_to(np.asarray(error_correlation[1], dtype=float), (3,))
                ],
            },
            "truth_frame": labels.truth_frame if truth is not None else None,
        }
    )
    if figure:
        region = np.asarray(store.meta.split.eval_region) if store.meta.split is not None else None
        files["figure"] = track_figure(
            log,
            _figure_maps(store, maps),
            out_dir / "track.png",
            errors=err,
            title=f"{run} ({labels.name})",
            region=region,
        )
    report_path = out_dir / "report.json"
    write_metrics_json(report_path, report)
    files["report"] = report_path
    return TrackRunResult(log, report, out_dir, files, err, held_out)
