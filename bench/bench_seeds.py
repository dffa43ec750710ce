"""Seed sweep: the graph and both alignments on one simulator preset, world by world, against truth.

Run: ``python bench/bench_seeds.py [--preset tiny] [--variant hard] [--seeds 0-9 | --seeds 0,1,2] [--out DIR]
[--force] [--v2m-worst M] [--v2m-median M] [--m2v-worst M]``. Each seed's world is
simulated into ``DIR/<world>-seed<N>`` (world: the preset, or e.g. ``tiny-hard``; default a temporary folder, removed at the end; a store
already there for the same preset and seed is reused, and so are its current stage outputs unless
``--force``), then run through the library API: ``build_graph``, ``align`` vehicle-to-map and
``align`` map-to-vehicle, each timed (tiny: about 2 min a seed on 2 cores). One row per seed as it
finishes: the self-consistent graph's error against the map-frame truth and its consistency
between passes, vehicle-to-map's RMS error (all nodes, at degenerate places) and its error / sigma
(1 for honest sigmas), map-to-vehicle's residual, and seconds per step. Then median, P90 and worst
per column (worst: the largest, for error / sigma the farthest from 1), error / sigma pooled over
every seed's nodes per kind (not a target), the targets as a pass/fail line, and one JSON line. The targets are the variant's (``TARGETS``: on the default worlds
vehicle-to-map 0.06 m worst and 0.04 m median, map-to-vehicle 0.08 m worst; on the hard variant
0.10 m worst for both alignments and no median target); a flag overrides one. A step that fails does not stop the sweep: its row carries the error and
the seed counts as a failure against the targets.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoalign.api import align, build_graph
from geoalign.config import PRESETS, VARIANTS, load_sim_preset
from geoalign.io.store import DatasetStore
from geoalign.parallel import ExecutorConfig
from geoalign.sim.world import simulate

# (column key, header, stage, report key or None for a time, format)
COLUMNS = (
    ("sc_map_m", "sc vs map m", "graph", "abs_error_map_rms_m", "{:.3f}"),
    ("consistency_m", "consist. m", "graph", "consistency_rms_m", "{:.3f}"),
    ("v2m_m", "v2m m", "vehicle-to-map", "map_consistent_rms_m", "{:.3f}"),
    ("v2m_degenerate_m", "v2m degen m", "vehicle-to-map", "map_consistent_rms_m_at_degenerate", "{:.3f}"),
    ("v2m_err_over_sigma", "err/sigma", "vehicle-to-map", "map_consistent_error_over_sigma", "{:.2f}"),
    ("v2m_eos_degenerate", "e/s degen", "vehicle-to-map", "map_consistent_error_over_sigma_at_degenerate", "{:.2f}"),
    ("v2m_eos_near", "e/s near", "vehicle-to-map", "map_consistent_error_over_sigma_near_degenerate", "{:.2f}"),
    ("v2m_eos_elsewhere", "e/s else", "vehicle-to-map", "map_consistent_error_over_sigma_elsewhere", "{:.2f}"),
    ("m2v_m", "m2v resid m", "map-to-vehicle", "residual_rms_m", "{:.3f}"),
    ("sim_s", "sim s", "sim", None, "{:.0f}"),
    ("graph_s", "graph s", "graph", None, "{:.0f}"),
    ("v2m_s", "v2m s", "vehicle-to-map", None, "{:.0f}"),
    ("m2v_s", "m2v s", "map-to-vehicle", None, "{:.0f}"),
    ("total_s", "total s", None, None, "{:.0f}"),
)
WIDTH = 11
POOL = ExecutorConfig()  # registrations side by side on every core, as the command line runs them
# per variant: vehicle-to-map worst, vehicle-to-map median (None: not a target), map-to-vehicle worst (m)
TARGETS: dict[str, tuple[float, float | None, float]] = {"default": (0.06, 0.04, 0.08), "hard": (0.10, None, 0.10)}
SIGMA_KEYS = ("v2m_err_over_sigma", "v2m_eos_degenerate", "v2m_eos_near", "v2m_eos_elsewhere")
# (kind, error / sigma column, the stage report's count of that kind's nodes): pooled over seeds
POOLED = (
    ("degenerate", "v2m_eos_degenerate", "nodes_at_degenerate"),
    ("near", "v2m_eos_near", "nodes_near_degenerate"),
    ("elsewhere", "v2m_eos_elsewhere", "nodes_elsewhere"),
)


def parse_seeds(text: str) -> list[int]:
    """``0-9`` (inclusive), ``0,1,2``, or a mix (``0-3,7``)."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    if not seeds:
        raise argparse.ArgumentTypeError(f"no seeds in {text!r}")
    return seeds


def world_name(preset: str, variant: str) -> str:
    return preset if variant == "default" else f"{preset}-{variant}"


def world_store(preset: str, variant: str, seed: int, path: Path) -> tuple[DatasetStore, bool]:
    """The simulated store at ``path`` (reused when it holds this world and seed); True if reused."""
    name = world_name(preset, variant)
    if path.exists():
        store = DatasetStore.open(path)
        prov = store.meta.provenance
        if prov.get("preset") not in (preset, name) or prov.get("seed") != seed:
            raise RuntimeError(
                f"{path} holds preset {prov.get('preset')!r} seed {prov.get('seed')!r}, not {preset!r} seed {seed}"
            )
        return store, True
    simulate(load_sim_preset(preset, seed, variant), path)
    return DatasetStore.open(path), False


def run_seed(preset: str, variant: str, seed: int, path: Path, force: bool) -> dict[str, Any]:
    """Simulate (or reuse) one world and run the three stages; a failed step is recorded, not raised."""
    row: dict[str, Any] = {"seed": seed, "store": str(path), "errors": {}, "reused": [], "reports": {}}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    try:
        store, reused = world_store(preset, variant, seed, path)
        row["sim_s"] = time.perf_counter() - t0
        if reused:
            row["reused"].append("sim")
    except Exception as e:
        row["errors"]["sim"] = f"{type(e).__name__}: {e}"
        traceback.print_exc(file=sys.stderr)
        row["total_s"] = time.perf_counter() - t_all
        return row
    steps = (
        ("graph", "graph_s", lambda: build_graph(store=store, force=force, executor=POOL)),
        ("vehicle-to-map", "v2m_s", lambda: align(store=store, method="vehicle-to-map", force=force, executor=POOL)),
        ("map-to-vehicle", "m2v_s", lambda: align(store=store, method="map-to-vehicle", force=force, executor=POOL)),
    )
    for stage, time_key, fn in steps:
        t0 = time.perf_counter()
        try:
            outcome = fn()
        except Exception as e:
            row["errors"][stage] = f"{type(e).__name__}: {e}"
            traceback.print_exc(file=sys.stderr)
            continue
        finally:
            row[time_key] = time.perf_counter() - t0
        if outcome.reused:
            row["reused"].append(stage)
        row["reports"][stage] = outcome.report
    for key, _, stage, report_key, _ in COLUMNS:
        if report_key is not None:
            value = row["reports"].get(stage, {}).get(report_key)
            row[key] = float(value) if value is not None else math.nan
    for _, _, count_key in POOLED:
        count = row["reports"].get("vehicle-to-map", {}).get(count_key)
        row[count_key] = int(count) if count is not None else 0  # 0: a report from before the counts
    row["total_s"] = time.perf_counter() - t_all
    return row


def cell(row: dict[str, Any], key: str, stage: str | None, fmt: str) -> str:
    if stage is not None and (stage in row["errors"] or "sim" in row["errors"]):
        return "error"
    value = row.get(key)
    if value is None or not math.isfinite(value):
        return "-"
    text = fmt.format(value)
    return text + "*" if stage in row["reused"] and key.endswith("_s") else text


def print_row(first: str, cells: list[str]) -> None:
    print(f"{first:>7} " + " ".join(f"{c:>{WIDTH}}" for c in cells), flush=True)


def print_seed(row: dict[str, Any]) -> None:
    print_row(str(row["seed"]), [cell(row, key, stage, fmt) for key, _, stage, _, fmt in COLUMNS])
    for stage, message in row["errors"].items():
        print(f"{'':>7} error: {stage}: {message}", flush=True)


def finite(rows: list[dict[str, Any]], key: str) -> np.ndarray:
    values = np.array([r.get(key, math.nan) for r in rows], dtype=float)
    return values[np.isfinite(values)]


def summary(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Median, P90 and worst per column over the seeds that have it (worst of error / sigma: the
    farthest from 1)."""
    out: dict[str, dict[str, float]] = {}
    for key, *_ in COLUMNS:
        v = finite(rows, key)
        if not len(v):
            out[key] = {"median": math.nan, "p90": math.nan, "worst": math.nan}
            continue
        worst = v[np.argmax(np.abs(np.log(v)))] if key in SIGMA_KEYS else v.max()
        out[key] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "worst": float(worst)}
    return out


def pooled_error_over_sigma(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per kind of node, error / sigma as one RMS over every node of every seed (each seed's RMS
    weighted by its node count). Not a target: a seed holds few independent draws of a kind, so
    per seed even honest sigmas stray (bench/experiments/v2m_sigma_spread.py)."""
    out = {}
    for kind, key, count_key in POOLED:
        pairs = [(r[count_key], r[key]) for r in rows if r.get(count_key) and math.isfinite(r.get(key, math.nan))]
        nodes = sum(n for n, _ in pairs)
        value = math.sqrt(sum(n * v * v for n, v in pairs) / nodes) if nodes else math.nan
        out[kind] = {"error_over_sigma": value, "nodes": nodes, "seeds": len(pairs)}
    return out


def judge_targets(
    rows: list[dict[str, Any]], stats: dict[str, dict[str, float]], args: argparse.Namespace
) -> tuple[bool, list[str]]:
    failed = [r["seed"] for r in rows if r["errors"]]
    checks = (
        ("vehicle-to-map worst", stats["v2m_m"]["worst"], args.v2m_worst),
        ("vehicle-to-map median", stats["v2m_m"]["median"], args.v2m_median),
        ("map-to-vehicle worst", stats["m2v_m"]["worst"], args.m2v_worst),
    )
    parts, ok = [], not failed
    for name, value, limit in checks:
        if limit is None:
            continue
        good = math.isfinite(value) and value <= limit
        ok &= good
        parts.append(f"{name} {value:.3f} <= {limit:.3f} m {'ok' if good else 'FAIL'}")
    lo, hi = args.sigma_band
    for key in SIGMA_KEYS[1:]:
        v = finite(rows, key)
        good = bool(np.all((v >= lo) & (v <= hi)))
        ok &= good
        parts.append(f"{key} in [{lo}, {hi}] on {len(v)} seeds {'ok' if good else 'FAIL'}")
    parts.append(f"failed seeds {len(failed)}" + (f" ({', '.join(map(str, failed))})" if failed else ""))
    return ok, parts


def plain(v: Any) -> Any:
    """NaN as null, so the JSON line is strict JSON."""
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description="graph and both alignments over the seeds of a simulator preset")
    ap.add_argument("--preset", default="tiny", choices=PRESETS)
    ap.add_argument("--variant", default="default", choices=VARIANTS, help="default or hard (sim_hard.yaml)")
    ap.add_argument("--seeds", type=parse_seeds, default=list(range(10)), help="0-9 or 0,1,2 (default 0-9)")
    ap.add_argument("--out", type=Path, default=None, help="keep the stores here (default: a temporary folder)")
    ap.add_argument("--force", action="store_true", help="recompute stages whose output in a reused store is current")
    ap.add_argument("--v2m-worst", type=float, default=None, help="target: vehicle-to-map worst RMS (m; TARGETS)")
    ap.add_argument("--v2m-median", type=float, default=None, help="target: vehicle-to-map median RMS (m; TARGETS)")
    ap.add_argument("--m2v-worst", type=float, default=None, help="target: map-to-vehicle worst residual (m; TARGETS)")
    ap.add_argument(
        "--sigma-band", type=float, nargs=2, default=(0.7, 1.5), help="target: error / sigma at every kind of node"
    )
    args = ap.parse_args(argv)
    targets = TARGETS[args.variant]
    for name, value in zip(("v2m_worst", "v2m_median", "m2v_worst"), targets):
        if getattr(args, name) is None:
            setattr(args, name, value)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out if args.out is not None else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        print(
            f"preset {args.preset} ({args.variant}), seeds {', '.join(map(str, args.seeds))}; stores in {out}",
            flush=True,
        )
        print_row("seed", [header for _, header, *_ in COLUMNS])
        rows = []
        for seed in args.seeds:
            world = world_name(args.preset, args.variant)
            rows.append(run_seed(args.preset, args.variant, seed, out / f"{world}-seed{seed}", args.force))
            print_seed(rows[-1])
    stats = summary(rows)
    for name in ("median", "p90", "worst"):
        print_row(
            name,
            [cell({"errors": {}, "reused": [], key: stats[key][name]}, key, None, fmt) for key, *_, fmt in COLUMNS],
        )
    if any(r["reused"] for r in rows):
        print("* reused: a store or current stage output already in --out (seconds are not compute time)")
    pooled = pooled_error_over_sigma(rows)
    print(
        "error/sigma pooled over the seeds' nodes (not a target): "
        + "; ".join(
            f"{k} {p['error_over_sigma']:.2f} ({p['nodes']} nodes, {p['seeds']} seeds)" for k, p in pooled.items()
        )
    )
    ok, parts = judge_targets(rows, stats, args)
    print(f"targets: {'PASS' if ok else 'FAIL'}: " + "; ".join(parts))
    result = {
        "bench": "seeds",
        "preset": args.preset,
        "variant": args.variant,
        "seeds": args.seeds,
        "rows": [{k: v for k, v in r.items() if k != "reports"} for r in rows],
        "summary": stats,
        "pooled_error_over_sigma": pooled,
        "targets": {"v2m_worst_m": args.v2m_worst, "v2m_median_m": args.v2m_median, "m2v_worst_m": args.m2v_worst},
        "pass": ok,
    }
    print(json.dumps(plain(result)))


if __name__ == "__main__":
    main(sys.argv[1:])
