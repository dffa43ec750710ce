"""Each run's odometry scale solved with its poses: one Gauss-Newton step of the graph with the
runs' log-scales as variables (graph/build.py, the scale refinement).

Fitting the scale to a solve that trusts the odometry's length (``GraphConfig.odometry_scaled``)
and solving again is a fixed-point iteration that stalls: the poses absorb most of the misfit
as small departures from every increment, so each fit moves the scale only a few per cent of
the way (tiny seed 24: 3 % a fit). Here the graph is linearised at the current poses, each
odometry factor's Jacobian gains a column for its run's log-scale ``δ`` (scaling the measured
increment ``Z = (R, t)`` to ``(R, t·e^δ)`` moves its error by ``−(0, Rᵀt)·δ``), and the joint
linear system gives the poses' and the scales' steps together. The graph is nearly linear in
both, so a step or two reaches the optimum the fixed-point iteration approaches.
"""

from __future__ import annotations

import gtsam
import numpy as np

from geoalign.graph.config import GraphConfig
from geoalign.graph.factors import node_key, odometry_chain, odometry_increments
from geoalign.graph.nodes import RunNodes


def scale_key(run_index: int) -> int:
    return gtsam.symbol("S", run_index)


def joint_scale_step(
    runs: list[RunNodes], values: gtsam.Values, others: gtsam.NonlinearFactorGraph, cfg: GraphConfig
) -> np.ndarray:
    """The runs' new log-scales (odometry scale ``run.scale`` included) after one Gauss-Newton
    step of ``others`` (every factor but the odometry: GNSS, loops, priors) plus the runs'
    odometry at ``cfg.odometry_scaled`` with the log-scales free, linearised at ``values``; a
    weak prior (``cfg.scale_prior_sigma``) on each run's total log-scale keeps a run that nothing
    else measures along-track at its odometry's own length."""
    linear = others.linearize(values)
    unit = gtsam.noiseModel.Unit.Create(6)
    for r, run in enumerate(runs):
        s = scale_key(r)
        keys = [node_key(r, k) for k in range(len(run))]
        Z, sigmas = odometry_increments(run.T_odom, run.t, cfg.odometry_scaled)
        chain = gtsam.NonlinearFactorGraph()
        for factor in odometry_chain(keys, Z, sigmas):
            chain.add(factor)
        whitened = chain.linearize(values)  # one call for the whole chain, in chain order
        # d(error)/d(log-scale) of each increment, whitened: -(0, Rᵀt) / sigma
        columns = np.zeros((len(Z), 6))
        columns[:, 3:] = -np.einsum("kji,kj->ki", Z[:, :3, :3], Z[:, :3, 3])
        columns /= sigmas
        for k in range(len(Z)):
            A, rhs = whitened.at(k).jacobian()
            linear.push_back(
                gtsam.JacobianFactor(keys[k], A[:, :6], keys[k + 1], A[:, 6:], s, columns[k][:, None], rhs, unit)
            )
        x = np.log(run.scale)
        linear.push_back(
            gtsam.JacobianFactor(
                s,
                np.array([[1.0 / cfg.scale_prior_sigma]]),
                np.array([-x / cfg.scale_prior_sigma]),
                gtsam.noiseModel.Unit.Create(1),
            )
        )
    delta = linear.optimize()
    return np.array([np.log(run.scale) + float(delta.at(scale_key(r))[0]) for r, run in enumerate(runs)])


def without_odometry(graph: gtsam.NonlinearFactorGraph, runs: list[RunNodes]) -> gtsam.NonlinearFactorGraph:
    """``graph``'s factors but the odometry's (a between factor of two consecutive nodes of a run:
    a loop closure joins nodes at least ``LoopConfig.min_separation_s`` apart)."""
    odometry = {
        frozenset((node_key(r, k - 1), node_key(r, k))) for r, run in enumerate(runs) for k in range(1, len(run))
    }
    out = gtsam.NonlinearFactorGraph()
    for j in range(graph.size()):
        f = graph.at(j)
        if f is not None and not (len(f.keys()) == 2 and frozenset(f.keys()) in odometry):
            out.push_back(f)
    return out
