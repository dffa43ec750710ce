"""The graph stage: build, evaluate against truth when there is one, and write
``graphs/self_consistent/`` (poses with sigmas, loop report, report.json, meta.json, TUM/KITTI)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.graph.build import GraphResult, build_self_consistent_graph
from geoalign.graph.loops import LoopClosure
from geoalign.graph.nodes import RunNodes
from geoalign.graph.config import GraphConfig
from geoalign.graph.export import write_trajectories
from geoalign.evaluate.trajectory_metrics import absolute_errors, consistency, pass_pairs, rms
from geoalign.io.stage import digest_config, digest_files, is_current, read_stage_meta, stage_meta, stage_output, write_json
from geoalign.io.store import DatasetStore
from geoalign.io.tables import columns_to_covariances, covariances_to_columns, poses_to_columns, read_table, write_table
from geoalign.progress import Progress

STAGE = ("graphs", "self_consistent")
SIGMA_COLUMNS = ("sigma_rx", "sigma_ry", "sigma_rz", "sigma_tx", "sigma_ty", "sigma_tz")


def graph_inputs(store: DatasetStore, cfg: GraphConfig) -> dict[str, str]:
    files = [store.root / "dataset.yaml"] + [p for r in store.run_names for p in (store.root / "runs" / r).rglob("*") if p.is_file()]
    return {"store": digest_files(files), "config": digest_config(dataclasses.asdict(cfg))}


def run_graph_stage(store: DatasetStore, cfg: GraphConfig, progress: Progress,
                    force: bool = False, name: str = STAGE[1]) -> dict[str, Any]:
    """Build (unless current) and save the graph; returns its report."""
    out = store.stage_dir(STAGE[0], name)
    inputs = graph_inputs(store, cfg)
    if not force and is_current(out, inputs):
        return read_stage_meta(out)["report"]
    result = build_self_consistent_graph(store, cfg, progress)
    report = graph_report(store, result)
    with stage_output(out) as tmp:
        write_table(tmp / "poses.parquet", poses_columns(store, result))
        write_table(tmp / "loop_closures.parquet", loop_columns(store, result))
        write_trajectories(tmp, store.run_names, [r.t for r in result.runs], result.T)
        write_json(tmp / "report.json", report)
        write_json(tmp / "meta.json", {**stage_meta(dataclasses.asdict(cfg), inputs, result.timings), "report": report})
        if store.has_truth:
            from geoalign.graph.figure import draw_graph

            draw_graph(store, result, tmp / "graph.png")
    return report


def poses_columns(store: DatasetStore, result: GraphResult) -> dict[str, np.ndarray]:
    return pose_table(result.runs, result.T, result.sigma)


def pose_table(runs: list[RunNodes], T: list[np.ndarray], sigma: list[np.ndarray]) -> dict[str, np.ndarray]:
    """The poses.parquet schema of every graph-like stage: run, node, spin, t, pose, sigmas."""
    cols: dict[str, list] = {}
    for run, T_run, sig in zip(runs, T, sigma):
        part = {"run": np.full(len(run), run.run), "node": np.arange(len(run)), "spin": run.spin,
                **poses_to_columns(run.t, T_run), **{c: sig[:, i] for i, c in enumerate(SIGMA_COLUMNS)}}
        for k, v in part.items():
            cols.setdefault(k, []).append(np.asarray(v))
    return {k: np.concatenate(v) for k, v in cols.items()}


def loop_columns(store: DatasetStore, result: GraphResult) -> dict[str, np.ndarray]:
    names = store.run_names
    L = result.loops
    pruned = set(result.pruned)
    status = ["pruned" if i in pruned else ("accepted" if lc.accepted else "rejected") for i, lc in enumerate(L)]
    return {
        "run_a": np.array([names[lc.run_a] for lc in L], dtype=object), "node_a": np.array([lc.node_a for lc in L], dtype=np.int64),
        "run_b": np.array([names[lc.run_b] for lc in L], dtype=object), "node_b": np.array([lc.node_b for lc in L], dtype=np.int64),
        "status": np.array(status, dtype=object), "reason": np.array([lc.reason for lc in L], dtype=object),
        "inlier_ratio": np.array([lc.inlier_ratio for lc in L]), "jump_m": np.array([lc.jump_m for lc in L]),
        "degenerate": np.array([lc.degenerate for lc in L]), "injected": np.array([lc.injected for lc in L]),
        **{f"T_{c}": v for c, v in poses_to_columns(np.zeros(len(L)), np.array([lc.T_a_b for lc in L]).reshape(-1, 4, 4)).items() if c != "t"},
        **covariances_to_columns(np.array([lc.covariance for lc in L])),
    }


def read_loop_closures(store: DatasetStore, name: str = STAGE[1]) -> list[LoopClosure]:
    """The accepted (not pruned) loop closures of a saved graph, ready to go back into a graph."""
    from geoalign.io.tables import columns_to_poses

    from geoalign.errors import GeoalignError

    path = Path(store.stage_dir(STAGE[0], name)) / "loop_closures.parquet"
    cols = read_table(path, ["status", "run_a", "node_a", "run_b", "node_b"])
    if "T_x" not in cols:
        raise GeoalignError(f"{path} was written by an older geoalign without the loop measurements; "
                            "rebuild the graph with `geoalign graph DIR --force`")
    keep = cols["status"] == "accepted"
    runs = store.run_names
    _, T = columns_to_poses({"t": np.zeros(int(keep.sum())), **{c: cols[f"T_{c}"][keep] for c in ("x", "y", "z", "qx", "qy", "qz", "qw")}})
    cov = columns_to_covariances({k: v[keep] for k, v in cols.items()})
    out = []
    for n, i in enumerate(np.flatnonzero(keep)):
        out.append(LoopClosure(runs.index(cols["run_a"][i]), int(cols["node_a"][i]), runs.index(cols["run_b"][i]),
                               int(cols["node_b"][i]), T[n], cov[n], True, "", float(cols["inlier_ratio"][i]),
                               float(cols["jump_m"][i]), bool(cols["degenerate"][i])))
    return out


def graph_report(store: DatasetStore, result: GraphResult) -> dict[str, Any]:
    n_acc = sum(1 for i, lc in enumerate(result.loops) if lc.accepted and i not in result.pruned)
    report: dict[str, Any] = {
        "nodes": result.nodes, "runs": len(result.runs),
        "loop_closures_accepted": n_acc,
        "loop_closures_rejected": len(result.loops) - n_acc,
        "loop_closures_pruned": len(result.pruned),
        "median_sigma_xy_m": float(np.median(np.concatenate([s[:, 3:5] for s in result.sigma]))),
        "odometry_scale": {r.run: r.scale for r in result.runs},  # fitted (1.0 when not refined)
        "timings_s": result.timings,
    }
    if store.has_truth:
        report.update(truth_report(store, [r.t for r in result.runs], result.T))
    return report


def truth_report(store: DatasetStore, t: list[np.ndarray], T: list[np.ndarray]) -> dict[str, float]:
    """Consistency between passes and absolute error, against world and map-frame truth."""
    from geoalign.sim.truth import SimTruth

    truth = SimTruth.of(store)
    T_world = [truth.world_poses_at(r, ti) for r, ti in zip(store.run_names, t)]
    T_map = [truth.map_poses_at(r, ti) for r, ti in zip(store.run_names, t)]
    pairs = pass_pairs(t, T_world)
    c_m, c_deg = consistency(T, T_world, pairs)
    err_w = np.concatenate([absolute_errors(Te, Tw)[0] for Te, Tw in zip(T, T_world)])
    err_m, yaw_m = (np.concatenate(x) for x in zip(*[absolute_errors(Te, Tm) for Te, Tm in zip(T, T_map)]))
    return {"consistency_rms_m": c_m, "consistency_rms_deg": c_deg, "consistency_pairs": len(pairs),
            "abs_error_rms_m": rms(err_w), "abs_error_map_rms_m": rms(err_m), "abs_yaw_error_map_rms_deg": rms(yaw_m)}


def read_graph_poses(store: DatasetStore, name: str = STAGE[1], kind: str = STAGE[0]) -> dict[str, dict[str, np.ndarray]]:
    """Per run: t, T (K,4,4), sigma (K,6), spin — a saved graph-like stage, for the later stages."""
    from geoalign.errors import GeoalignError
    from geoalign.io.tables import columns_to_poses

    path = Path(store.stage_dir(kind, name)) / "poses.parquet"
    if not path.is_file():
        hint = "run `geoalign graph DIR` first" if kind == "graphs" else f"run the {name} stage first"
        raise GeoalignError(f"{path} not found: {hint}")
    cols = read_table(path, ["run", "node", "spin", *SIGMA_COLUMNS])
    out = {}
    for run in store.run_names:
        m = cols["run"] == run
        t, T = columns_to_poses({k: v[m] for k, v in cols.items()})
        out[run] = {"t": t, "T": T, "sigma": np.column_stack([cols[c][m] for c in SIGMA_COLUMNS]), "spin": cols["spin"][m]}
    return out
