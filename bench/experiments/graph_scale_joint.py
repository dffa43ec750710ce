"""The self-consistent graph's odometry scale, fitted to each solve or solved with the poses
(docs/notes/graph.md, "The scale solved with the poses").

    .venv/bin/python bench/experiments/graph_scale_joint.py STORE [VARIANT ...]

VARIANT is ``joint:N`` (the default, `scale_joint`) or ``fit:N`` (the scale fitted to each solve,
``scale_joint=False``) with N scale refinements; default ``fit:3 fit:20 joint:1 joint:3``. STORE
must hold simulator truth. For each variant the graph is built (loop closures included) and this
prints each run's fitted scale, the solved trajectory's length against the truth's (the scale
error left in the self-consistent frame, least squares over every increment), and the graph
report's consistency between passes and absolute error.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from geoalign.evaluate.truth.graph import graph_truth_report  # noqa: E402
from geoalign.graph.build import build_self_consistent_graph  # noqa: E402
from geoalign.graph.config import GraphConfig  # noqa: E402
from geoalign.graph.nodes import fitted_scale  # noqa: E402
from geoalign.graph.stage import graph_report  # noqa: E402
from geoalign.io.store import DatasetStore  # noqa: E402
from geoalign.sim.truth import SimTruth  # noqa: E402


def config_of(variant: str) -> GraphConfig:
    kind, n = variant.split(":")
    if kind not in ("fit", "joint"):
        sys.exit(f"unknown variant {variant!r}: joint:N or fit:N")
    return GraphConfig(scale_joint=kind == "joint", scale_refinements=int(n))


def main(root: Path, variants: list[str]) -> None:
    store = DatasetStore.open(root)
    truth = SimTruth.of(store)
    for variant in variants:
        result = build_self_consistent_graph(store, config_of(variant))
        report = {**graph_report(result), **graph_truth_report(store, [r.t for r in result.runs], result.T)}
        scales = ", ".join(f"{100 * (r.scale - 1):+.3f}" for r in result.runs)
        left = ", ".join(
            f"{100 * (fitted_scale(truth.world_poses_at(r.run, r.t), T) - 1):+.3f}"
            for r, T in zip(result.runs, result.T)
        )
        print(
            f"{variant:9s} fitted scale - 1 [%]: {scales} | solved vs true length - 1 [%]: {left} | "
            f"consistency {report['consistency_rms_m']:.4f} m, absolute {report['abs_error_rms_m']:.3f} m",
            flush=True,
        )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), sys.argv[2:] or ["fit:3", "fit:20", "joint:1", "joint:3"])
