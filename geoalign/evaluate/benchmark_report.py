"""Tables and figures of the ablation benchmark: ``benchmark.md`` / ``.csv`` / ``.json`` (the
reference's layout, its numbers beside ours), error CDFs, and example localizations at the
places where localizers fail (underpass, feature-poor arterial, changed scene) and a typical one."""

from __future__ import annotations

import csv
import io
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.api import resolve_labels
from geoalign.evaluate.benchmark_plan import BenchmarkResult, ModelOutcome, model_name
from geoalign.evaluate.metrics import vehicle_frame_errors
from geoalign.evaluate.truth.places import failure_places
from geoalign.figures import pyplot, save_png
from geoalign.io.atomic import atomic_write_text
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.infer import load_localizer, localization_figure, localize_window
from geoalign.localize.online import OnlineRasterBuilder
from geoalign.localize.raster import AerialMaps
from geoalign.progress import Progress

# the reference's Table I (proprietary 1600 km, 0.2 m grid), what it states per row.
# (lateral, longitudinal, yaw) for RMS, P50, P99; None where the reference gives no number here.
REFERENCE: dict[tuple[str, str], dict[str, tuple]] = {
    ("vehicle-to-map", "rgb+dsm"): {
        "rms": (0.187, 0.206, 0.376),
        "p50": (0.125, 0.135, 0.184),
        "p99": (0.471, 0.532, 1.377),
    },
    ("vehicle-to-map", "rgb"): {"rms": (0.48, 0.59, 0.61)},
    ("map-to-vehicle", "dsm"): {"rms": ("0.27-0.30", "0.27-0.30", None)},
    ("none", "dsm"): {"rms": ("0.9-1.0", "0.9-1.0", None)},
    ("none", "rgb+dsm"): {"rms": ("0.9-1.0", "0.9-1.0", None)},
}
AXES = (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg"))
STATS = ("rms", "p50", "p99")


def _row_label(m: ModelOutcome) -> str:
    return "NCC baseline (no learning)" if m.method == "baseline" else m.method


def results_table(result: BenchmarkResult) -> str:
    head = (
        ["labels", "modality"]
        + [f"{s.upper()} {a[:3]}" for s in STATS for a, _ in AXES]
        + ["reference RMS lat / lon / yaw"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in result.models:
        cells = [_row_label(m), m.modality]
        cells += [f"{m.metrics[a][f'{s}_{u}']:.3f}" for s in STATS for a, u in AXES]
        ref = REFERENCE.get((m.method, m.modality), {}).get("rms")
        cells.append(" / ".join("—" if v is None else str(v) for v in ref) if ref else "—")
        lines.append("| " + " | ".join(cells) + " |")
    for m in result.tracks:  # geoalign benchmark --track: the same model, tracked along each run
        cells = [f"{_row_label(m)} (tracked)", m.modality]
        cells += [f"{m.metrics[a][f'{s}_{u}']:.3f}" for s in STATS for a, u in AXES]
        lines.append("| " + " | ".join(cells + ["—"]) + " |")
    return "\n".join(lines) + "\n"


def console_table(result: BenchmarkResult):
    """The localization table for a terminal: RMS and P99 per axis (benchmark.md has it all)."""
    from rich.table import Table

    t = Table(title="localization on the held-out region (m, °)", title_justify="left")
    for name in ("labels", "modality", "RMS lat", "RMS lon", "RMS yaw", "P99 lat", "P99 lon", "P99 yaw"):
        t.add_column(
            name, justify="left" if name in ("labels", "modality") else "right", no_wrap=name in ("labels", "modality")
        )
    for m in result.models:
        cells = [f"{m.metrics[a][f'{s}_{u}']:.3f}" for s in ("rms", "p99") for a, u in AXES]
        t.add_row("NCC baseline" if m.method == "baseline" else m.method, m.modality, *cells)
    return t


def alignment_table(result: BenchmarkResult) -> str:
    lines = [
        "| label source | label error vs truth, RMS horizontal (m) | RMS yaw (°) | orthophoto (m) |",
        "|---|---|---|---|",
    ]
    names = {
        "none": "none (self-consistent graph)",
        "vehicle-to-map": "vehicle-to-map (map-consistent graph)",
        "map-to-vehicle": "map-to-vehicle (warped map)",
    }
    for name, e in result.alignment.items():
        rgb = f"{e['rgb_rms_m']:.3f}" if "rgb_rms_m" in e else "—"
        lines.append(f"| {names[name]} | {e['rms_m']:.3f} | {e['rms_deg']:.3f} | {rgb} |")
    return "\n".join(lines) + "\n"


def _commit() -> str:
    try:
        return (
            subprocess.run(
                ["git", "describe", "--always", "--dirty"],
                capture_output=True,
                text=True,
                timeout=5,
                cwd=Path(__file__).resolve().parent,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _provenance(result: BenchmarkResult) -> dict[str, Any]:
    import os

    import torch

    return {
        "world": result.plan.world,
        "world_seed": result.world_seed,
        "executor": result.plan.executor.kind,
        "localizer": result.plan.localizer,
        "commit": _commit(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
        f"{torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU'}",
        "samples": int(result.models[0].metrics["n"]) if result.models else 0,
        "seconds": {k: round(v, 1) for k, v in result.seconds.items()},
    }


def markdown(result: BenchmarkResult) -> str:
    p = _provenance(result)
    trained = [f"{model_name(m.method, m.modality)} {m.train_seconds:.0f} s" for m in result.models if m.train_seconds]
    timing = (
        f"This run: {p['seconds'].get('total', 0):.0f} s in all ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in p["seconds"].items() if k != "total" and not k.startswith("model "))
        + "; finished stages and models are reused). Training time of each model when it was trained: "
        + (", ".join(trained) or "—")
        + "."
    )
    return (
        f"# Benchmark: alignment method × aerial modality\n\n"
        f"World `{p['world']}` (seed {p['world_seed'] if p['world_seed'] is not None else 'unknown'}), localizer preset `{p['localizer']}`, commit `{p['commit']}`, {p['machine']}.\n"
        f"Held-out region, {p['samples']} samples, priors perturbed uniformly within ±1 m / ±3° around the truth\n"
        f"in the map frame, on the aerial map as delivered (vehicle-to-map's models that see imagery: on its\n"
        f"aligned orthophoto, judged in the DSM's frame); errors in m and degrees.\n\n"
        f"## Localization\n\n{results_table(result)}\n"
        f"## Label accuracy of each alignment (against the simulator's truth)\n\n{alignment_table(result)}\n"
        f"## Time\n\n{timing}\n\nFigures: `figures/error_cdf.png`, `figures/examples/*.png`.\n"
    )


def csv_text(result: BenchmarkResult) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    cols = [f"{s}_{a}_{u}" for a, u in AXES for s in STATS]
    w.writerow(
        ["labels", "modality", "n", *cols, "recall_0.1m", "recall_0.3m", "recall_0.5m", "recall_1m", "train_seconds"]
    )
    for m in result.models:
        vals = [m.metrics[a][f"{s}_{u}"] for a, u in AXES for s in STATS]
        rec = [m.metrics["recall"].get(k, "") for k in ("0.1m", "0.3m", "0.5m", "1m")]
        w.writerow(
            [
                m.method,
                m.modality,
                m.metrics["n"],
                *[f"{v:.4f}" for v in vals],
                *rec,
                "" if m.train_seconds is None else f"{m.train_seconds:.0f}",
            ]
        )
    return buf.getvalue()


def write_report(store: DatasetStore, result: BenchmarkResult, progress: Progress) -> None:
    out = result.out
    atomic_write_text(out / "benchmark.md", markdown(result))
    atomic_write_text(out / "benchmark.csv", csv_text(result))
    data = {
        "provenance": _provenance(result),
        "alignment": result.alignment,
        "models": [
            {
                "labels": m.method,
                "modality": m.modality,
                "metrics": m.metrics,
                "info": m.info,
                "train_seconds": m.train_seconds,
            }
            for m in result.models
        ],
        "reference": {f"{k[0]} {k[1]}": v for k, v in REFERENCE.items()},
    }
    atomic_write_text(out / "benchmark.json", json.dumps(data, indent=1, sort_keys=True) + "\n")
    with progress.stage("benchmark figures", 2) as stage:
        error_cdfs(result, out / "figures" / "error_cdf.png")
        stage.advance()
        if store.has_truth:
            example_localizations(store, result, out / "figures" / "examples")
        stage.advance()


def error_cdfs(result: BenchmarkResult, path: Path) -> None:
    """Horizontal and yaw error CDFs, one column per modality, one curve per label source."""
    plt = pyplot()
    mods = list(dict.fromkeys(m.modality for m in result.models if m.method != "baseline")) or ["dsm"]
    fig, axes = plt.subplots(2, len(mods), figsize=(5.5 * len(mods), 8), squeeze=False)
    colours = {"none": "C3", "map-to-vehicle": "C1", "vehicle-to-map": "C2", "baseline": "0.4"}
    for col, mod in enumerate(mods):
        for m in result.models:
            if m.modality != mod and m.method != "baseline":  # the baseline is drawn in every column
                continue
            e = np.load(m.errors_path)["errors"]
            for row, (values, unit) in enumerate(
                ((np.hypot(e[:, 0], e[:, 1]), "m"), (np.degrees(np.abs(e[:, 2])), "°"))
            ):
                v = np.sort(values)
                axes[row, col].plot(
                    v,
                    np.arange(1, len(v) + 1) / len(v),
                    color=colours[m.method],
                    ls="--" if m.method == "baseline" else "-",
                    label=f"{_row_label(m)}, {m.modality}" if m.method == "baseline" else _row_label(m),
                )
                axes[row, col].set_xlabel(f"{'horizontal' if row == 0 else 'yaw'} error ({unit})")
        for row in (0, 1):
            axes[row, col].set_ylabel("fraction of samples")
            axes[row, col].set_title(f"{mod}", fontsize=10)
            axes[row, col].grid(alpha=0.3)
            axes[row, col].legend(fontsize=8, loc="lower right")
        axes[0, col].set_xlim(0, 1.5)
    fig.suptitle("error CDFs on the held-out region, by training labels")
    fig.tight_layout()
    save_png(fig, path)


EXAMPLE_PRIOR_OFFSET = (0.6, -0.5, 2.0)  # m, m, deg: the prior error of the example figures


def _candidate_spins(store: DatasetStore, labels, every: int = 5) -> tuple[list[tuple[str, int]], np.ndarray]:
    """(run, spin) every ``every``-th spin with a full 0.5 s window, and their true poses (N,4,4)."""
    keys, poses = [], []
    for run in store.run_names:
        t = store.spins(run).timestamps
        spins = np.arange(10, len(t), every)
        T, _, inside = labels.run(run).at(t[spins])
        keys += [(run, int(k)) for k in spins[inside]]
        poses.append(T[inside])
    return keys, np.concatenate(poses)


def example_localizations(store: DatasetStore, result: BenchmarkResult, folder: Path) -> None:
    """Fig. 5-style figures of the best model: at each failure-mode place (localized from a prior
    off by ``EXAMPLE_PRIOR_OFFSET``) and at its median-error held-out sample."""
    learned = [m for m in result.models if m.method != "baseline"]
    if not learned:
        return
    best = min(learned, key=lambda m: m.metrics["horizontal"]["rms_m"])
    model = load_localizer(result.out / "models" / model_name(best.method, best.modality))
    labels = resolve_labels(store, "truth", best.modality, orthophoto=model.orthophoto)
    builder = OnlineRasterBuilder(store, labels, model.cfg)
    maps = AerialMaps(labels.dsm, labels.rgb, labels.origin)
    keys, T = _candidate_spins(store, labels)
    offset = np.array([EXAMPLE_PRIOR_OFFSET[0], EXAMPLE_PRIOR_OFFSET[1], np.radians(EXAMPLE_PRIOR_OFFSET[2])])
    shots = {
        name: (keys[k], T[k], se2.compose(se2.from_se3(T[k]), offset), why)
        for name, (k, why) in failure_places(store, T[:, :2, 3]).items()
    }
    data = np.load(best.errors_path)
    h = np.hypot(data["errors"][:, 0], data["errors"][:, 1])
    k = int(np.argsort(h)[len(h) // 2])
    run, spin = str(data["run"][k]), int(data["spin"][k])
    T_k, _, _ = labels.run(run).at(store.spins(run).timestamps[[spin]])
    shots["typical"] = ((run, spin), T_k[0], data["prior"][k], "median held-out error")
    for name, ((run, spin), T_true, prior, why) in shots.items():
        shot = localize_window(
            model, builder=builder, maps=maps, run=run, spin=spin, prior=prior, z=float(T_true[2, 3]), strict=False
        )
        e = vehicle_frame_errors(se2.from_se3(T_true[None]), shot.pose[None])[0]
        region = "held-out" if store.in_eval_region(T_true[None, :2, 3])[0] else "training region"
        title = (
            f"{name} ({why}; {region}): {best.method} {best.modality}, {run} spin {spin}; error lon {e[0]:+.2f} m, "
            f"lat {e[1]:+.2f} m, yaw {np.degrees(e[2]):+.2f}°"
        )
        localization_figure(model, shot.online, shot.patch, folder / f"{name.replace(' ', '_')}.png", title=title)
