"""The graph stage: build the self-consistent graph and write ``graphs/self_consistent/``
(poses.parquet with marginal sigmas, loop_closures.parquet, TUM/KITTI trajectories, graph.png,
report.json, config.yaml, meta.json); and read a saved graph back for the later stages.

The report holds what can be measured without truth; a truth ``judge`` (evaluate/truth/) adds
errors against the simulator's truth when the caller passes one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geoalign.config import to_dict
from geoalign.errors import GeoalignError
from geoalign.graph.build import GraphResult, build_self_consistent_graph
from geoalign.graph.config import GraphConfig, digest_fields
from geoalign.graph.export import write_trajectories
from geoalign.graph.figure import draw_graph
from geoalign.graph.loops import LoopClosure
from geoalign.graph.nodes import RunNodes, run_nodes
from geoalign.io.checkpoint import Checkpoint
from geoalign.io.digests import digest_files
from geoalign.io.stage import STAGES, Judge, Stage, StageOutcome, digest_config
from geoalign.io.store import DatasetStore
from geoalign.io.tables import (
    columns_to_covariances,
    columns_to_poses,
    covariances_to_columns,
    poses_to_columns,
    read_table,
    write_table,
)
from geoalign.parallel import Executor, ExecutorConfig
from geoalign.progress import Progress
from geoalign.types import TrajectorySet

SPEC = STAGES["graph"]


def graph_inputs(store: DatasetStore, cfg: GraphConfig) -> dict[str, str]:
    files = [store.root / "dataset.yaml"] + [
        p for r in store.run_names for p in (store.root / "runs" / r).rglob("*") if p.is_file()
    ]
    return {"store": digest_files(files, store_root=store.root), "config": digest_config(digest_fields(cfg))}


def run_graph_stage(
    store: DatasetStore,
    cfg: GraphConfig,
    progress: Progress,
    *,
    force: bool = False,
    judge: Judge | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> StageOutcome:
    """Build (unless current) and save the self-consistent graph; the loop closures' registrations
    are checkpointed, so an interrupted graph resumes (``force`` starts clean); ``executor`` runs
    them (parallel/; default: in this process)."""
    inputs = graph_inputs(store, cfg)
    checkpoint = loops_checkpoint(store.root / SPEC.kind / f".{SPEC.folder}.work", inputs)
    stage = Stage(
        out=store.root / SPEC.relative,
        inputs=inputs,
        config={"graph": to_dict(cfg)},
        compute=lambda: build_self_consistent_graph(store, cfg, progress, checkpoint=checkpoint, executor=executor),
        write=lambda result, tmp: write_graph(store, result, tmp),
        store_root=store.root,
        name=SPEC.name,
        work=checkpoint.work,
    )
    return stage.run(force=force, judge=judge)


def loops_checkpoint(work: Path, inputs: dict[str, str]) -> Checkpoint[LoopClosure]:
    """Where verified loop closures wait for a resumed run: flushed every 25 candidates."""
    return Checkpoint(
        work,
        inputs,
        to_columns=LoopClosure.to_columns,
        from_columns=LoopClosure.from_columns,
        key=lambda lc: lc.key,
        every=25,
    )


def write_graph(store: DatasetStore, result: GraphResult, folder: Path) -> dict[str, Any]:
    """The graph's files into ``folder``; returns its report."""
    trajectories = result.trajectories()
    trajectories.write(folder / "poses.parquet")
    write_table(folder / "loop_closures.parquet", loop_columns(store.run_names, result))
    write_trajectories(folder, trajectories)
    draw_graph(result, folder / "graph.png")
    return graph_report(result)


def loop_columns(names: list[str], result: GraphResult) -> dict[str, np.ndarray]:
    L = result.loops
    pruned = set(result.pruned)
    status = ["pruned" if i in pruned else ("accepted" if lc.accepted else "rejected") for i, lc in enumerate(L)]
    T_cols = poses_to_columns(np.zeros(len(L)), np.array([lc.T_a_b for lc in L]).reshape(-1, 4, 4))
    return {
        "run_a": np.array([names[lc.run_a] for lc in L], dtype=object),
        "node_a": np.array([lc.node_a for lc in L], dtype=np.int64),
        "run_b": np.array([names[lc.run_b] for lc in L], dtype=object),
        "node_b": np.array([lc.node_b for lc in L], dtype=np.int64),
        "status": np.array(status, dtype=object),
        "reason": np.array([lc.reason for lc in L], dtype=object),
        "inlier_ratio": np.array([lc.inlier_ratio for lc in L]),
        "jump_m": np.array([lc.jump_m for lc in L]),
        "degenerate": np.array([lc.degenerate for lc in L]),
        "injected": np.array([lc.injected for lc in L]),
        **{f"T_{c}": v for c, v in T_cols.items() if c != "t"},
        **covariances_to_columns(np.array([lc.covariance for lc in L])),
    }


def graph_report(result: GraphResult) -> dict[str, Any]:
    """What a graph says about itself, with or without truth."""
    n_acc = sum(1 for i, lc in enumerate(result.loops) if lc.accepted and i not in result.pruned)
    return {
        "nodes": result.nodes,
        "runs": len(result.runs),
        "loop_closures_accepted": n_acc,
        "loop_closures_rejected": len(result.loops) - n_acc,
        "loop_closures_pruned": len(result.pruned),
        "median_sigma_xy_m": float(np.median(np.concatenate([s[:, 3:5] for s in result.sigma]))),
        **gnss_residuals(result),
        "odometry_scale": {r.run: r.scale for r in result.runs},  # fitted (1.0 when not refined)
        # taken out of the odometry (0 unless GraphConfig.fit_yaw_rate_bias)
        "odometry_yaw_rate_bias_dps": {r.run: float(np.rad2deg(r.yaw_rate_bias_rps)) for r in result.runs},
        "timings_s": result.timings,
    }


def gnss_residuals(result: GraphResult) -> dict[str, float]:
    """How far the graph sits from its GNSS fixes (horizontal, at the nodes with a fix): what a
    store without truth can say about the absolute fit. GNSS bias and multipath are part of it."""
    d = np.concatenate([np.linalg.norm(r.gnss_xyz[:, :2] - T[:, :2, 3], axis=1) for r, T in zip(result.runs, result.T)])
    d = d[np.isfinite(d)]
    if not len(d):
        return {}
    return {"gnss_residual_rms_m": float(np.sqrt(np.mean(d**2))), "gnss_residual_p95_m": float(np.percentile(d, 95))}


def read_loop_closures(store: DatasetStore) -> list[LoopClosure]:
    """The accepted (not pruned) loop closures of the saved graph, ready to go back into a graph."""
    path = store.root / SPEC.relative / "loop_closures.parquet"
    cols = read_table(path, ["status", "run_a", "node_a", "run_b", "node_b"])
    if "T_x" not in cols:
        raise GeoalignError(
            f"{path} was written by an older geoalign without the loop measurements; "
            "rebuild the graph with `geoalign graph DIR --force`"
        )
    keep = cols["status"] == "accepted"
    runs = store.run_names
    _, T = columns_to_poses(
        {"t": np.zeros(int(keep.sum())), **{c: cols[f"T_{c}"][keep] for c in ("x", "y", "z", "qx", "qy", "qz", "qw")}}
    )
    cov = columns_to_covariances({k: v[keep] for k, v in cols.items()})
    out = []
    for n, i in enumerate(np.flatnonzero(keep)):
        out.append(
            LoopClosure(
                runs.index(cols["run_a"][i]),
                int(cols["node_a"][i]),
                runs.index(cols["run_b"][i]),
                int(cols["node_b"][i]),
                T[n],
                cov[n],
                True,
                "",
                float(cols["inlier_ratio"][i]),
                float(cols["jump_m"][i]),
                bool(cols["degenerate"][i]),
            )
        )
    return out


def read_trajectories(store: DatasetStore, stage: str = "graph") -> TrajectorySet:
    """The poses of a finished graph-like stage (``graph`` or ``vehicle-to-map``)."""
    path = store.root / STAGES[stage].relative / "poses.parquet"
    if not path.is_file():
        hint = (
            "run `geoalign graph DIR` first" if stage == "graph" else f"run `geoalign align DIR --method {stage}` first"
        )
        raise GeoalignError(f"{path} not found: {hint}")
    return TrajectorySet.read(path, store.run_names)


@dataclass(frozen=True)
class SelfConsistentGraph:
    """What the alignments take from a saved self-consistent graph: the nodes (as the graph config
    makes them), their solved poses and the accepted loop closures."""

    runs: list[RunNodes]
    poses: TrajectorySet
    loops: list[LoopClosure]

    @property
    def T(self) -> list[np.ndarray]:
        """Per run (index as in ``runs``), the (K,4,4) self-consistent poses."""
        return self.poses.poses


def load_self_consistent(store: DatasetStore, cfg: GraphConfig) -> SelfConsistentGraph:
    """The saved graph with its nodes rebuilt by ``cfg``; an error if they differ from the saved ones."""
    poses = read_trajectories(store)
    runs = [run_nodes(store, r, cfg) for r in store.run_names]
    for r in runs:
        saved = poses[r.run].t
        if len(r) != len(saved) or not np.allclose(r.t, saved):
            raise GeoalignError(
                f"run {r.run}: the saved self-consistent graph has other nodes than this graph "
                "config gives; rebuild it with `geoalign graph DIR --force` and the same settings"
            )
    return SelfConsistentGraph(runs, poses, read_loop_closures(store))
