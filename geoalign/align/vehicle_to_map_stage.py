"""The vehicle-to-map stage: register nodes (resumable), solve the map-consistent graph, report,
and write ``aligned/vehicle_to_map/`` (poses with sigmas, per-node report, report.json, meta.json,
figures)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.align.vehicle_to_map import (NodeResult, VehicleToMapConfig, correction, degenerate_nodes, map_consistent_graph,
                                           register_all, with_degenerate_reregistered)
from geoalign.errors import GeoalignError
from geoalign.evaluate.metrics import vehicle_frame_errors
from geoalign.geometry import arc_length
from geoalign.graph.config import GraphConfig
from geoalign.evaluate.trajectory_metrics import absolute_errors, rms
from geoalign.graph.nodes import RunNodes, run_nodes
from geoalign.graph.stage import STAGE as GRAPH_STAGE
from geoalign.graph.stage import pose_table, read_graph_poses, read_loop_closures
from geoalign.io.stage import digest_config, digest_files, is_current, read_stage_meta, stage_meta, stage_output, write_json
from geoalign.io.store import DatasetStore
from geoalign.io.tables import columns_to_covariances, columns_to_poses, covariances_to_columns, poses_to_columns, read_table, write_table
from geoalign.progress import Progress

STAGE = ("aligned", "vehicle_to_map")
_FLUSH_EVERY = 25


def run_vehicle_to_map_stage(store: DatasetStore, graph_cfg: GraphConfig, cfg: VehicleToMapConfig, progress: Progress,
                             force: bool = False) -> dict[str, Any]:
    out = store.stage_dir(*STAGE)
    sc_dir = store.stage_dir(*GRAPH_STAGE)
    sc = read_graph_poses(store)
    inputs = {"self_consistent": digest_files([sc_dir / "poses.parquet", sc_dir / "loop_closures.parquet"]),
              "config": digest_config(dataclasses.asdict(cfg))}
    if not force and is_current(out, inputs):
        return read_stage_meta(out)["report"]
    runs = _nodes_like_saved(store, graph_cfg, sc)
    T_sc = [sc[r.run]["T"] for r in runs]
    work = out.parent / f".{STAGE[1]}.work"
    results = register_all(store, runs, T_sc, cfg, _load_work(work, inputs), progress, _Flusher(work, inputs))
    loops = read_loop_closures(store)
    first_pass = results
    results, again = with_degenerate_reregistered(store, runs, T_sc, loops, first_pass, graph_cfg, cfg, progress)
    poses, sigmas, pruned = map_consistent_graph(runs, T_sc, loops, results, graph_cfg, cfg)
    # the degenerate places are the first pass's (a rerun may come back well constrained); reruns
    # replace accepted results only, so the counts are the same
    report = v2m_report(store, runs, T_sc, poses, sigmas, first_pass, pruned, cfg.tau_s)
    with stage_output(out) as tmp:
        write_table(tmp / "poses.parquet", pose_table(runs, poses, sigmas))
        write_table(tmp / "nodes.parquet", node_table(runs, T_sc, poses, results, pruned, again,
                                                      [u.degenerate for u in first_pass]))
        write_json(tmp / "report.json", report)
        write_json(tmp / "meta.json", {**stage_meta(dataclasses.asdict(cfg), inputs, {}), "report": report})
        if store.has_truth:
            from geoalign.align.vehicle_to_map_figure import draw_vehicle_to_map

            draw_vehicle_to_map(store, runs, T_sc, poses, results, cfg, tmp)
    shutil.rmtree(work, ignore_errors=True)
    return report


def _nodes_like_saved(store: DatasetStore, graph_cfg: GraphConfig, sc: dict) -> list[RunNodes]:
    runs = [run_nodes(store, r, graph_cfg) for r in store.run_names]
    for r in runs:
        if len(r) != len(sc[r.run]["t"]) or not np.allclose(r.t, sc[r.run]["t"]):
            raise GeoalignError(f"run {r.run}: the saved self-consistent graph has other nodes than this graph "
                                "config gives; rebuild it with `geoalign graph DIR --force` and the same settings")
    return runs


class _Flusher:
    """Writes finished node results to the work folder in small atomic chunks (for resuming)."""

    def __init__(self, work: Path, inputs: dict[str, str]) -> None:
        self.work, self.inputs, self.buffer = work, inputs, []
        work.mkdir(parents=True, exist_ok=True)
        write_json(work / "inputs.json", inputs)

    def __call__(self, result: NodeResult) -> None:
        self.buffer.append(result)
        if len(self.buffer) >= _FLUSH_EVERY:
            n = len(list(self.work.glob("chunk_*.parquet")))
            write_table(self.work / f"chunk_{n:05d}.parquet", _result_columns(self.buffer))
            self.buffer = []


def _result_columns(results: list[NodeResult]) -> dict[str, np.ndarray]:
    cols = {f.name: np.array([getattr(r, f.name) for r in results], dtype=object if f.type == "str" else None)
            for f in dataclasses.fields(NodeResult) if f.name not in ("T_map_vehicle", "covariance", "feature_centre")}
    cols.update({f"feature_centre_{a}": np.array([r.feature_centre[i] for r in results]) for i, a in enumerate("xyz")})
    cols.update(poses_to_columns(np.zeros(len(results)), np.array([r.T_map_vehicle for r in results])))
    cols.update(covariances_to_columns(np.array([r.covariance for r in results])))
    return cols


def _load_work(work: Path, inputs: dict[str, str]) -> dict[tuple[int, int], NodeResult]:
    """Results of an interrupted run with the same inputs (anything else is discarded)."""
    import json

    if not (work / "inputs.json").is_file() or json.loads((work / "inputs.json").read_text()) != inputs:
        shutil.rmtree(work, ignore_errors=True)
        return {}
    done = {}
    for chunk in sorted(work.glob("chunk_*.parquet")):
        c = read_table(chunk)
        _, T = columns_to_poses(c)
        cov = columns_to_covariances(c)
        for i in range(len(T)):
            r = NodeResult(int(c["run"][i]), int(c["node"][i]), T[i], cov[i], bool(c["accepted"][i]), str(c["reason"][i]),
                           bool(c["degenerate"][i]), str(c["weak_axes"][i]), float(c["inlier_ratio"][i]),
                           float(c["plane_rmse_m"][i]), float(c["jump_m"][i]), float(c["sigma_xy_m"][i]),
                           float(c["range_m"][i]), np.array([c[f"feature_centre_{a}"][i] for a in "xyz"]))
            done[(r.run, r.node)] = r
    return done


def node_table(runs, T_sc, poses, results: list[NodeResult], pruned, again: list[int],
               degenerate: list[bool]) -> dict[str, np.ndarray]:
    """The per-node report; ``again``: indices into ``results`` registered a second time, from the
    map-consistent pose; ``degenerate``: the places flagged (by the first pass)."""
    pr, again_set = set(pruned), set(again)
    corr = np.array([correction(T_sc[u.run][u.node][None], poses[u.run][u.node][None])[0] for u in results])
    status = ["pruned" if (u.run, u.node) in pr else ("accepted" if u.accepted else "rejected") for u in results]
    return {"run": np.array([runs[u.run].run for u in results], dtype=object),
            "node": np.array([u.node for u in results]), "t": np.array([runs[u.run].t[u.node] for u in results]),
            "status": np.array(status, dtype=object), "reason": np.array([u.reason for u in results], dtype=object),
            "degenerate": np.array(degenerate, dtype=bool),
            "weak_axes": np.array([u.weak_axes for u in results], dtype=object),
            "inlier_ratio": np.array([u.inlier_ratio for u in results]),
            "residual_plane_rmse_m": np.array([u.plane_rmse_m for u in results]),
            "sigma_xy_m": np.array([u.sigma_xy_m for u in results]),
            "submap_range_m": np.array([u.range_m for u in results]),
            "registered_again": np.array([i in again_set for i in range(len(results))]),
            "feature_centre_x_m": np.array([u.feature_centre[0] for u in results]),  # vehicle frame
            "feature_centre_y_m": np.array([u.feature_centre[1] for u in results]),
            "correction_dx_m": corr[:, 0], "correction_dy_m": corr[:, 1], "correction_dyaw_deg": np.rad2deg(corr[:, 2])}


def v2m_report(store: DatasetStore, runs, T_sc, poses, sigmas, results: list[NodeResult], pruned,
               tau_s: float) -> dict[str, Any]:
    accepted = sum(1 for u in results if u.accepted) - len(pruned)
    report: dict[str, Any] = {"nodes": int(sum(len(r) for r in runs)), "registered": len(results),
                              "accepted": accepted, "rejected": len(results) - accepted,
                              "pruned": len(pruned), "degenerate": sum(1 for u in results if u.degenerate)}
    if store.has_truth:
        report.update(_truth(store, runs, T_sc, poses, results, tau_s, sigmas))
    return report


def _truth(store: DatasetStore, runs, T_sc, poses, results: list[NodeResult], tau_s: float,
           sigmas: list[np.ndarray] | None = None) -> dict[str, float]:
    """Errors against the truth in the map frame; with ``sigmas`` also how honest they are: the RMS
    of horizontal error / marginal sigma (body-frame x and y; 1 for honest sigmas)."""
    from geoalign.sim.truth import SimTruth

    truth = SimTruth.of(store)
    T_map = [truth.map_poses_at(r.run, r.t) for r in runs]
    mc = [absolute_errors(P, Tm) for P, Tm in zip(poses, T_map)]
    sc = [absolute_errors(P, Tm) for P, Tm in zip(T_sc, T_map)]
    degenerate = degenerate_nodes(runs, results, tau_s)  # a registration speaks for its submap window
    err = np.concatenate([e for e, _ in mc])
    deg = np.concatenate(degenerate)
    near = np.concatenate([near_flagged(T[:, :3, 3], d, NEIGHBOURS_M) for T, d in zip(T_sc, degenerate)])
    return {"map_consistent_rms_m": rms(err), "map_consistent_rms_deg": rms(np.concatenate([y for _, y in mc])),
            "self_consistent_rms_m": rms(np.concatenate([e for e, _ in sc])),
            "self_consistent_rms_deg": rms(np.concatenate([y for _, y in sc])),
            "map_consistent_rms_m_at_degenerate": rms(err[deg]), "map_consistent_rms_m_elsewhere": rms(err[~deg]),
            "map_consistent_rms_m_near_degenerate": rms(err[near]), **_sigma_honesty(T_map, poses, sigmas, deg)}


def _sigma_honesty(T_map, poses, sigmas, deg: np.ndarray) -> dict[str, float]:
    if sigmas is None:
        return {}
    e = np.concatenate([vehicle_frame_errors(Tm, P)[:, :2] for Tm, P in zip(T_map, poses)])  # along, lateral
    ratio = e / np.concatenate([s[:, 3:5] for s in sigmas])
    return {"map_consistent_error_over_sigma": rms(ratio), "map_consistent_error_over_sigma_at_degenerate": rms(ratio[deg])}


NEIGHBOURS_M = 100.0  # "their neighbours": well-constrained nodes this far along the drive from a degenerate one


def near_flagged(xyz: np.ndarray, flagged: np.ndarray, within_m: float) -> np.ndarray:
    """Unflagged nodes within ``within_m`` of driving distance of a flagged node of the same run."""
    s = arc_length(xyz)
    if not flagged.any():
        return np.zeros(len(s), dtype=bool)
    fs = s[flagged]
    i = np.clip(np.searchsorted(fs, s), 1, len(fs) - 1) if len(fs) > 1 else np.zeros(len(s), dtype=int)
    gap = np.minimum(np.abs(s - fs[i]), np.abs(s - fs[np.maximum(i - 1, 0)]))
    return ~flagged & (gap <= within_m)
