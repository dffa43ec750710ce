"""Columnar tables as Parquet (pyarrow): atomic, deterministic, with clear read errors.

Free-form metadata travels as one JSON document under the schema key ``geoalign``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geoalign.errors import GeoalignError
from geoalign.geometry import pose_from_xyz_quat, quat_of
from geoalign.io.atomic import atomic_write

POSE_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
_META_KEY = b"geoalign"


def write_table(
    path: str | os.PathLike, columns: dict[str, np.ndarray], metadata: dict[str, Any] | None = None
) -> None:
    """Write equal-length 1-D columns to a Parquet file atomically (same inputs, same bytes)."""
    if not columns:
        raise GeoalignError(f"cannot write {path}: a table needs at least one column")
    arrays, n = {}, None
    for name, values in columns.items():
        a = np.asarray(values)
        if a.ndim != 1:
            raise GeoalignError(f"cannot write {path}: column {name!r} must be 1-D, got shape {a.shape}")
        if n is not None and len(a) != n:
            raise GeoalignError(f"cannot write {path}: column {name!r} has {len(a)} rows, expected {n}")
        n = len(a)
        arrays[str(name)] = pa.array(a)
    schema_meta = None
    if metadata is not None:
        try:
            schema_meta = {_META_KEY: json.dumps(metadata, sort_keys=True, separators=(",", ":")).encode()}
        except TypeError as exc:
            raise GeoalignError(f"cannot write {path}: metadata is not JSON-serialisable ({exc})") from exc
    table = pa.table(arrays).replace_schema_metadata(schema_meta)
    with atomic_write(path) as tmp:
        # Explicit options so a pyarrow default change cannot silently change the bytes.
        pq.write_table(table, tmp, compression="zstd", use_dictionary=False, write_statistics=True)


def _open(path: Path) -> pq.ParquetFile:
    """The opened Parquet file, or a GeoalignError saying why not."""
    if not path.is_file():
        raise GeoalignError(f"table not found: {path}")
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise GeoalignError(f"{path}: not a readable Parquet file ({exc})") from exc


def table_columns(path: str | os.PathLike) -> list[str]:
    """Column names of a Parquet file (reads the footer only)."""
    return list(_open(Path(path)).schema_arrow.names)


def read_table_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata dict stored by ``write_table`` ({} when none)."""
    meta = _open(Path(path)).schema_arrow.metadata or {}
    raw = meta.get(_META_KEY)
    return json.loads(raw) if raw else {}


def read_table(path: str | os.PathLike, required: list[str] | tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """All columns of a Parquet file as numpy arrays; error if a ``required`` one is absent."""
    path = Path(path)
    pf = _open(path)
    names = pf.schema_arrow.names
    missing = [c for c in required if c not in names]
    if missing:
        raise GeoalignError(f"{path}: missing column(s) {', '.join(missing)} (has {', '.join(names)})")
    try:
        table = pf.read()
    except (pa.ArrowException, OSError) as exc:
        raise GeoalignError(f"{path}: corrupt Parquet data ({exc})") from exc
    # Copies: zero-copy arrow buffers are read-only, which surprises callers that edit in place.
    return {name: np.array(table.column(name).to_numpy()) for name in names}


def poses_to_columns(t: np.ndarray, T: np.ndarray) -> dict[str, np.ndarray]:
    """Pose table columns t, x, y, z, qx, qy, qz, qw from times (N,) and poses (N,4,4)."""
    t = np.asarray(t, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(t) or t.ndim != 1:
        raise GeoalignError(f"poses must be times (N,) and transforms (N,4,4), got {t.shape} and {T.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(T))):
        raise GeoalignError("poses contain non-finite values")
    q = quat_of(T) if len(T) else np.zeros((0, 4))
    cols = {"t": t, "x": T[:, 0, 3], "y": T[:, 1, 3], "z": T[:, 2, 3]}
    cols.update({k: q[:, i] for i, k in enumerate(("qx", "qy", "qz", "qw"))})
    return {k: np.ascontiguousarray(v) for k, v in cols.items()}


def columns_to_poses(cols: dict[str, np.ndarray], where: str = "pose table") -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and poses (N,4,4) from pose table columns; quaternions must be unit length."""
    missing = [c for c in POSE_COLUMNS if c not in cols]
    if missing:
        raise GeoalignError(f"{where}: missing column(s) {', '.join(missing)}")
    t = np.asarray(cols["t"], dtype=np.float64)
    xyz = np.column_stack([cols["x"], cols["y"], cols["z"]]).astype(np.float64)
    q = np.column_stack([cols["qx"], cols["qy"], cols["qz"], cols["qw"]]).astype(np.float64)
    bad = ~(np.isfinite(t) & np.isfinite(xyz).all(axis=1) & np.isfinite(q).all(axis=1))
    if bad.any():
        raise GeoalignError(f"{where}: {int(bad.sum())} row(s) with NaN or infinite values")
    norm = np.linalg.norm(q, axis=1)
    if len(q) and np.max(np.abs(norm - 1.0)) > 1e-3:
        raise GeoalignError(
            f"{where}: quaternions are not unit length (worst norm {norm[np.argmax(np.abs(norm - 1))]:.6f})"
        )
    if len(t) == 0:
        return t, np.zeros((0, 4, 4))
    return t, pose_from_xyz_quat(xyz, q / norm[:, None])


def write_poses(path: str | os.PathLike, t: np.ndarray, T: np.ndarray, metadata: dict[str, Any] | None = None) -> None:
    """Write a pose table (t, x, y, z, qx, qy, qz, qw) to Parquet."""
    write_table(path, poses_to_columns(t, T), metadata)


def read_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a pose table written by ``write_poses``: times (N,) and poses (N,4,4)."""
    return columns_to_poses(read_table(path, list(POSE_COLUMNS)), where=str(path))


def covariances_to_columns(cov: np.ndarray, prefix: str = "cov_") -> dict[str, np.ndarray]:
    """The upper triangle of (N,6,6) symmetric covariances as columns ``cov_ij`` (i <= j)."""
    cov = np.asarray(cov, dtype=np.float64).reshape(-1, 6, 6)
    return {f"{prefix}{i}{j}": cov[:, i, j].copy() for i, j in zip(*np.triu_indices(6))}


def columns_to_covariances(cols: dict[str, np.ndarray], prefix: str = "cov_") -> np.ndarray:
    """(N,6,6) symmetric covariances back from ``covariances_to_columns``' columns."""
    n = len(cols[f"{prefix}00"])
    out = np.zeros((n, 6, 6))
    for i, j in zip(*np.triu_indices(6)):
        out[:, i, j] = out[:, j, i] = cols[f"{prefix}{i}{j}"]
    return out


_CASTS: dict[str, type] = {"int": int, "bool": bool, "str": str, "float": float}


def records_to_columns(
    items: Sequence[Any], cls: type, *, pose: str, covariance: str, vectors: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    """A table of dataclass records: their scalar fields (int, bool, str, float) as columns, the
    (4,4) ``pose`` field as pose columns, the (6,6) ``covariance`` field as ``cov_`` columns and
    each (3,) field of ``vectors`` as ``<name>_x|y|z``."""
    scalars = [f.name for f in dataclasses.fields(cls) if f.name not in (pose, covariance, *vectors)]
    kinds = {f.name: str(f.type) for f in dataclasses.fields(cls)}  # annotations are text here
    cols = {n: np.array([getattr(x, n) for x in items], dtype=object if kinds[n] == "str" else None) for n in scalars}
    for v in vectors:
        cols.update({f"{v}_{a}": np.array([getattr(x, v)[i] for x in items]) for i, a in enumerate("xyz")})
    cols.update(poses_to_columns(np.zeros(len(items)), np.array([getattr(x, pose) for x in items]).reshape(-1, 4, 4)))
    cols.update(covariances_to_columns(np.array([getattr(x, covariance) for x in items]).reshape(-1, 6, 6)))
    return cols


def columns_to_records(
    cols: dict[str, np.ndarray], cls: type, *, pose: str, covariance: str, vectors: tuple[str, ...] = ()
) -> list[Any]:
    """The inverse of ``records_to_columns``."""
    _, T = columns_to_poses(cols)
    cov = columns_to_covariances(cols)
    kinds = {f.name: str(f.type) for f in dataclasses.fields(cls) if f.name not in (pose, covariance, *vectors)}
    out = []
    for i in range(len(T)):
        fields: dict[str, Any] = {n: _CASTS[k](cols[n][i]) for n, k in kinds.items()}
        fields.update({v: np.array([cols[f"{v}_{a}"][i] for a in "xyz"], dtype=np.float64) for v in vectors})
        out.append(cls(**fields, **{pose: T[i], covariance: cov[i]}))
    return out
