"""The library API: keyword-only functions that the command line and the benchmark both call.

Stages: ``build_graph``, ``align`` (with the truth evaluation attached when the store has truth).
Localizer: ``train_localizer``, ``evaluate_localizer``, ``localize_spin``. Each opens nothing it
is not given, prints nothing, and raises ``GeoalignError`` on bad input. The localizer's modules
(torch) are imported inside the functions that need them, so the graph and the alignments start
without loading torch.

Label specs (``labels=``): ``truth`` (simulator truth in the map frame), ``world`` (true world
poses against the unaligned aerial data: "no alignment" with perfect vehicle poses), ``none``
(the self-consistent graph), ``vehicle-to-map``, ``map-to-vehicle``, a path to a pose table
(``.parquet``), or the folder name of a later stage's output (``aligned/<name>/poses.parquet``
or ``graphs/<name>/poses.parquet`` in the store).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.align.map_to_vehicle import MapToVehicleConfig
from geoalign.align.map_to_vehicle_stage import run_map_to_vehicle_stage
from geoalign.align.orthophoto import read_aligned_orthophoto
from geoalign.align.vehicle_to_map import VehicleToMapConfig
from geoalign.align.vehicle_to_map_stage import run_vehicle_to_map_stage
from geoalign.errors import GeoalignError
from geoalign.evaluate.truth import truth_judge
from geoalign.evaluate.truth.labels import truth_labels, world_truth_labels
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import read_trajectories, run_graph_stage
from geoalign.io.raster import Raster, read_raster
from geoalign.io.stage import STAGES, StageOutcome
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.config import LocalizerConfig, check_modality, localizer_preset
from geoalign.localize.labels import (
    ALIGNED,
    DELIVERED,
    LabelSource,
    labels_from_poses_parquet,
    labels_from_trajectories,
)
from geoalign.parallel import Executor, ExecutorConfig
from geoalign.progress import NullProgress, Progress

# the label-source names -> the stage that holds their poses
LABEL_SOURCES = {"none": "graph", "vehicle-to-map": "vehicle-to-map"}
StoreLike = DatasetStore | str | os.PathLike


def open_store(store: StoreLike) -> DatasetStore:
    return store if isinstance(store, DatasetStore) else DatasetStore.open(store)


# --- stages ------------------------------------------------------------------------------------


def build_graph(
    *,
    store: StoreLike,
    config: GraphConfig | None = None,
    progress: Progress | None = None,
    force: bool = False,
    executor: Executor | ExecutorConfig | None = None,
) -> StageOutcome:
    """The self-consistent graph into ``graphs/self_consistent/`` (skipped when current);
    ``executor``: where the loop-closure registrations run (default: in this process)."""
    s = open_store(store)
    return run_graph_stage(
        s,
        config or GraphConfig(),
        progress or NullProgress(),
        force=force,
        judge=truth_judge("graph", s),
        executor=executor,
    )


def align(
    *,
    store: StoreLike,
    method: str,
    graph_config: GraphConfig | None = None,
    config=None,
    progress: Progress | None = None,
    force: bool = False,
    executor: Executor | ExecutorConfig | None = None,
) -> StageOutcome:
    """One alignment (``vehicle-to-map`` or ``map-to-vehicle``) into ``aligned/<method>/``;
    ``config`` is that method's config (default: its defaults); ``executor``: where its
    registrations run (default: in this process)."""
    s, progress = open_store(store), progress or NullProgress()
    if method == "vehicle-to-map":
        return run_vehicle_to_map_stage(
            s,
            graph_config or GraphConfig(),
            config or VehicleToMapConfig(),
            progress,
            force=force,
            judge=truth_judge(method, s),
            executor=executor,
        )
    if method == "map-to-vehicle":
        return run_map_to_vehicle_stage(
            s, config or MapToVehicleConfig(), progress, force=force, judge=truth_judge(method, s), executor=executor
        )
    raise GeoalignError(f"unknown method {method!r}; use vehicle-to-map or map-to-vehicle")


# --- labels ------------------------------------------------------------------------------------


def resolve_labels(store: DatasetStore, spec: str, modality: str, orthophoto: str = DELIVERED) -> LabelSource:
    """The label source named by ``spec`` (see the module docstring). ``orthophoto``: the one the
    ``truth`` labels carry, "delivered" or "vehicle-to-map" (the stage's aligned orthophoto, with
    the truth then in the DSM's frame for every modality): a model is judged on the orthophoto it
    was trained on (``Localizer.orthophoto``)."""
    check_modality(modality)
    if spec == "truth":
        aligned = aligned_orthophoto(store) if orthophoto == ALIGNED and "rgb" in modality else None
        return truth_labels(store, modality, orthophoto=aligned)
    if spec == "world":
        return world_truth_labels(store, modality)
    if spec == "map-to-vehicle":
        return warped_map_labels(store, modality)
    if spec in LABEL_SOURCES:
        stage = LABEL_SOURCES[spec]
        source = labels_from_trajectories(store, STAGES[stage].folder, read_trajectories(store, stage), modality)
        if spec == "vehicle-to-map" and "rgb" in modality:
            aligned = read_aligned_orthophoto(store.root / STAGES[stage].relative)
            if aligned is not None:  # the imagery in the DSM's frame, as the poses are
                return dataclasses.replace(source, rgb=aligned, orthophoto=ALIGNED)
        return source
    path = Path(spec)
    if path.suffix == ".parquet":
        if not path.is_file():
            raise GeoalignError(f"pose table not found: {path}")
        return labels_from_poses_parquet(store, path, modality)
    for kind in ("aligned", "graphs"):
        candidate = store.stage_dir(kind, spec) / "poses.parquet"
        if candidate.is_file():
            return labels_from_poses_parquet(store, candidate, modality, name=spec)
    raise GeoalignError(
        f"unknown labels {spec!r}: use truth, world, none, vehicle-to-map, map-to-vehicle, a .parquet "
        f"pose table, or a name under {store.root}/aligned or /graphs that holds poses.parquet"
    )


def aligned_orthophoto(store: DatasetStore) -> Raster:
    """Vehicle-to-map's orthophoto, aligned to its map-consistent poses (align/orthophoto.py)."""
    aligned = read_aligned_orthophoto(store.root / STAGES["vehicle-to-map"].relative)
    if aligned is None:
        raise GeoalignError(
            f"{store.root}: no aligned orthophoto under {STAGES['vehicle-to-map'].relative}: run "
            "`geoalign align --method vehicle-to-map` on a store with an orthophoto (the model was trained on one)"
        )
    return aligned


def warped_map_labels(store: DatasetStore, modality: str) -> LabelSource:
    """Map-to-vehicle labels: the self-consistent poses with the aerial rasters warped to them."""
    warped = store.root / STAGES["map-to-vehicle"].relative
    if not (warped / "dsm.tif").is_file():
        raise GeoalignError(
            f"map-to-vehicle labels need {warped}/dsm.tif: run `geoalign align --method map-to-vehicle` first"
        )
    rgb = read_raster(warped / "rgb.tif") if "rgb" in modality else None
    dsm = read_raster(warped / "dsm.tif")
    poses = read_trajectories(store, "graph")
    source = labels_from_trajectories(
        store, "map-to-vehicle", poses, modality, dsm=dsm, rgb=rgb, truth_frame="self-consistent"
    )
    return dataclasses.replace(source, orthophoto="map-to-vehicle")


# --- the localizer -----------------------------------------------------------------------------


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.-") or "model"


def default_model_dir(store: DatasetStore, labels: str, modality: str) -> Path:
    return store.stage_dir("models", safe_name(f"{Path(labels).stem}-{modality}"))


def localizer_config(
    *,
    preset: str = "demo",
    overrides: dict[str, Any] | None = None,
    steps: int | None = None,
    seed: int | None = None,
    yaw: str | None = None,
) -> LocalizerConfig:
    """The localizer ``preset`` with ``overrides`` (e.g. a config file's ``localizer`` section) and
    then the given fields (``yaw``: the yaw representation, "rotated" or "polar") on top."""
    if steps is not None and steps < 1:
        raise GeoalignError(f"steps must be >= 1, got {steps}")
    given = {k: v for k, v in (("steps", steps), ("seed", seed), ("yaw_representation", yaw)) if v is not None}
    return localizer_preset(preset, **{**(overrides or {}), **given})


def train_localizer(
    *,
    store: StoreLike,
    labels: str = "truth",
    modality: str = "dsm",
    out: str | os.PathLike | None = None,
    config: LocalizerConfig | None = None,
    device: str | None = None,
    force: bool = False,
    progress: Progress | None = None,
    executor: Executor | ExecutorConfig | None = None,
):
    """Train a localizer on a label source with ``config`` (default: the ``demo`` preset); returns
    the ``TrainResult`` (model in ``out`` or ``models/<labels>-<modality>``). ``executor``: where
    the online rasters are built (default: in this process); the training runs in this process."""
    from geoalign.localize.train import train

    s = open_store(store)
    source = resolve_labels(s, labels, modality)
    out_dir = Path(out) if out is not None else default_model_dir(s, labels, modality)
    return train(
        s,
        source,
        modality,
        config or localizer_preset("demo"),
        out_dir,
        progress or NullProgress(),
        device=device,
        force=force,
        executor=executor,
    )


def load_model(model: str | os.PathLike, *, modality: str | None = None, preset: str = "demo"):
    """(model, its config, its modality) for a trained-model folder or ``baseline`` (NCC, which
    needs ``modality`` and takes its geometry from the localizer ``preset``)."""
    if str(model) == "baseline":
        from geoalign.localize.baseline import NCCBaseline

        if modality is None:
            raise GeoalignError("the NCC baseline needs a modality (--modality dsm, rgb or rgb+dsm)")
        cfg = localizer_preset(preset)
        return NCCBaseline(cfg, check_modality(modality)), cfg, modality
    from geoalign.localize.infer import load_localizer

    loaded = load_localizer(model)
    if modality is not None and check_modality(modality) != loaded.modality:
        raise GeoalignError(f"{model} was trained on {loaded.modality!r}, not {modality!r}")
    return loaded, loaded.cfg, loaded.modality


def model_orthophoto(model: Any) -> str:
    """The orthophoto a model was trained on ("delivered" for the NCC baseline)."""
    return getattr(model, "orthophoto", DELIVERED)


def evaluate_localizer(
    *,
    store: StoreLike,
    model: str | os.PathLike,
    labels: str = "truth",
    modality: str | None = None,
    out: str | os.PathLike | None = None,
    name: str | None = None,
    preset: str = "demo",
    max_samples: int | None = None,
    seed: int = 0,
    device: str | None = None,
    progress: Progress | None = None,
):
    """Evaluate a trained model (folder) or ``baseline`` on the held-out region against the truth;
    writes ``<name>.json`` and ``<name>.md`` (default: the store's reports/) and returns the
    ``EvalResult``."""
    from geoalign.evaluate.localizer import evaluate

    s = open_store(store)
    net, cfg, modality = load_model(model, modality=modality, preset=preset)
    source = resolve_labels(s, labels, modality, orthophoto=model_orthophoto(net))
    result = evaluate(
        s,
        net,
        source,
        modality,
        cfg,
        progress=progress or NullProgress(),
        seed=seed,
        max_samples=max_samples,
        device=device,
    )
    label = name or safe_name(f"localize-{Path(model).name}-{Path(labels).stem}-{modality}")
    result.write(Path(out) if out is not None else s.stage_dir("reports"), label)
    return result


def localize_spin(
    *,
    store: StoreLike,
    model: str | os.PathLike,
    run: str,
    spin: int,
    labels: str = "truth",
    modality: str | None = None,
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    figure: str | os.PathLike | None = None,
    preset: str = "demo",
):
    """Localize the window ending at spin ``spin`` of ``run`` from the label pose moved by
    ``offset`` (m, m, deg); returns the ``WindowLocalization`` (estimate in the prior frame,
    prior and pose in the local map frame, figure)."""
    from geoalign.localize.infer import localize_window
    from geoalign.localize.online import OnlineRasterBuilder
    from geoalign.localize.raster import AerialMaps

    s = open_store(store)
    net, cfg, modality = load_model(model, modality=modality, preset=preset)
    source = resolve_labels(s, labels, modality, orthophoto=model_orthophoto(net))
    t_spin = s.spins(run).timestamps
    if not 0 <= spin < len(t_spin):
        raise GeoalignError(f"spin {spin} out of range: run {run} has {len(t_spin)} spins")
    T, _, inside = source.run(run).at(t_spin[[spin]])
    if not inside[0]:
        raise GeoalignError(f"run {run} spin {spin} lies outside the labels' time span")
    prior = se2.compose(se2.from_se3(T[0]), np.array([offset[0], offset[1], np.radians(offset[2])]))
    return localize_window(
        net,
        builder=OnlineRasterBuilder(s, source, cfg),
        maps=AerialMaps(source.dsm, source.rgb, source.origin),
        run=run,
        spin=spin,
        prior=prior,
        z=float(T[0][2, 3]),
        figure=figure,
    )


def track_run(
    *,
    store: StoreLike,
    model: str | os.PathLike,
    run: str,
    labels: str = "vehicle-to-map",
    start_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    out: str | os.PathLike | None = None,
    sigma: str = "calibrated",
    config=None,
    modality: str | None = None,
    preset: str = "demo",
    first_spin: int | None = None,
    last_spin: int | None = None,
    figure: bool = True,
    progress: Progress | None = None,
):
    """Track ``run`` window by window (geoalign.track) from the label pose at its first window
    moved by ``start_offset`` (m, m, deg); ``sigma="calibrated"`` scales the model's sigma by its
    ``calibration.json`` (computed on its validation split and stored when missing). Writes
    ``trajectory.tum``, ``trajectory.parquet``, ``report.json`` and ``track.png`` into ``out``
    (default: the store's ``reports/track-<run>-<model>``); returns the ``TrackRunResult``."""
    from geoalign.evaluate.track import run_track

    s = open_store(store)
    if run not in s.run_names:
        raise GeoalignError(f"unknown run {run!r}; the store has {', '.join(s.run_names)}")
    net, _, modality = load_model(model, modality=modality, preset=preset)
    source = resolve_labels(s, labels, modality, orthophoto=model_orthophoto(net))
    model_dir = None if str(model) == "baseline" else Path(model)
    name = safe_name(f"track-{run}-{Path(model).name}")
    return run_track(
        s,
        net,
        source,
        run,
        Path(out) if out is not None else s.stage_dir("reports", name),
        model_dir=model_dir,
        start_offset=start_offset,
        sigma=sigma,
        config=config,
        first_spin=first_spin,
        last_spin=last_spin,
        figure=figure,
        progress=progress or NullProgress(),
    )
