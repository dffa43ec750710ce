"""Localization metrics: per-axis RMS / P50 / P99 and horizontal recall.

Errors are the estimate against the truth, expressed in the *true vehicle frame*: longitudinal
along the vehicle's x axis, lateral along its y axis, yaw as the wrapped heading difference.
Metres and radians in code; reports show metres and degrees.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.atomic import atomic_write_text

RECALL_THRESHOLDS_M = (0.1, 0.3, 0.5, 1.0)
AXES = ("longitudinal", "lateral", "yaw")


def _se2(a: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 3 and a.shape[1:] == (4, 4):
        return np.stack([a[:, 0, 3], a[:, 1, 3], np.arctan2(a[:, 1, 0], a[:, 0, 0])], axis=1)
    if a.ndim != 2 or a.shape[1] != 3:
        raise GeoalignError(f"{what} must be SE(2) poses (N,3) or transforms (N,4,4), got shape {a.shape}")
    return a


def vehicle_frame_errors(truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """(N,3) [longitudinal m, lateral m, yaw rad] of ``estimate`` against ``truth`` (map frame).

    Both are (N,3) (x, y, yaw) or (N,4,4) ``T_map_vehicle``; the position error is rotated into
    the true vehicle frame, so a vehicle heading 90° (north) has its longitudinal error along +y.
    """
    t, e = _se2(truth, "truth"), _se2(estimate, "estimate")
    if t.shape != e.shape:
        raise GeoalignError(f"truth and estimate differ in length ({len(t)} vs {len(e)})")
    d = e[:, :2] - t[:, :2]
    c, s = np.cos(t[:, 2]), np.sin(t[:, 2])
    lon = c * d[:, 0] + s * d[:, 1]
    lat = -s * d[:, 0] + c * d[:, 1]
    yaw = (e[:, 2] - t[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.column_stack([lon, lat, yaw])


def _stats(values: np.ndarray, unit: str) -> dict[str, float]:
    a = np.abs(values)
    return {
        f"rms_{unit}": float(np.sqrt(np.mean(values**2))),
        f"p50_{unit}": float(np.percentile(a, 50)),
        f"p99_{unit}": float(np.percentile(a, 99)),
        f"max_{unit}": float(a.max()),
    }


def localization_metrics(errors: np.ndarray, thresholds: tuple[float, ...] = RECALL_THRESHOLDS_M) -> dict[str, Any]:
    """Metrics of (N,3) vehicle-frame errors [lon m, lat m, yaw rad]: a JSON-friendly dict.

    Percentiles are of |error| with linear interpolation (numpy's default); recall@r is the
    fraction of samples with horizontal error sqrt(lon² + lat²) <= r.
    """
    err = np.asarray(errors, dtype=np.float64)
    if err.ndim != 2 or err.shape[1] != 3 or not len(err):
        raise GeoalignError(f"errors must be a non-empty (N,3) array, got shape {err.shape}")
    if not np.isfinite(err).all():
        raise GeoalignError(f"{int((~np.isfinite(err)).any(axis=1).sum())} error row(s) are NaN/inf")
    horizontal = np.hypot(err[:, 0], err[:, 1])
    return {
        "n": len(err),
        "longitudinal": _stats(err[:, 0], "m"),
        "lateral": _stats(err[:, 1], "m"),
        "yaw": _stats(np.degrees(err[:, 2]), "deg"),
        "horizontal": _stats(horizontal, "m"),
        "recall": {f"{r:g}m": float(np.mean(horizontal <= r)) for r in thresholds},
    }


def markdown_table(rows: dict[str, dict[str, Any]]) -> str:
    """One Markdown row per named metrics dict: RMS / P50 / P99 per axis and the recalls."""
    if not rows:
        raise GeoalignError("no metrics to tabulate")
    recalls = list(next(iter(rows.values()))["recall"])
    head = ["method", "n"] + [
        f"{s} {a[:3]} ({'°' if a == 'yaw' else 'm'})" for a in AXES for s in ("RMS", "P50", "P99")
    ]
    head += [f"R@{r}" for r in recalls]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in rows.items():
        cells = [name, str(m["n"])]
        for a in AXES:
            u = "deg" if a == "yaw" else "m"
            cells += [f"{m[a][f'{s}_{u}']:.3f}" for s in ("rms", "p50", "p99")]
        cells += [f"{100 * m['recall'][r]:.1f}%" for r in recalls]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_metrics_json(path: str | os.PathLike, metrics: dict[str, Any]) -> None:
    """Write ``metrics`` as indented JSON, atomically; NaN/inf are refused (not valid JSON)."""
    try:
        text = json.dumps(metrics, indent=1, sort_keys=True, allow_nan=False)
    except ValueError as exc:
        raise GeoalignError(f"cannot write {path}: metrics contain NaN/inf ({exc})") from exc
    atomic_write_text(path, text + "\n")


def write_metrics_markdown(path: str | os.PathLike, rows: dict[str, dict[str, Any]], title: str = "") -> None:
    text = (f"# {title}\n\n" if title else "") + markdown_table(rows)
    atomic_write_text(path, text)
