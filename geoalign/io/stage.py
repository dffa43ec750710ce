"""Stage outputs: written whole into a temp folder and renamed, with a ``meta.json`` that records
config, input digests, versions and timings, so a finished stage with the same inputs is skipped."""

from __future__ import annotations

import hashlib
import json
import platform
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import geoalign
from geoalign.io.atomic import atomic_dir

META_JSON = "meta.json"


def digest_files(paths: list[Path]) -> str:
    """sha256 over the names, sizes and first/last MiB of files (big spin files stay cheap)."""
    h = hashlib.sha256()
    for p in sorted(Path(x) for x in paths):
        h.update(str(p.name).encode())
        size = p.stat().st_size
        h.update(str(size).encode())
        with open(p, "rb") as fh:
            h.update(fh.read(1 << 20))
            if size > 2 << 20:
                fh.seek(-(1 << 20), 2)
                h.update(fh.read())
    return h.hexdigest()


def digest_config(config: Any) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def is_current(stage_dir: Path, inputs: dict[str, str]) -> bool:
    """True when ``stage_dir`` holds a finished stage made from exactly these input digests."""
    meta = Path(stage_dir) / META_JSON
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("inputs") == inputs
    except json.JSONDecodeError:
        return False


def read_stage_meta(stage_dir: Path) -> dict[str, Any]:
    return json.loads((Path(stage_dir) / META_JSON).read_text())


@contextmanager
def stage_output(stage_dir: Path, overwrite: bool = True) -> Iterator[Path]:
    """A temp folder that becomes ``stage_dir`` only if the block finishes."""
    Path(stage_dir).parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(Path(stage_dir), overwrite=overwrite) as tmp:
        yield Path(tmp)


def write_json(path: Path, data: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=True, default=_plain) + "\n")


def stage_meta(config: Any, inputs: dict[str, str], timings: dict[str, float]) -> dict[str, Any]:
    return {"config": config, "inputs": inputs, "timings_s": timings,
            "versions": {"geoalign": geoalign.__version__, "python": platform.python_version(), **_lib_versions()}}


def _lib_versions() -> dict[str, str]:
    out = {}
    for name in ("numpy", "gtsam", "small_gicp", "torch", "rasterio"):
        try:
            mod = __import__(name)
            out[name] = str(getattr(mod, "__version__", "?"))
        except ImportError:
            continue
    return out


def _plain(v: Any) -> Any:
    import numpy as np

    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)
