"""The vehicle-to-map stage: register nodes (resumable), solve the map-consistent graph, and write
``aligned/vehicle_to_map/`` (poses.parquet with sigmas, nodes.parquet, first_pass.parquet,
coarse_start.parquet, corrections.png, overlay.png, report.json, config.yaml, meta.json; where the
store has an orthophoto: rgb.tif, that orthophoto aligned to the map-consistent poses, with
orthophoto_shift.tif, orthophoto_windows.parquet and orthophoto.png).

The report holds what can be measured without truth; a truth ``judge`` (evaluate/truth/) adds
errors against the simulator's truth when the caller passes one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.align.coarse_start import CoarseStart, coarse_start, moved_graph
from geoalign.align.node_result import NodeResult
from geoalign.align.orthophoto import OrthophotoAlignment, align_orthophoto, write_orthophoto_alignment
from geoalign.align.vehicle_to_map import (
    VehicleToMapConfig,
    correction,
    dsm_target,
    map_consistent_graph,
    node_submap,
    register_all,
    registration_nodes,
    with_degenerate_reregistered,
)
from geoalign.align.vehicle_to_map_figure import draw_vehicle_to_map
from geoalign.config import to_dict
from geoalign.errors import GeoalignError
from geoalign.graph.config import GraphConfig, digest_fields
from geoalign.graph.stage import SelfConsistentGraph, load_self_consistent, read_trajectories
from geoalign.io.checkpoint import Checkpoint
from geoalign.io.digests import digest_files
from geoalign.io.meta import AERIAL_FILES
from geoalign.io.stage import STAGES, Judge, Stage, StageOutcome, digest_config
from geoalign.io.store import DatasetStore
from geoalign.io.tables import read_table, write_table
from geoalign.parallel import Executor, ExecutorConfig, using
from geoalign.progress import Progress
from geoalign.registration.dsm_target import RegistrationDsm
from geoalign.types import TrajectorySet

SPEC = STAGES["vehicle-to-map"]
_FLUSH_EVERY = 25


@dataclass(frozen=True)
class VehicleToMapResult:
    """The map-consistent graph and the registrations behind it."""

    sc: SelfConsistentGraph
    poses: list[np.ndarray]  # per run (K,4,4) map-consistent T_map_vehicle
    sigmas: list[np.ndarray]  # per run (K,6) marginal 1-sigma
    results: list[NodeResult]  # the registrations as the final graph took them
    first_pass: list[NodeResult]  # before the degenerate nodes were registered again (their places)
    pruned: list[tuple[int, int]]  # (run, node) of registrations the robust solve dropped
    again: list[int]  # indices into ``results`` registered a second time
    cfg: VehicleToMapConfig
    coarse: CoarseStart | None = None  # where the registrations started (align/coarse_start.py)
    target: RegistrationDsm | None = None  # the DSM registered against (registration/dsm_target.py)
    orthophoto: OrthophotoAlignment | None = None  # the orthophoto moved onto the poses (align/orthophoto.py)

    def trajectories(self) -> TrajectorySet:
        runs = self.sc.runs
        return TrajectorySet.of(
            [r.run for r in runs], [r.t for r in runs], self.poses, self.sigmas, [r.spin for r in runs]
        )


def run_vehicle_to_map_stage(
    store: DatasetStore,
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    progress: Progress,
    *,
    force: bool = False,
    judge: Judge | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> StageOutcome:
    """``executor``: where the registrations run (parallel/; default: in this process)."""
    out = store.root / SPEC.relative
    read_trajectories(store)  # first: a missing graph is a clear error, not a missing file
    store.require_aerial("vehicle-to-map alignment")
    inputs = vehicle_to_map_inputs(store, cfg, graph_cfg)
    work = out.parent / f".{SPEC.folder}.work"
    stage = Stage(
        out=out,
        inputs=inputs,
        config={"graph": to_dict(graph_cfg), "vehicle_to_map": to_dict(cfg)},
        compute=lambda: align_vehicle_to_map(
            store, graph_cfg, cfg, progress, work=work, inputs=inputs, executor=executor
        ),
        write=lambda result, tmp: write_vehicle_to_map(store, result, tmp),
        store_root=store.root,
        name=SPEC.name,
        work=work,
    )
    return stage.run(force=force, judge=judge)


def vehicle_to_map_inputs(store: DatasetStore, cfg: VehicleToMapConfig, graph_cfg: GraphConfig) -> dict[str, str]:
    """The stage's freshness key: the saved graph, the aerial DSM and its points (by content: the
    target may be gridded from them), its config and the graph's."""
    sc_dir = store.root / STAGES["graph"].relative
    return {
        "self_consistent": digest_files(
            [sc_dir / "poses.parquet", sc_dir / "loop_closures.parquet"], store_root=store.root
        ),
        "aerial": digest_files(
            [
                store.root / AERIAL_FILES[k]
                for k in ("dsm", "dsm_points", "rgb")
                if (store.root / AERIAL_FILES[k]).is_file()
            ],
            store_root=store.root,
        ),
        "config": digest_config(dataclasses.asdict(cfg)),
        "graph_config": digest_config(digest_fields(graph_cfg)),  # its noise models shape the solve
    }


def align_vehicle_to_map(
    store: DatasetStore,
    graph_cfg: GraphConfig,
    cfg: VehicleToMapConfig,
    progress: Progress,
    *,
    work: Path | None = None,
    inputs: dict[str, str] | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> VehicleToMapResult:
    """Register every ``cfg.every``-th node to the DSM and solve the map-consistent graph; with
    ``work``, finished registrations are flushed there and an interrupted run with the same
    ``inputs`` resumes from them."""
    sc = load_self_consistent(store, graph_cfg)
    start = coarse_start(
        store,
        sc,
        registration_nodes(sc, cfg),
        lambda r, k, range_m: node_submap(store, sc.runs[r].run, sc.runs[r].t, sc.T[r], k, cfg, range_m),
        cfg.coarse,
        progress,
    )
    checkpoint = registrations_checkpoint(work, inputs or {}) if work is not None else None
    done = checkpoint.load() if checkpoint is not None else {}
    record = checkpoint.record if checkpoint is not None else None
    target = dsm_target(store, start.sc.T, cfg)  # built once for both passes
    with using(executor) as ex:  # one pool (or Ray) for both passes
        first_pass = register_all(
            store,
            start.sc,
            cfg,
            done=done,  # type: ignore[arg-type]
            progress=progress,
            on_result=record,
            executor=ex,
            target=target,
        )
        results, again = with_degenerate_reregistered(store, start.sc, first_pass, graph_cfg, cfg, progress, ex, target)
        # a graph above GraphConfig.partition_above_nodes solves its partitions on the same executor
        poses, sigmas, pruned = map_consistent_graph(
            start.sc, results, graph_cfg, cfg, executor=ex, target_from_points=target[1].from_points
        )
    result = VehicleToMapResult(sc, poses, sigmas, results, first_pass, pruned, again, cfg, start, target[1])
    if cfg.orthophoto.enabled and "rgb" in store.meta.aerial:
        trajectories = result.trajectories()
        moved = align_orthophoto(store, {tr.run: (tr.t, tr.T) for tr in trajectories}, cfg.orthophoto, progress)
        result = dataclasses.replace(result, orthophoto=moved)
    return result


def write_vehicle_to_map(store: DatasetStore, result: VehicleToMapResult, folder: Path) -> dict[str, Any]:
    result.trajectories().write(folder / "poses.parquet")
    write_table(folder / "nodes.parquet", node_table(result))
    write_table(folder / "first_pass.parquet", NodeResult.to_columns(result.first_pass))
    write_table(folder / "coarse_start.parquet", coarse_start_table(result))
    draw_vehicle_to_map(store, result.sc, result.poses, result.results, result.cfg, folder)
    if result.orthophoto is not None:
        write_orthophoto_alignment(store, result.orthophoto, folder)
    return v2m_report(result)


def coarse_start_table(result: VehicleToMapResult) -> dict[str, np.ndarray]:
    """Where the registrations started: the coarse start's offset at every node of every run."""
    runs = result.sc.runs
    offsets = result.coarse.offsets if result.coarse is not None else [np.zeros((len(r), 3)) for r in runs]
    return {
        "run": np.concatenate([np.full(len(r), r.run, dtype=object) for r in runs]),
        "node": np.concatenate([np.arange(len(r)) for r in runs]),
        "dx_m": np.concatenate([d[:, 0] for d in offsets]),
        "dy_m": np.concatenate([d[:, 1] for d in offsets]),
        "dyaw_rad": np.concatenate([d[:, 2] for d in offsets]),
    }


def read_first_pass(store: DatasetStore, graph_cfg: GraphConfig) -> tuple[SelfConsistentGraph, list[NodeResult]]:
    """The stage's first pass as written: the self-consistent graph (``graph_cfg``, the stage's)
    moved by the coarse start, where the registrations started, and the registrations before the
    degenerate ones were run again (step 5), in node order. For scripts and tests that study a
    pass without registering it again."""
    folder = store.stage_dir("aligned", "vehicle_to_map")
    if not (folder / "first_pass.parquet").is_file() or not (folder / "coarse_start.parquet").is_file():
        raise GeoalignError(
            f"{folder} holds no first pass: run `geoalign align {store.root} --method vehicle-to-map` "
            "(with --force where the stage was written before it kept one)"
        )
    sc = load_self_consistent(store, graph_cfg)
    table = read_table(folder / "coarse_start.parquet")
    offsets = []
    for run in sc.runs:
        rows = np.flatnonzero(table["run"] == run.run)
        rows = rows[np.argsort(table["node"][rows])]
        if len(rows) != len(run):
            raise GeoalignError(
                f"{folder}/coarse_start.parquet has {len(rows)} nodes of {run.run}, the graph {len(run)}"
            )
        offsets.append(np.column_stack([table["dx_m"][rows], table["dy_m"][rows], table["dyaw_rad"][rows]]))
    return moved_graph(sc, offsets), NodeResult.from_columns(read_table(folder / "first_pass.parquet"))


def registrations_checkpoint(work: Path, inputs: dict[str, str]) -> Checkpoint[NodeResult]:
    """Where finished registrations wait for a resumed run: flushed every 25 nodes."""
    return Checkpoint(
        work,
        inputs,
        to_columns=NodeResult.to_columns,
        from_columns=NodeResult.from_columns,
        key=lambda r: (r.run, r.node),
        every=_FLUSH_EVERY,
    )


def node_table(result: VehicleToMapResult) -> dict[str, np.ndarray]:
    """The per-node report: the registrations as the final graph took them; ``registered_again``:
    registered a second time, from the map-consistent pose; ``degenerate``: the places the first
    pass flagged."""
    runs, T_sc, poses, results = result.sc.runs, result.sc.T, result.poses, result.results
    pr, again_set = set(result.pruned), set(result.again)
    corr = np.array([correction(T_sc[u.run][u.node][None], poses[u.run][u.node][None])[0] for u in results])
    status = ["pruned" if (u.run, u.node) in pr else ("accepted" if u.accepted else "rejected") for u in results]
    return {
        "run": np.array([runs[u.run].run for u in results], dtype=object),
        "node": np.array([u.node for u in results]),
        "t": np.array([runs[u.run].t[u.node] for u in results]),
        "status": np.array(status, dtype=object),
        "reason": np.array([u.reason for u in results], dtype=object),
        "degenerate": np.array([u.degenerate for u in result.first_pass], dtype=bool),
        "weak_axes": np.array([u.weak_axes for u in results], dtype=object),
        "inlier_ratio": np.array([u.inlier_ratio for u in results]),
        "residual_plane_rmse_m": np.array([u.plane_rmse_m for u in results]),
        "sigma_xy_m": np.array([u.sigma_xy_m for u in results]),
        "submap_range_m": np.array([u.range_m for u in results]),
        "registered_again": np.array([i in again_set for i in range(len(results))]),
        "feature_centre_x_m": np.array([u.feature_centre[0] for u in results]),  # vehicle frame
        "feature_centre_y_m": np.array([u.feature_centre[1] for u in results]),
        "correction_dx_m": corr[:, 0],
        "correction_dy_m": corr[:, 1],
        "correction_dyaw_deg": np.rad2deg(corr[:, 2]),
    }


def v2m_report(result: VehicleToMapResult) -> dict[str, Any]:
    """Counts of the first pass (reruns replace accepted results only, so they are the same)."""
    first = result.first_pass
    accepted = sum(1 for u in first if u.accepted) - len(result.pruned)
    return {
        "nodes": int(sum(len(r) for r in result.sc.runs)),
        "registered": len(first),
        "accepted": accepted,
        "rejected": len(first) - accepted,
        "pruned": len(result.pruned),
        "degenerate": sum(1 for u in first if u.degenerate),
        **(result.coarse.report() if result.coarse is not None else {}),
        **(target_report(result.target) if result.target is not None else {}),
        **(result.orthophoto.report() if result.orthophoto is not None else {}),
    }


def target_report(dsm: RegistrationDsm) -> dict[str, Any]:
    """What the registrations ran against: the DSM as it is, or its airborne points gridded finer."""
    return {
        "target": "airborne points, nearest per cell" if dsm.from_points else "DSM",
        "target_cell_m": float(max(dsm.raster.resolution)),
        "target_point_spacing_m": dsm.point_spacing_m,
        "target_covariance_factor": dsm.covariance_factor,
    }
