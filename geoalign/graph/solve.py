"""Solving with gtsam: Levenberg-Marquardt in a thread with a large stack, marginal sigmas."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

import gtsam
import numpy as np

from geoalign.errors import GeoalignError

R = TypeVar("R")


def with_large_stack(fn: Callable[[], R], stack_mb: int) -> R:
    """Run ``fn`` in a thread with a ``stack_mb`` stack: gtsam's elimination recurses deeply and a
    ~10^5-pose graph overflows the default 8 MB main-thread stack (a segfault, not an exception)."""
    box: dict[str, object] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc

    old = threading.stack_size()
    threading.stack_size(stack_mb * 1024 * 1024)
    try:
        t = threading.Thread(target=target, name="gtsam-solve")
        t.start()
        t.join()
    finally:
        threading.stack_size(old)
    if "error" in box:
        raise box["error"]  # type: ignore[misc]
    return box["value"]  # type: ignore[return-value]


def optimize(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int, stack_mb: int
) -> gtsam.Values:
    def solve() -> gtsam.Values:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-7)
        params.setAbsoluteErrorTol(1e-7)
        return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()

    result = with_large_stack(solve, stack_mb)
    if not np.isfinite(graph.error(result)):
        raise GeoalignError("the graph optimisation diverged (non-finite error)")
    return result


def optimize_python_factors(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int,
    stack_mb: int,
    relative_tolerance: float = 1e-7,
) -> gtsam.Values:
    """Gauss-Newton driven from Python, for graphs with many ``gtsam.CustomFactor``: inside
    gtsam's own optimizers each Python factor costs far more than when the graph is linearised
    from here, and the more so the larger the graph (bench/bench_field_solve.py: 6x per iteration
    on demo, 64x on city). A step that raises the error is halved until it does not."""

    def solve() -> gtsam.Values:
        values, error = initial, graph.error(initial)
        for _ in range(max_iterations):
            delta = graph.linearize(values).optimize()
            step = 1.0
            while True:
                trial = values.retract(delta.scale(step))
                trial_error = graph.error(trial)
                if trial_error <= error or step < 1e-3:
                    break
                step /= 2
            if trial_error > error:
                break
            values, done = trial, error - trial_error <= relative_tolerance * max(error, 1e-12)
            error = trial_error
            if done:
                break
        return values

    result = with_large_stack(solve, stack_mb)
    if not np.isfinite(graph.error(result)):
        raise GeoalignError("the graph optimisation diverged (non-finite error)")
    return result


def marginal_sigmas(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list[int], every: int, stack_mb: int
) -> np.ndarray:
    """(K,6) 1-sigma [rx, ry, rz, tx, ty, tz] (body frame) of ``keys``, queried at every ``every``-th
    key of each run and linearly interpolated between (each query costs a Bayes-tree pass)."""

    def compute() -> np.ndarray:
        marginals = gtsam.Marginals(graph, values)
        idx = marginal_queries(len(keys), every)
        return interpolated_sigmas(len(keys), idx, [marginals.marginalCovariance(keys[i]) for i in idx])

    return with_large_stack(compute, stack_mb)


def marginal_queries(n: int, every: int) -> list[int]:
    """The node indices of a run whose marginals are computed: every ``every``-th and the last."""
    return sorted(set(list(range(0, n, every)) + [n - 1]))


def interpolated_sigmas(n: int, idx: list[int], covariances: list[np.ndarray]) -> np.ndarray:
    """(n,6) 1-sigmas from the (6,6) covariances at ``idx``, linearly interpolated between."""
    sig = np.array([np.sqrt(np.diag(c)) for c in covariances])
    return np.column_stack([np.interp(np.arange(n), idx, sig[:, d]) for d in range(6)])


def pose_matrices(values: gtsam.Values, keys: list[int]) -> np.ndarray:
    return np.array([values.atPose3(k).matrix() for k in keys])


def robust_two_stage(
    base: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    n: int,
    make_factor: Callable[[int, str], gtsam.NonlinearFactor],
    residual2: Callable[[int, gtsam.Values], float],
    prune_chi2: float,
    max_iterations: int,
    stack_mb: int,
    solver: Callable[..., gtsam.Values] = optimize,
) -> tuple[gtsam.Values, list[int], gtsam.NonlinearFactorGraph]:
    """Add ``n`` robust measurements to ``base`` and solve in two stages: Huber first (convex, so
    measurements far from ``initial`` still pull), drop those whose squared Mahalanobis residual
    then exceeds ``prune_chi2``, and solve again with Cauchy from there (what is left of an
    outlier has ~no weight). A redescending kernel started where every measurement sits at
    hundreds of sigmas would make them all weightless. ``solver``: ``optimize`` or, for Python
    factors, ``optimize_python_factors``. Returns (values, pruned indices, the final graph: ``base``
    plus the kept measurements under Cauchy, for marginals)."""
    if n == 0:  # still solved: ``initial`` need not be ``base``'s solution (a refit odometry)
        return solver(base, initial, max_iterations, stack_mb), [], gtsam.NonlinearFactorGraph(base)

    def graph_with(kept: list[int], kernel: str) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph(base)
        for i in kept:
            g.add(make_factor(i, kernel))
        return g

    everything = list(range(n))
    first = solver(graph_with(everything, "huber"), initial, max_iterations, stack_mb)
    pruned = [i for i in everything if residual2(i, first) > prune_chi2]
    dropped = set(pruned)
    kept = [i for i in everything if i not in dropped]
    final = graph_with(kept, "cauchy")
    return solver(final, first, max_iterations, stack_mb), pruned, final
