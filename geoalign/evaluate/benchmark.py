"""The ablation benchmark: alignment method × aerial modality, one command.

simulate (or reuse) -> self-consistent graph -> vehicle-to-map and map-to-vehicle -> one localizer
per (label source, modality) -> evaluation on the held-out region -> tables and figures.

Every model is evaluated the same way: from priors perturbed around the *truth in the map frame*
on the aerial map *as delivered* (``--labels truth``), which is what a localizer meets at test
time; a model trained on vehicle-to-map's aligned orthophoto meets that orthophoto, with the truth
in the DSM's frame (``api.resolve_labels``). Only the labels it was trained on differ. The
classical NCC baseline is scored alike.

Resumable at every level: a finished stage is skipped by its input digests, a model resumes from
its checkpoint, and a finished evaluation is a file (``results/<model>.json`` + ``.npz``) tied to
the model's digest, so a benchmark interrupted after model 5 starts again at model 6.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from geoalign import api
from geoalign.config import load_sim_preset
from geoalign.configs import StageConfigs
from geoalign.errors import GeoalignError
from geoalign.evaluate.benchmark_plan import (
    BASELINE,
    BenchmarkPlan,
    BenchmarkResult,
    ModelOutcome,
    model_name,
    seed_folder,
)
from geoalign.evaluate.benchmark_report import write_report
from geoalign.io.atomic import atomic_write, atomic_write_text
from geoalign.io.store import DatasetStore
from geoalign.parallel import ExecutorConfig, Shared, run_ordered, using
from geoalign.progress import NullProgress, Progress
from geoalign.sim.world import simulate


def world_seed(store: DatasetStore) -> int | None:
    """The simulator seed a store was made with (None: not simulated, or made before it was recorded)."""
    seed = store.meta.provenance.get("seed")
    return None if seed is None else int(seed)


def open_or_simulate(path: Path, world: str, progress: Progress, seed: int | None = None) -> DatasetStore:
    """The store at ``path``, simulated from preset ``world`` (with ``seed``, default the
    preset's) first if it does not exist. An existing store made with another seed than the one
    asked for is an error: its results would be filed under the wrong seed."""
    if not (path / "dataset.yaml").is_file():
        simulate(load_sim_preset(world, seed), path, progress)
    store = DatasetStore.open(path)
    if seed is not None and world_seed(store) != seed:
        raise GeoalignError(
            f"{path} holds a world made with seed {world_seed(store)}, not {seed}: "
            f"give another --out, or remove it to simulate seed {seed}"
        )
    return store


def align_all(
    store: DatasetStore,
    methods: tuple[str, ...],
    configs: StageConfigs,
    progress: Progress,
    seconds: dict[str, float],
    pool: ExecutorConfig | None = None,
) -> dict[str, dict]:
    """The graph and the alignments the methods need (each skipped when current); their reports.
    ``pool``: where their registrations run (default the local pool over every core, each
    registration single-threaded)."""
    pool = pool or ExecutorConfig()
    stages: list[tuple[str, Callable[..., Any]]] = [
        ("none", lambda: api.build_graph(store=store, config=configs.graph, progress=progress, executor=pool))
    ]
    for method in ("vehicle-to-map", "map-to-vehicle"):
        if method in methods:
            stages.append(
                (
                    method,
                    lambda m=method: api.align(
                        store=store,
                        method=m,
                        graph_config=configs.graph,
                        config=configs.for_method(m),
                        progress=progress,
                        executor=pool,
                    ),
                )
            )
    reports = {}
    for name, run in stages:
        t0 = time.perf_counter()
        reports[name] = run().report
        seconds[f"align {name}"] = time.perf_counter() - t0
    return reports


def alignment_errors(reports: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Each label source's error against truth (simulated worlds only), from the stage reports."""
    keys = {
        "none": ("abs_error_map_rms_m", "abs_yaw_error_map_rms_deg"),
        "vehicle-to-map": ("map_consistent_rms_m", "map_consistent_rms_deg"),
        "map-to-vehicle": ("residual_rms_m", "residual_rms_deg"),
    }
    out = {}
    for name, report in reports.items():
        m, d = keys[name]
        if m in report:
            out[name] = {"rms_m": float(report[m]), "rms_deg": float(report[d])}
            if name == "map-to-vehicle":
                out[name]["rgb_rms_m"] = float(report["residual_rgb_rms_m"])
    return out


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def train_and_evaluate(
    store: DatasetStore, out: Path, plan: BenchmarkPlan, method: str, modality: str, progress: Progress
) -> ModelOutcome:
    """Train (or resume, or reuse) the model of (method, modality), then evaluate it (or reuse)."""
    name = model_name(method, modality)
    model_dir, results = out / "models" / name, out / "results"
    t0 = time.perf_counter()
    config = api.localizer_config(preset=plan.localizer, overrides=plan.localizer_overrides, steps=plan.steps)
    trained = api.train_localizer(
        store=store,
        labels=method,
        modality=modality,
        out=model_dir,
        config=config,
        device=plan.device,
        progress=progress,
    )
    train_seconds = _training_seconds(model_dir)
    digest = _digest(trained.model_path)
    cached = _cached_result(results / f"{name}.json", digest)
    if cached is None:
        evaluate_into(results, name, store=store, model=model_dir, modality=modality, plan=plan, progress=progress)
        _stamp(results / f"{name}.json", digest, time.perf_counter() - t0)
        cached = _cached_result(results / f"{name}.json", digest)
        assert cached is not None  # just written and stamped with this digest
    return ModelOutcome(
        method,
        modality,
        cached["metrics"],
        cached["info"],
        train_seconds,
        results / f"{name}.npz",
        time.perf_counter() - t0,
    )


def evaluate_into(
    results: Path,
    name: str,
    *,
    store: DatasetStore,
    model: str | Path,
    modality: str,
    plan: BenchmarkPlan,
    progress: Progress,
) -> None:
    """``results/<name>.json|.md|.npz``: the model (or ``baseline``) judged from priors around the
    truth on the aerial map as delivered (the aligned orthophoto for a model trained on it), as
    every row of the table is."""
    result = api.evaluate_localizer(
        store=store,
        model=model,
        labels="truth",
        modality=modality,
        out=results,
        name=name,
        preset=plan.localizer,
        max_samples=plan.max_eval_samples,
        seed=plan.seed,
        device=plan.device,
        progress=progress,
    )
    _save_errors(results / f"{name}.npz", result)


def _training_seconds(model_dir: Path) -> float | None:
    """How long the model took to train when it was trained (its meta.json), not this call."""
    try:
        return float(json.loads((model_dir / "meta.json").read_text())["seconds"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def _model_task(shared: Shared[tuple[str, str, BenchmarkPlan]], model: tuple[str, str]) -> ModelOutcome:
    """One model (method, modality) in an executor's worker: a spawned process of the local pool
    (torch and forked OpenMP threads do not mix) or a Ray task."""
    root, out, plan = shared.get()
    return train_and_evaluate(DatasetStore.open(root), Path(out), plan, *model, NullProgress())


def train_all(store: DatasetStore, out: Path, plan: BenchmarkPlan, progress: Progress) -> list[ModelOutcome]:
    """Every model of the plan, in order: in this process with ``plan.jobs == 1`` on the local
    executor, else ``plan.jobs`` at a time on ``plan.executor`` (the local pool, or Ray). Each
    model resumes from what it finished (its checkpoints and cached results), wherever it ran."""
    todo = plan.models()
    on_ray = plan.executor.kind == "ray"
    if not on_ray and (plan.jobs == 1 or len(todo) == 1):
        return [train_and_evaluate(store, out, plan, m, mod, progress) for m, mod in todo]
    where = dataclasses.replace(plan.executor, workers=min(plan.jobs, len(todo)))
    with using(where) as ex, progress.stage(f"models ({where.workers} at a time)", len(todo)) as stage:
        shared = ex.share((str(store.root), str(out), plan))
        return run_ordered(ex, _model_task, shared, todo, on_result=lambda _i, _r: stage.advance())


def evaluate_baseline(store: DatasetStore, out: Path, plan: BenchmarkPlan, progress: Progress) -> ModelOutcome:
    results = out / "results"
    path = results / f"{BASELINE}.json"
    key = hashlib.sha256(json.dumps([plan.localizer, plan.max_eval_samples, plan.seed]).encode()).hexdigest()[:16]
    cached = _cached_result(path, key)
    if cached is None:
        evaluate_into(results, BASELINE, store=store, model="baseline", modality="dsm", plan=plan, progress=progress)
        _stamp(path, key, 0.0)
        cached = _cached_result(path, key)
        assert cached is not None  # just written and stamped with this key
    return ModelOutcome("baseline", "dsm", cached["metrics"], cached["info"], None, results / f"{BASELINE}.npz")


def _cached_result(path: Path, digest: str) -> dict[str, Any] | None:
    """A finished evaluation of exactly this model (its errors file beside it), else None."""
    if not path.is_file() or not path.with_suffix(".npz").is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return data if data.get("model_digest") == digest else None


def _stamp(path: Path, digest: str, seconds: float) -> None:
    data = json.loads(path.read_text())
    data.update({"model_digest": digest, "seconds": seconds})
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def _save_errors(path: Path, result) -> None:
    """Per-sample errors and places, for the CDFs and the example figures."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            errors=result.errors,
            truth=result.truth,
            prior=result.prior,
            estimate=result.estimate,
            sigma=result.sigma,
            run=np.asarray(result.run, dtype=str),
            spin=np.asarray(result.spin),
        )


TRACK_START_OFFSET = (2.0, -2.0, 2.5)  # m, m, deg: the tracked rows' cold-start prior error


def track_all(store: DatasetStore, out: Path, plan: BenchmarkPlan, progress: Progress) -> list[ModelOutcome]:
    """Each learned model tracks every run from a prior off the truth by ``TRACK_START_OFFSET``
    (``OUT/tracks/<model>-<run>/``); a row's metrics are over its held-out frames, all runs."""
    from geoalign.evaluate.metrics import localization_metrics

    outcomes = []
    for method, modality in plan.models():
        name = model_name(method, modality)
        parts, reports = [], {}
        for run in store.run_names:
            res = api.track_run(
                store=store,
                model=out / "models" / name,
                run=run,
                labels="truth",
                start_offset=TRACK_START_OFFSET,
                out=out / "tracks" / f"{name}-{run}",
                progress=progress,
            )
            parts.append(res.held_out_errors())
            keys = (
                "lost_fraction",
                "losses",
                "nees_filtered",
                "nees_filtered_held_out",
                "held_out_frames",
                "nees_raw",
                "hz",
            )
            reports[run] = {k: res.report.get(k) for k in keys}
        errors = np.concatenate(parts)
        path = out / "tracks" / f"{name}.npz"
        with atomic_write(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, errors=errors)
        info = {
            "tracked": True,
            "start_offset": list(TRACK_START_OFFSET),
            "runs": reports,
            "nees_filtered_held_out": pooled_held_out_nees(reports),
        }
        outcomes.append(ModelOutcome(method, modality, localization_metrics(errors), info, None, path))
    return outcomes


def pooled_held_out_nees(reports: dict[str, dict[str, Any]]) -> float:
    """The filtered NEES over every run's held-out frames (each run's mean weighted by its count)."""
    parts = [
        (r["nees_filtered_held_out"], r["held_out_frames"])
        for r in reports.values()
        if r.get("held_out_frames") and r.get("nees_filtered_held_out") is not None
    ]
    frames = sum(n for _, n in parts)
    return float(sum(v * n for v, n in parts) / frames) if frames else float("nan")


def run_benchmark(
    out: str | Path,
    plan: BenchmarkPlan,
    *,
    configs: StageConfigs | None = None,
    progress: Progress | None = None,
    also_align: tuple[str, ...] = (),
) -> BenchmarkResult:
    """The whole ablation into ``out`` (world/, models/, results/, benchmark.md|csv|json, figures/);
    with ``plan.world_seed`` into ``out/<world>-seed<N>/`` (``seed_folder``; ``result.out``).

    ``configs``: the graph and alignment settings (default: their defaults); ``also_align``:
    alignments to run (and tabulate) without training models on them."""
    out, progress = seed_folder(out, plan), progress or NullProgress()
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    store = open_or_simulate(out / "world", plan.world, progress, plan.world_seed)
    seconds["simulate"] = time.perf_counter() - t0
    methods = tuple(plan.methods) + tuple(also_align)
    reports = align_all(store, methods, configs or StageConfigs(), progress, seconds, plan.executor)
    result = BenchmarkResult(out, plan, alignment_errors(reports), seconds=seconds, world_seed=world_seed(store))
    t1 = time.perf_counter()
    result.models = train_all(store, out, plan, progress)
    seconds["models"] = time.perf_counter() - t1
    for m in result.models:
        seconds[f"model {model_name(m.method, m.modality)}"] = m.seconds
    if plan.baseline:
        result.models.append(evaluate_baseline(store, out, plan, progress))
    if plan.track:
        t2 = time.perf_counter()
        result.tracks = track_all(store, out, plan, progress)
        seconds["tracks"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    write_report(store, result, progress)
    return result
