"""LiDAR spins: one packed binary file of points plus a Parquet index, for O(1) access to spin k.

``points.bin`` is a raw array of ``SPIN_POINT_DTYPE`` records, spin after spin; ``index.parquet``
says where each spin starts (``offset``, in records) and how many points it has (``count``).
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.atomic import PARTIAL_MARK, check_writable
from geoalign.io.tables import read_table, write_table

# 10-byte records: xyz quantised to 1 cm (int16: +-327 m, beyond a 200 m sensor's reach; the
# 5 mm quantisation is small against the 2 cm range noise), time to 2 us (uint16: up to 131 ms,
# more than one 100 ms revolution). Float32 records would be 18 bytes: the demo store ~2x larger.
SPIN_POINT_DTYPE = np.dtype(
    [("x", "<i2"), ("y", "<i2"), ("z", "<i2"), ("intensity", "u1"), ("ring", "u1"), ("t", "<u2")]
)
XYZ_SCALE_M = 0.01
T_SCALE_S = 2e-6
MAX_ABS_XYZ_M = 32767 * XYZ_SCALE_M
MAX_T_OFFSET_S = 65535 * T_SCALE_S
POINTS_FILE = "points.bin"
INDEX_FILE = "index.parquet"
INDEX_COLUMNS = ("spin", "t", "offset", "count")


@dataclass
class Spin:
    """One LiDAR revolution in the lidar frame; ``t_offset`` is seconds after ``t``."""

    t: float
    xyz: np.ndarray  # (N,3) float32, metres, lidar frame
    intensity: np.ndarray  # (N,) uint8
    ring: np.ndarray  # (N,) uint8 laser channel
    t_offset: np.ndarray  # (N,) float32 seconds since the spin timestamp

    def __len__(self) -> int:
        return int(len(self.xyz))


def _as_uint8(values: np.ndarray | None, n: int, name: str) -> np.ndarray:
    """``values`` (zeros if None) as uint8 after checking shape and range."""
    if values is None:
        return np.zeros(n, dtype=np.uint8)
    v = np.asarray(values)
    if v.shape != (n,):
        raise GeoalignError(f"spin {name} must have shape ({n},), got {v.shape}")
    if v.size and (not np.all(np.isfinite(v)) or v.min() < 0 or v.max() > 255):
        raise GeoalignError(f"spin {name} must lie in [0, 255]")
    return v.astype(np.uint8)


class SpinWriter:
    """Appends spins to ``directory``; files appear there only when ``close()`` succeeds."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        check_writable(self.directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        tag = secrets.token_hex(4)
        self._tmp_points = self.directory / f"{POINTS_FILE}{PARTIAL_MARK}{tag}"
        self._fh = open(self._tmp_points, "wb")
        self._t: list[float] = []
        self._offset: list[int] = []
        self._count: list[int] = []
        self._n = 0
        self._closed = False

    def __enter__(self) -> SpinWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __len__(self) -> int:
        return len(self._t)

    def append(
        self,
        t: float,
        xyz: np.ndarray,
        intensity: np.ndarray | None = None,
        ring: np.ndarray | None = None,
        t_offset: np.ndarray | None = None,
    ) -> int:
        """Append one spin (None fields are stored as zeros); returns its index."""
        if self._closed:
            raise GeoalignError("SpinWriter is closed")
        t = float(t)
        if not np.isfinite(t):
            raise GeoalignError(f"spin {len(self)}: timestamp {t} is not finite")
        if self._t and t < self._t[-1]:
            raise GeoalignError(f"spin {len(self)}: timestamp {t} is before the previous spin's {self._t[-1]}")
        xyz = np.asarray(xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise GeoalignError(f"spin {len(self)}: xyz must be (N, 3), got shape {xyz.shape}")
        n = len(xyz)
        if not np.all(np.isfinite(xyz)):
            raise GeoalignError(f"spin {len(self)}: xyz contains non-finite values")
        dt = np.zeros(n, dtype=np.float32) if t_offset is None else np.asarray(t_offset)
        if dt.shape != (n,):
            raise GeoalignError(f"spin {len(self)}: t_offset must have shape ({n},), got {dt.shape}")
        if not np.all(np.isfinite(dt)):
            raise GeoalignError(f"spin {len(self)}: t_offset contains non-finite values")
        if n and np.abs(xyz).max() >= MAX_ABS_XYZ_M:
            raise GeoalignError(f"spin {len(self)}: a point lies beyond {MAX_ABS_XYZ_M:.0f} m of the sensor")
        if n and (dt.min() < 0 or dt.max() > MAX_T_OFFSET_S):
            raise GeoalignError(f"spin {len(self)}: t_offset must lie in [0, {MAX_T_OFFSET_S:.4f}] s")
        rec = np.empty(n, dtype=SPIN_POINT_DTYPE)
        q = np.round(np.asarray(xyz, dtype=np.float64) / XYZ_SCALE_M).astype(np.int16)
        rec["x"], rec["y"], rec["z"] = q[:, 0], q[:, 1], q[:, 2]
        rec["intensity"] = _as_uint8(intensity, n, "intensity")
        rec["ring"] = _as_uint8(ring, n, "ring")
        rec["t"] = np.round(dt / T_SCALE_S).astype(np.uint16)
        self._fh.write(rec.tobytes())
        self._t.append(t)
        self._offset.append(self._n)
        self._count.append(n)
        self._n += n
        return len(self._t) - 1

    def close(self) -> None:
        """Flush, write the index and move both files into place."""
        if self._closed:
            return
        try:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            # points first: a leftover old index then points at a larger file, never past its end.
            os.replace(self._tmp_points, self.directory / POINTS_FILE)
            write_table(
                self.directory / INDEX_FILE,
                {
                    "spin": np.arange(len(self._t), dtype=np.int64),
                    "t": np.asarray(self._t, dtype=np.float64),
                    "offset": np.asarray(self._offset, dtype=np.int64),
                    "count": np.asarray(self._count, dtype=np.int64),
                },
                metadata={
                    "record_dtype": str(SPIN_POINT_DTYPE.descr),
                    "record_bytes": SPIN_POINT_DTYPE.itemsize,
                    "xyz_scale_m": XYZ_SCALE_M,
                    "t_scale_s": T_SCALE_S,
                },
            )
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self) -> None:
        """Drop everything written so far."""
        self._closed = True
        if not self._fh.closed:
            self._fh.close()
        try:
            self._tmp_points.unlink()
        except FileNotFoundError:
            pass


class SpinReader:
    """Random access to the spins in ``directory`` through a memory map of ``points.bin``."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        points = self.directory / POINTS_FILE
        idx = read_table(self.directory / INDEX_FILE, list(INDEX_COLUMNS))
        if not points.is_file():
            raise GeoalignError(f"spin points not found: {points}")
        self._t = np.asarray(idx["t"], dtype=np.float64)
        self._offset = np.asarray(idx["offset"], dtype=np.int64)
        self._count = np.asarray(idx["count"], dtype=np.int64)
        where = self.directory / INDEX_FILE
        if not np.array_equal(np.asarray(idx["spin"]), np.arange(len(self._t))):
            raise GeoalignError(f"{where}: column 'spin' must be 0, 1, 2, ... in order")
        if len(self._t) and (not np.all(np.isfinite(self._t)) or np.any(np.diff(self._t) < 0)):
            raise GeoalignError(f"{where}: spin timestamps must be finite and non-decreasing")
        if np.any(self._offset < 0) or np.any(self._count < 0):
            raise GeoalignError(f"{where}: negative offset or count")
        size = points.stat().st_size
        need = int((self._offset + self._count).max()) if len(self._t) else 0
        have = size // SPIN_POINT_DTYPE.itemsize
        if size % SPIN_POINT_DTYPE.itemsize or have < need:
            raise GeoalignError(
                f"{points} is truncated or corrupt: the index needs {need} records of "
                f"{SPIN_POINT_DTYPE.itemsize} bytes, the file holds {size} bytes"
            )
        # np.memmap cannot map an empty file; an empty store simply has no records.
        self._rec = (
            np.memmap(points, dtype=SPIN_POINT_DTYPE, mode="r", shape=(have,))
            if have
            else np.zeros(0, dtype=SPIN_POINT_DTYPE)
        )

    def __len__(self) -> int:
        return int(len(self._t))

    def __iter__(self):
        return (self[k] for k in range(len(self)))

    @property
    def timestamps(self) -> np.ndarray:
        """Spin timestamps (float64 seconds), one per spin."""
        return self._t.copy()

    @property
    def counts(self) -> np.ndarray:
        """Points per spin (int64)."""
        return self._count.copy()

    def __getitem__(self, k: int) -> Spin:
        """Spin ``k`` (negative counts from the end), copied out of the memory map."""
        n = len(self)
        if not isinstance(k, (int, np.integer)):
            raise GeoalignError(f"spin index must be an integer, got {type(k).__name__}")
        if not -n <= k < n:
            raise GeoalignError(f"spin {k} out of range: {self.directory} has {n} spins")
        k = int(k) % n
        o, c = int(self._offset[k]), int(self._count[k])
        rec = np.array(self._rec[o : o + c])
        xyz = np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float32) * np.float32(XYZ_SCALE_M)
        t_offset = rec["t"].astype(np.float32) * np.float32(T_SCALE_S)
        return Spin(float(self._t[k]), xyz, rec["intensity"].copy(), rec["ring"].copy(), t_offset)

    def index_at_time(self, t: float, tolerance: float | None = None) -> int:
        """Index of the spin whose timestamp is nearest ``t`` (error if farther than ``tolerance``)."""
        if len(self) == 0:
            raise GeoalignError(f"{self.directory} has no spins")
        i = int(np.searchsorted(self._t, t))
        cand = [j for j in (i - 1, i) if 0 <= j < len(self)]
        best = min(cand, key=lambda j: abs(self._t[j] - t))
        if tolerance is not None and abs(self._t[best] - t) > tolerance:
            raise GeoalignError(f"no spin within {tolerance} s of t={t} (nearest is spin {best} at {self._t[best]})")
        return best

    def close(self) -> None:
        """Release the memory map (spins already returned are copies and stay valid)."""
        self._rec = np.zeros(0, dtype=SPIN_POINT_DTYPE)
        self._t = self._t[:0]
        self._offset, self._count = self._offset[:0], self._count[:0]

    def __enter__(self) -> SpinReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
