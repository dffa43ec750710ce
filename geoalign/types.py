"""Domain types that travel between stages: a run's trajectory and a set of them.

A graph (self-consistent or map-consistent) is a ``TrajectorySet``: per run, node times, poses
``T_map_vehicle`` in the local map frame (map minus the store's origin), marginal 1-sigma in the
body-frame tangent order ``[rx, ry, rz, tx, ty, tz]`` and the spin index of every node. Its table
form is the ``poses.parquet`` schema of every graph-like stage (docs/data-format.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.tables import columns_to_poses, poses_to_columns, read_table, write_table

SIGMA_COLUMNS = ("sigma_rx", "sigma_ry", "sigma_rz", "sigma_tx", "sigma_ty", "sigma_tz")
TRAJECTORY_COLUMNS = ("run", "node", "spin", "t", "x", "y", "z", "qx", "qy", "qz", "qw", *SIGMA_COLUMNS)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One run's poses at its graph nodes."""

    run: str
    t: np.ndarray  # (N,) float64 s, strictly increasing
    T: np.ndarray  # (N,4,4) float64 T_map_vehicle, local map frame
    sigma: np.ndarray  # (N,6) float64 marginal 1-sigma, [rx ry rz] rad, [tx ty tz] m (body frame)
    spin: np.ndarray  # (N,) int64 spin index of each node

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.T.shape != (n, 4, 4) or self.sigma.shape != (n, 6) or self.spin.shape != (n,):
            raise GeoalignError(
                f"run {self.run}: a trajectory needs t (N,), T (N,4,4), sigma (N,6), spin (N,); "
                f"got {n}, {self.T.shape}, {self.sigma.shape}, {self.spin.shape}"
            )

    def __len__(self) -> int:
        return len(self.t)

    def to_table(self) -> dict[str, np.ndarray]:
        return {
            "run": np.full(len(self), self.run, dtype=object),
            "node": np.arange(len(self)),
            "spin": np.asarray(self.spin, dtype=np.int64),
            **poses_to_columns(self.t, self.T),
            **{c: self.sigma[:, i] for i, c in enumerate(SIGMA_COLUMNS)},
        }

    @staticmethod
    def from_table(cols: dict[str, np.ndarray], run: str) -> Trajectory:
        """The rows of ``run`` from a table of ``TRAJECTORY_COLUMNS``, in node order."""
        m = np.asarray(cols["run"]).astype(str) == run
        order = np.argsort(np.asarray(cols["node"])[m], kind="stable")
        part = {k: np.asarray(v)[m][order] for k, v in cols.items()}
        t, T = columns_to_poses(part, where=f"run {run}")
        return Trajectory(
            run, t, T, np.column_stack([part[c] for c in SIGMA_COLUMNS]).reshape(-1, 6), part["spin"].astype(np.int64)
        )


@dataclass(frozen=True, eq=False)
class TrajectorySet:
    """The trajectories of every run, in the store's run order."""

    trajectories: tuple[Trajectory, ...]

    @property
    def runs(self) -> list[str]:
        return [tr.run for tr in self.trajectories]

    def __getitem__(self, run: str) -> Trajectory:
        for tr in self.trajectories:
            if tr.run == run:
                return tr
        raise GeoalignError(f"no trajectory for run {run!r} (runs: {', '.join(self.runs)})")

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self.trajectories)

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def poses(self) -> list[np.ndarray]:
        """Per run, the (N,4,4) poses: what the graph code indexes by run number."""
        return [tr.T for tr in self.trajectories]

    def to_table(self) -> dict[str, np.ndarray]:
        parts = [tr.to_table() for tr in self.trajectories]
        return {k: np.concatenate([p[k] for p in parts]) for k in TRAJECTORY_COLUMNS}

    @staticmethod
    def from_table(cols: dict[str, np.ndarray], runs: Sequence[str]) -> TrajectorySet:
        return TrajectorySet(tuple(Trajectory.from_table(cols, run) for run in runs))

    def write(self, path: str | os.PathLike) -> None:
        write_table(path, self.to_table())

    @staticmethod
    def read(path: str | os.PathLike, runs: Sequence[str]) -> TrajectorySet:
        return TrajectorySet.from_table(read_table(path, list(TRAJECTORY_COLUMNS)), runs)

    @staticmethod
    def of(
        runs: Sequence[str],
        t: Sequence[np.ndarray],
        T: Sequence[np.ndarray],
        sigma: Sequence[np.ndarray],
        spin: Sequence[np.ndarray],
    ) -> TrajectorySet:
        """From per-run arrays, as the graph solvers return them."""
        return TrajectorySet(
            tuple(
                Trajectory(r, np.asarray(a), np.asarray(b), np.asarray(c), np.asarray(d, dtype=np.int64))
                for r, a, b, c, d in zip(runs, t, T, sigma, spin, strict=True)
            )
        )
