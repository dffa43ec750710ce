"""Atomic file and directory writes: a reader never sees a half-written output.

Everything is written under a temporary sibling name (``<name>.partial-<random>``) in the same
directory, so the final ``os.replace``/``os.rename`` stays on one filesystem and is atomic.
"""

from __future__ import annotations

import fcntl
import os
import re
import secrets
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from geoalign.errors import GeoalignError

PARTIAL_MARK = ".partial-"
# a temporary folder younger than this may belong to a writer that has not locked it yet
_SWEEP_MIN_AGE_S = 10.0


def _partial_name(final: Path) -> Path:
    """A fresh temporary sibling of ``final``."""
    return final.with_name(f"{final.name}{PARTIAL_MARK}{secrets.token_hex(4)}")


def _remove(path: Path) -> None:
    """Remove a file or directory tree if it exists, ignoring races."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def check_writable(parent: str | os.PathLike) -> None:
    """Raise GeoalignError unless files can be created in ``parent`` (created if missing)."""
    parent = Path(parent)
    probe = parent
    # The nearest existing ancestor decides: missing folders below it will be created.
    while not probe.exists():
        if probe.parent == probe:
            raise GeoalignError(f"cannot write to {parent}: no existing parent directory")
        probe = probe.parent
    if not probe.is_dir():
        raise GeoalignError(f"cannot write to {parent}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise GeoalignError(f"cannot write to {parent}: permission denied on {probe}")


def _ensure_parent(final: Path) -> None:
    """Create the parent directory of ``final``, with a clear error on failure."""
    check_writable(final.parent)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GeoalignError(f"cannot write to {final.parent}: {exc.strerror or exc}") from exc


@contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it into place on success, delete on error."""
    final = Path(path)
    _ensure_parent(final)
    tmp = _partial_name(final)
    try:
        yield tmp
        if not tmp.exists():
            raise GeoalignError(f"internal error: nothing was written to {tmp}")
        os.replace(tmp, final)
    except BaseException:
        _remove(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode(encoding))


def sweep_dead_partials(final: Path) -> list[Path]:
    """Remove the temporary folders ``<final>.partial-<8 hex>`` of killed writers: each live writer
    holds an flock on its folder (``atomic_dir``), which the kernel drops when the writer dies."""
    pattern = re.compile(re.escape(final.name) + re.escape(PARTIAL_MARK) + "[0-9a-f]{8}$")
    found = final.parent.glob(final.name + PARTIAL_MARK + "*") if final.parent.is_dir() else []
    return [path for path in found if pattern.match(path.name) and remove_if_abandoned(path)]


def hold_folder(path: Path) -> int:
    """An flock on the folder ``path`` for as long as the returned descriptor stays open (the kernel
    drops it when this process dies): ``remove_if_abandoned`` leaves the folder alone till then."""
    fd = os.open(path, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def remove_if_abandoned(path: Path) -> bool:
    """Remove the folder ``path`` if no live process holds its flock (``hold_folder``) and it is
    older than a few seconds (its maker may not have locked it yet); True if it was removed."""
    if not path.is_dir() or path.is_symlink():
        return False
    try:
        if time.time() - path.stat().st_mtime < _SWEEP_MIN_AGE_S:
            return False
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False  # its maker is alive
    finally:
        os.close(fd)
    _remove(path)
    return True


@contextmanager
def atomic_dir(final_dir: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling directory that becomes ``final_dir`` only if the block succeeds.
    The folder is flocked while it is written, so a later writer of ``final_dir`` can tell a killed
    writer's leftover (swept) from a live one's (kept)."""
    final = Path(final_dir)
    if final.exists() and not overwrite:
        raise GeoalignError(f"{final} already exists (use overwrite/--force to replace it)")
    _ensure_parent(final)
    sweep_dead_partials(final)
    tmp = _partial_name(final)
    tmp.mkdir()
    lock_fd = hold_folder(tmp)
    try:
        yield tmp
        if final.exists():
            if not overwrite:
                raise GeoalignError(f"{final} appeared while writing; not replacing it")
            # Move the old tree aside first so the swap is two renames, never a half-deleted dir.
            old = final.with_name(f"{final.name}.old-{secrets.token_hex(4)}")
            os.rename(final, old)
            try:
                os.rename(tmp, final)
            except BaseException:
                os.rename(old, final)
                raise
            _remove(old)
        else:
            os.rename(tmp, final)
    except BaseException:
        _remove(tmp)
        raise
    finally:
        os.close(lock_fd)
