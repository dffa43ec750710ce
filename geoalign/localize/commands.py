"""Plain command functions for the CLI (``geoalign train / evaluate / localize``).

Each parses nothing and prints nothing: it opens the store, resolves names, calls the library
and saves. The typer app registers them; bad input raises ``GeoalignError``.

Label specs: ``truth`` (simulator truth in the map frame), ``world`` (true world poses against
the unaligned aerial data: "no alignment" with perfect vehicle poses), a path to a pose table
(``.parquet``), or the name of a later stage's output (``aligned/<name>/poses.parquet`` or
``graphs/<name>/poses.parquet`` in the store).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.store import DatasetStore
from geoalign.localize import se2
from geoalign.localize.config import check_modality, localizer_preset
from geoalign.localize.labels import (
    LabelSource,
    labels_from_poses_parquet,
    truth_labels,
    world_truth_labels,
)
from geoalign.progress import NullProgress, Progress


# the label-source names -> the stage that holds their poses
LABEL_SOURCES = {"none": "self_consistent", "vehicle-to-map": "vehicle_to_map"}


def resolve_labels(store: DatasetStore, spec: str, modality: str) -> LabelSource:
    """The label source named by ``spec`` (see the module docstring)."""
    check_modality(modality)
    if spec == "truth":
        return truth_labels(store, modality)
    if spec == "world":
        return world_truth_labels(store, modality)
    if spec == "map-to-vehicle":
        return warped_map_labels(store, modality)
    spec = LABEL_SOURCES.get(spec, spec)
    path = Path(spec)
    if path.suffix == ".parquet":
        if not path.is_file():
            raise GeoalignError(f"pose table not found: {path}")
        return labels_from_poses_parquet(store, path, modality)
    for kind in ("aligned", "graphs"):
        candidate = store.stage_dir(kind, spec) / "poses.parquet"
        if candidate.is_file():
            return labels_from_poses_parquet(store, candidate, modality, name=spec)
    raise GeoalignError(f"unknown labels {spec!r}: use truth, world, a .parquet pose table, "
                        f"or a name under {store.root}/aligned or /graphs that holds poses.parquet")


def warped_map_labels(store: DatasetStore, modality: str) -> LabelSource:
    """Map-to-vehicle labels: the self-consistent poses with the aerial rasters warped to them."""
    from geoalign.align.map_to_vehicle_stage import STAGE as M2V
    from geoalign.graph.stage import STAGE as GRAPH
    from geoalign.io.raster import read_raster

    warped, poses = store.stage_dir(*M2V), store.stage_dir(*GRAPH) / "poses.parquet"
    if not (warped / "dsm.tif").is_file() or not poses.is_file():
        raise GeoalignError(f"map-to-vehicle labels need {poses} and {warped}/dsm.tif: run `geoalign graph` "
                            "and `geoalign align --method map-to-vehicle` first")
    rgb = read_raster(warped / "rgb.tif") if "rgb" in modality else None
    return labels_from_poses_parquet(store, poses, modality, name="map-to-vehicle", dsm=read_raster(warped / "dsm.tif"),
                                     rgb=rgb, truth_frame="self-consistent")


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.-") or "model"


def default_model_dir(store: DatasetStore, labels: str, modality: str) -> Path:
    return store.stage_dir("models", _safe_name(f"{Path(labels).stem}-{modality}"))


def train_command(dataset: str | os.PathLike, labels: str = "truth", modality: str = "dsm",
                  out: str | os.PathLike | None = None, steps: int | None = None, preset: str = "demo",
                  seed: int | None = None, device: str | None = None, force: bool = False,
                  progress: Progress | None = None, yaw: str | None = None):
    """Train a localizer; returns the ``TrainResult`` (model in ``out`` or models/<labels>-<modality>).
    ``yaw`` overrides the preset's yaw representation ("rotated" or "polar")."""
    from geoalign.localize.train import train

    store = DatasetStore.open(dataset)
    source = resolve_labels(store, labels, modality)
    overrides = {k: v for k, v in (("steps", steps), ("seed", seed), ("yaw_representation", yaw)) if v is not None}
    if steps is not None and steps < 1:
        raise GeoalignError(f"steps must be >= 1, got {steps}")
    cfg = localizer_preset(preset, **overrides)
    out_dir = Path(out) if out is not None else default_model_dir(store, labels, modality)
    return train(store, source, modality, cfg, out_dir, progress or NullProgress(), device=device, force=force)


def _model_and_config(model: str, modality: str | None, preset: str):
    """(model, cfg, modality) for a trained-model path or ``baseline``."""
    if model == "baseline":
        from geoalign.localize.baseline import NCCBaseline

        modality = check_modality(modality or "dsm")
        cfg = localizer_preset(preset)
        return NCCBaseline(cfg, modality), cfg, modality
    from geoalign.localize.infer import load_localizer

    loaded = load_localizer(model)
    if modality is not None and check_modality(modality) != loaded.modality:
        raise GeoalignError(f"{model} was trained on {loaded.modality!r}, not {modality!r}")
    return loaded, loaded.cfg, loaded.modality


def evaluate_command(dataset: str | os.PathLike, model: str, labels: str = "truth", modality: str | None = None,
                     out: str | os.PathLike | None = None, name: str | None = None, preset: str = "demo",
                     max_samples: int | None = None, seed: int = 0, device: str | None = None,
                     progress: Progress | None = None):
    """Evaluate a trained model (path) or ``baseline`` on the held-out region; writes JSON + Markdown."""
    from geoalign.localize.evaluate import evaluate

    store = DatasetStore.open(dataset)
    net, cfg, modality = _model_and_config(model, modality, preset)
    source = resolve_labels(store, labels, modality)
    result = evaluate(store, net, source, modality, cfg, progress or NullProgress(), seed=seed,
                      max_samples=max_samples, device=device)
    label = name or _safe_name(f"localize-{Path(model).name}-{Path(labels).stem}-{modality}")
    result.write(Path(out) if out is not None else store.stage_dir("reports"), label)
    return result


def localize_command(dataset: str | os.PathLike, model: str, run: str, spin: int, labels: str = "truth",
                     modality: str | None = None, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     figure: str | os.PathLike | None = None, preset: str = "demo"):
    """Localize spin ``spin`` of ``run`` from the label pose moved by ``offset`` (m, m, deg).

    Returns (estimate in the prior frame, prior, estimated pose in the local map frame, figure).
    """
    from geoalign.localize.infer import localization_figure, localize
    from geoalign.localize.raster import AerialMaps, aerial_patch
    from geoalign.localize.samples import OnlineRasterBuilder

    store = DatasetStore.open(dataset)
    net, cfg, modality = _model_and_config(model, modality, preset)
    source = resolve_labels(store, labels, modality)
    t_spin = store.spins(run).timestamps
    if not 0 <= spin < len(t_spin):
        raise GeoalignError(f"spin {spin} out of range: run {run} has {len(t_spin)} spins")
    T, _, inside = source.run(run).at(t_spin[[spin]])
    if not inside[0]:
        raise GeoalignError(f"run {run} spin {spin} lies outside the labels' time span")
    online = OnlineRasterBuilder(store, source, cfg).build(run, spin)
    delta = np.array([offset[0], offset[1], np.radians(offset[2])])
    prior = se2.compose(se2.from_se3(T[0]), delta)
    patch = aerial_patch(AerialMaps(source.dsm, source.rgb, source.origin), prior, float(T[0][2, 3]), modality, cfg)
    est = localize(net, online, patch)
    pose = se2.compose(prior, np.array(est[:3]))
    fig = localization_figure(net, online, patch, figure) if figure is not None else None
    return est, prior, pose, fig
