"""One writer at a time per store, and no leftovers from a killed one.

``store_lock`` takes an exclusive ``flock`` on ``<store>/.geoalign/lock`` for a writing stage or
an import; a second writer exits at once with one error line that says who holds it (the kernel
drops the lock when its holder dies, even by kill -9). Holding it, the writer sweeps what a killed
run left: temporary ``*.partial-*`` / ``*.old-*`` siblings of the store's files and folders and
aerial-import staging folders. Localizer training is not locked: models train side by side and
write only their own folders.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from geoalign.errors import GeoalignError

LOCK_FILE = Path(".geoalign") / "lock"
# where writers leave temporary siblings: the store itself and the folders its stages write into
_SWEPT = ("", "graphs", "aligned", "runs", "runs/*", "runs/*/spins", "aerial")
# exactly what atomic_dir / atomic_write leave: <name>.partial-<8 hex>[.ext] and <name>.old-<8 hex>
LEFTOVER = re.compile(r".+(\.partial-|\.old-)[0-9a-f]{8}(\.[A-Za-z0-9]+)?$")


def leftovers(root: Path) -> list[Path]:
    """Temporary files and folders of interrupted writes in the store at ``root``."""
    found: list[Path] = []
    for pattern in _SWEPT:
        for folder in sorted(Path(root).glob(pattern)) if pattern else [Path(root)]:
            if folder.is_dir():
                found += [p for p in folder.iterdir() if LEFTOVER.match(p.name)]
    found += sorted(Path(root).glob(".aerial-import-*"))
    return found


def holds_only_bookkeeping(root: Path) -> bool:
    """Whether ``root`` holds nothing but geoalign's own lock/cache folder, staging folders of
    killed imports and a runs/ folder that is empty or holds what a killed first import left
    (temporary folders, or run folders geoalign wrote before its ``dataset.yaml``): a folder a
    failed, killed or concurrent first import left, still free to become a store."""
    root = Path(root)
    made_by_geoalign = (root / LOCK_FILE.parts[0]).is_dir()
    for p in root.iterdir():
        if p.name == LOCK_FILE.parts[0] or p.name.startswith(".aerial-import-"):
            continue
        if p.name != "runs" or not p.is_dir():
            return False
        if not made_by_geoalign and any(not LEFTOVER.match(q.name) for q in p.iterdir()):
            return False
    return True


def clear_orphan_runs(root: Path) -> None:
    """Remove runs/ of a folder that ``holds_only_bookkeeping``: what is there belongs to no store
    (call only while holding the lock, before a first import writes its run)."""
    shutil.rmtree(Path(root) / "runs", ignore_errors=True)


def sweep_leftovers(root: Path) -> list[Path]:
    """Remove ``leftovers(root)`` (call only while holding the store's lock); returns them."""
    gone = leftovers(root)
    for p in gone:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return gone


@contextmanager
def store_lock(root: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold the store's write lock for ``what`` (e.g. "geoalign graph"); sweep leftovers first."""
    root = Path(root)
    path = root / LOCK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            raise GeoalignError(f"{root} is being written by {holder}; wait for it to finish") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{what} (pid {os.getpid()}, since {time.strftime('%H:%M:%S')}, {' '.join(sys.argv[:1])})\n")
        fh.flush()
        try:
            sweep_leftovers(root)
            yield
        finally:
            fh.seek(0)
            fh.truncate()
            fcntl.flock(fh, fcntl.LOCK_UN)
