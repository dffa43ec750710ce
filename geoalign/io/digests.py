"""Input digests by content, cheaply: a file's sha256 is computed once and cached in the store
(``.geoalign/digests.json``) under its path, size and modification time, and computed again only
when one of those changes. A stage's freshness key is a digest over its inputs' digests, so a byte
changed anywhere in a GB spin file makes the stage run again, and an untouched store costs a stat
per file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from geoalign.io.atomic import atomic_write_text

CACHE_FILE = Path(".geoalign") / "digests.json"
_CHUNK = 1 << 22


def content_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


class DigestCache:
    """File digests of one store, keyed by store-relative path, valid while (size, mtime) hold."""

    def __init__(self, root: Path) -> None:
        self.root, self.path = Path(root), Path(root) / CACHE_FILE
        try:
            self.entries: dict[str, list] = json.loads(self.path.read_text())
        except (OSError, ValueError):
            self.entries = {}  # no cache yet, or a damaged one: recompute
        self.changed = False

    def digest(self, path: Path) -> str:
        st = os.stat(path)
        try:
            key = str(Path(path).resolve().relative_to(self.root.resolve()))
        except ValueError:
            key = str(Path(path).resolve())  # outside the store: cached under its absolute path
        hit = self.entries.get(key)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return str(hit[2])
        sha = content_sha256(path)
        self.entries[key] = [st.st_size, st.st_mtime_ns, sha]
        self.changed = True
        return sha

    def save(self) -> None:
        """Best effort: a read-only store is still read (its digests are computed again next time)."""
        if self.changed:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_text(self.path, json.dumps(self.entries, sort_keys=True))
            except OSError:
                return
            self.changed = False


def digest_files(paths: list[Path], *, store_root: Path | None = None) -> str:
    """sha256 over the names and content digests of ``paths`` (order-free); with ``store_root``,
    through that store's digest cache."""
    cache = DigestCache(store_root) if store_root is not None else None
    h = hashlib.sha256()
    for p in sorted(Path(x) for x in paths):
        h.update(p.name.encode())
        h.update((cache.digest(p) if cache is not None else content_sha256(p)).encode())
    if cache is not None:
        cache.save()
    return h.hexdigest()
