"""The stage skeleton, written once: input digests -> compute -> one atomic write -> meta.

Every stage output is written whole into a temp folder and renamed, with a ``meta.json`` that
records config, input digests, versions and timings, and a ``config.yaml`` with the effective
config, so a finished stage with the same inputs is skipped. ``STAGES`` names every stage and
where its output lives in a store.
"""

from __future__ import annotations

import hashlib
import json
import platform
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np
import yaml

import geoalign
from geoalign.io.atomic import atomic_dir, atomic_write_text
from geoalign.io.lock import store_lock

R = TypeVar("R")

META_JSON = "meta.json"
CONFIG_YAML = "config.yaml"
REPORT_JSON = "report.json"


@dataclass(frozen=True)
class StageSpec:
    """A stage's name on the command line, its output folder in a store and its title."""

    name: str
    kind: str  # top-level store folder: graphs, aligned
    folder: str
    title: str

    @property
    def relative(self) -> Path:
        return Path(self.kind) / self.folder


STAGES = {
    "graph": StageSpec("graph", "graphs", "self_consistent", "self-consistent graph"),
    "vehicle-to-map": StageSpec("vehicle-to-map", "aligned", "vehicle_to_map", "vehicle-to-map (map-consistent graph)"),
    "map-to-vehicle": StageSpec("map-to-vehicle", "aligned", "map_to_vehicle", "map-to-vehicle (warped aerial map)"),
}

# what a truth evaluation adds to a finished stage: (stage result, its temp output folder) ->
# extra report entries; it may also write truth figures and tables into that folder
Judge = Callable[[Any, Path], dict[str, Any]]


@dataclass(frozen=True)
class StageOutcome:
    report: dict[str, Any]
    reused: bool  # True when a current output was found and nothing was computed
    out: Path


@dataclass(frozen=True)
class Stage(Generic[R]):
    """One run of a stage: how to compute its result and how to write it."""

    out: Path  # the output folder
    inputs: dict[str, str]  # input digests (config included): the freshness key
    config: dict[str, Any]  # the effective config, written beside the output
    compute: Callable[[], R]
    write: Callable[[R, Path], dict[str, Any]]  # writes the files, returns the report
    store_root: Path | None = None  # the store to lock while the stage computes (io/lock.py)
    name: str = "a stage"
    work: Path | None = None  # its resume folder: cleared under the lock on --force and when done

    def run(self, *, force: bool = False, judge: Judge | None = None) -> StageOutcome:
        """Skip when current (unless ``force``; a read-only store can still be read); else, under
        the store's lock, check again, compute, and write atomically with report, config and meta."""
        if not force and is_current(self.out, self.inputs):
            return StageOutcome(read_stage_meta(self.out)["report"], True, self.out)
        if self.store_root is None:
            return self._run(force=force, judge=judge)
        with store_lock(self.store_root, f"geoalign {self.name}"):
            return self._run(force=force, judge=judge)

    def _run(self, *, force: bool, judge: Judge | None) -> StageOutcome:
        if not force and is_current(self.out, self.inputs):  # another writer finished it meanwhile
            return StageOutcome(read_stage_meta(self.out)["report"], True, self.out)
        if force and self.work is not None:  # --force starts clean, resume folder included
            shutil.rmtree(self.work, ignore_errors=True)
        outcome = self._compute_and_write(judge)
        if self.work is not None:
            shutil.rmtree(self.work, ignore_errors=True)
        return outcome

    def _compute_and_write(self, judge: Judge | None) -> StageOutcome:
        t0 = time.perf_counter()
        result = self.compute()
        with stage_output(self.out) as tmp:
            report = self.write(result, tmp)
            if judge is not None:
                report.update(judge(result, tmp))
            write_json(tmp / REPORT_JSON, report)
            atomic_write_text(tmp / CONFIG_YAML, yaml.safe_dump(_plain_tree(self.config), sort_keys=False))
            meta = stage_meta(self.config, self.inputs, {"total": time.perf_counter() - t0})
            write_json(tmp / META_JSON, {**meta, "report": report})
        return StageOutcome(report, False, self.out)


def _plain_tree(v: Any) -> Any:
    """Tuples as lists, numpy scalars as numbers: what YAML writes plainly."""
    if isinstance(v, dict):
        return {str(k): _plain_tree(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain_tree(x) for x in v]
    if isinstance(v, np.generic):  # np.float64 is a float, but YAML's safe dumper refuses it
        return v.item()
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return _plain(v)


# Settings added after stores were written, at any depth of a config, whose default computes what
# those stores hold: left out of a digest while at their default, so the stores stay current.
LATER_DEFAULTS: dict[str, Any] = {"fit_yaw_rate_bias": False, "remap_weak": False}


def digest_config(config: Any) -> str:
    return hashlib.sha256(json.dumps(_without_later_defaults(config), sort_keys=True, default=str).encode()).hexdigest()


def _without_later_defaults(config: Any) -> Any:
    if isinstance(config, dict):
        return {
            k: _without_later_defaults(v)
            for k, v in config.items()
            if not (k in LATER_DEFAULTS and v == LATER_DEFAULTS[k])
        }
    if isinstance(config, list | tuple):
        return [_without_later_defaults(v) for v in config]
    return config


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
    """A temp folder that becomes ``stage_dir`` only if the block finishes (a parent folder made
    for it is removed again when it fails: a failed first graph leaves no empty ``graphs/``)."""
    parent = Path(stage_dir).parent
    made = not parent.exists()
    parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_dir(Path(stage_dir), overwrite=overwrite) as tmp:
            yield Path(tmp)
    except BaseException:
        if made and parent.is_dir() and not any(parent.iterdir()):
            parent.rmdir()
        raise


def write_json(path: Path, data: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=True, default=_plain) + "\n")


def stage_meta(config: Any, inputs: dict[str, str], timings: dict[str, float]) -> dict[str, Any]:
    return {
        "config": config,
        "inputs": inputs,
        "timings_s": timings,
        "versions": {"geoalign": geoalign.__version__, "python": platform.python_version(), **_lib_versions()},
    }


def _lib_versions() -> dict[str, str]:
    """The installed versions, from the packages' metadata: importing them to ask would cost a stage
    that never uses torch 3 s (and gtsam and small_gicp carry no ``__version__``)."""
    out = {}
    for name in ("numpy", "gtsam", "small_gicp", "torch", "rasterio"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)
