"""A tracked run: the per-window estimates as arrays, and their files (TUM, Parquet)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.graph.export import tum_text
from geoalign.io.atomic import atomic_write_text
from geoalign.io.tables import write_table
from geoalign.track.tracker import TrackEstimate

MODE_CODES = {"acquiring": 0, "tracking": 1, "lost": 2}


@dataclass(frozen=True)
class TrackLog:
    """Per window (N rows): time, last spin, filtered pose and covariance, the model's raw pose
    and sigma (NaN where it gave none), flags and compute time. SE(2), local map frame."""

    run: str
    t: np.ndarray  # (N,)
    spin: np.ndarray  # (N,) int
    pose: np.ndarray  # (N,3)
    cov: np.ndarray  # (N,3,3)
    measurement: np.ndarray  # (N,3)
    measurement_sigma: np.ndarray  # (N,3)
    accepted: np.ndarray  # (N,) bool
    lost: np.ndarray  # (N,) bool
    mode: np.ndarray  # (N,) str
    reacquired: np.ndarray  # (N,) bool
    wide: np.ndarray  # (N,) bool
    verified: np.ndarray  # (N,) bool: a verification search checked the measurement
    mahalanobis2: np.ndarray  # (N,)
    seconds: np.ndarray  # (N,)
    z: np.ndarray  # (N,) the vehicle height the 3-D poses are written with (local frame)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diagonal(self.cov, axis1=1, axis2=2))

    @classmethod
    def collect(cls, run: str, estimates: Iterable[TrackEstimate]) -> TrackLog:
        est = list(estimates)
        if not est:
            raise GeoalignError(f"run {run}: no window to track (the run is shorter than one window)")
        nan3 = np.full(3, np.nan)
        return cls(
            run=run,
            t=np.array([e.t for e in est]),
            spin=np.array([e.spin for e in est], dtype=np.int64),
            pose=np.stack([e.pose for e in est]),
            cov=np.stack([e.cov for e in est]),
            measurement=np.stack([nan3 if e.measurement is None else e.measurement for e in est]),
            measurement_sigma=np.stack([nan3 if e.measurement_sigma is None else e.measurement_sigma for e in est]),
            accepted=np.array([e.accepted for e in est]),
            lost=np.array([e.lost for e in est]),
            mode=np.array([e.mode for e in est]),
            reacquired=np.array([e.reacquired for e in est]),
            wide=np.array([e.wide for e in est]),
            verified=np.array([e.verified for e in est]),
            mahalanobis2=np.array([e.mahalanobis2 for e in est]),
            seconds=np.array([e.seconds for e in est]),
            z=np.array([e.z for e in est]),
        )

    def transforms(self) -> np.ndarray:
        """(N,4,4) T_map_vehicle (local frame) of the filtered poses, level, at height ``z``."""
        c, s = np.cos(self.pose[:, 2]), np.sin(self.pose[:, 2])
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = self.pose[:, 0], self.pose[:, 1], self.z
        return T

    def columns(self) -> dict[str, np.ndarray]:
        sig, msig = self.sigma, self.measurement_sigma
        return {
            "t": self.t,
            "spin": self.spin,
            "x": self.pose[:, 0],
            "y": self.pose[:, 1],
            "z": self.z,
            "yaw": self.pose[:, 2],
            "sigma_x": sig[:, 0],
            "sigma_y": sig[:, 1],
            "sigma_yaw": sig[:, 2],
            "cov_xy": self.cov[:, 0, 1],
            "cov_xyaw": self.cov[:, 0, 2],
            "cov_yyaw": self.cov[:, 1, 2],
            "meas_x": self.measurement[:, 0],
            "meas_y": self.measurement[:, 1],
            "meas_yaw": self.measurement[:, 2],
            "meas_sigma_x": msig[:, 0],
            "meas_sigma_y": msig[:, 1],
            "meas_sigma_yaw": msig[:, 2],
            "accepted": self.accepted,
            "lost": self.lost,
            "mode": np.array([MODE_CODES[m] for m in self.mode], dtype=np.int8),
            "reacquired": self.reacquired,
            "wide_search": self.wide,
            "verified": self.verified,
            "mahalanobis2": self.mahalanobis2,
            "seconds": self.seconds,
        }

    def write(self, out_dir: str | os.PathLike, origin: tuple[float, float, float]) -> tuple[Path, Path]:
        """``trajectory.parquet`` (every column, local frame; the origin in its metadata) and
        ``trajectory.tum`` (the filtered poses, local frame, as evo reads them)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        parquet, tum = out / "trajectory.parquet", out / "trajectory.tum"
        meta = {"run": self.run, "frame": "local map frame (map - origin)", "origin": list(origin), "modes": MODE_CODES}
        write_table(parquet, self.columns(), metadata=meta)
        atomic_write_text(tum, tum_text(self.t, self.transforms()))
        return parquet, tum
