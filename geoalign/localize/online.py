"""Online rasters: a sample's LiDAR spins placed with its label poses and rasterised, built in
contiguous chunks as tasks of an executor.

This module does not import torch: an executor's worker that only builds rasters starts without
it (torch's import is ~2.4 s of a worker's start on this machine).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoalign.errors import GeoalignError
from geoalign.io.atomic import PARTIAL_MARK, check_writable
from geoalign.io.spins import SpinReader
from geoalign.io.store import DatasetStore
from geoalign.localize.config import LocalizerConfig
from geoalign.localize.labels import LabelSource
from geoalign.localize.raster import accumulate_points, rasterize
from geoalign.parallel import Executor, ExecutorConfig, Shared, using
from geoalign.parallel.executor import chunks, each_result
from geoalign.progress import Progress


def spin_window(t_spins: np.ndarray, k: int, cfg: LocalizerConfig) -> np.ndarray:
    """Spin indices k-(spins-1)..k that lie within the last window_s seconds (ascending)."""
    j = np.arange(max(k - cfg.spins + 1, 0), k + 1)
    return j[t_spins[j] > t_spins[k] - cfg.window_s - 1e-6]


class OnlineRasterBuilder:
    """Online rasters from a store's spins, placed with a label source's poses."""

    def __init__(self, store: DatasetStore, labels: LabelSource, cfg: LocalizerConfig) -> None:
        self.store, self.labels, self.cfg = store, labels, cfg
        self._readers: dict[str, SpinReader] = {}
        self._spins: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

    def _spin(self, run: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        key = (run, k)
        if key not in self._spins:
            if run not in self._readers:
                self._readers[run] = self.store.spins(run)
            s = self._readers[run][k]
            if len(self._spins) > 4 * self.cfg.spins:  # a sliding window: samples come in order
                self._spins.pop(next(iter(self._spins)))
            self._spins[key] = (s.xyz, s.intensity)
        return self._spins[key]

    def build(self, run: str, k: int) -> np.ndarray:
        """(4, n, n) float32 online raster of spin ``k`` of ``run`` (heights in metres)."""
        reader = self._readers.get(run) or self.store.spins(run)
        self._readers[run] = reader
        t_spins = reader.timestamps
        window = spin_window(t_spins, int(k), self.cfg)
        spins = [self._spin(run, int(j)) for j in window]
        if sum(len(p) for p, _ in spins) == 0:
            raise GeoalignError(f"run {run}: spins {window[0]}..{window[-1]} hold no LiDAR points")
        T, _, _ = self.labels.run(run).at(t_spins[window])
        xyz, inten = accumulate_points(spins, T, T[-1], self.store.meta.T_vehicle_lidar)
        return rasterize(xyz, inten, self.cfg)


@dataclass(frozen=True)
class RasterTasks:
    """What every raster chunk shares, sent once per worker: the store (the spins are read where
    the task runs), the label poses, the raster config and the samples' runs and spins."""

    store: DatasetStore
    labels: LabelSource
    cfg: LocalizerConfig
    run: np.ndarray
    spin: np.ndarray


def raster_chunk(shared: Shared[RasterTasks], rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The float16 online rasters of samples ``rows`` and which of them have no points."""
    t = shared.get()
    builder = shared.derived("rasters", lambda: OnlineRasterBuilder(t.store, t.labels, t.cfg))
    n = t.cfg.raster_px
    out, empty = np.zeros((len(rows), 4, n, n), dtype=np.float16), np.zeros(len(rows), dtype=bool)
    for j, i in enumerate(rows):
        try:
            out[j] = builder.build(str(t.run[i]), int(t.spin[i]))
        except GeoalignError:
            empty[j] = True
    return out, empty


def build_online(
    store: DatasetStore,
    labels: LabelSource,
    cfg: LocalizerConfig,
    run: np.ndarray,
    spin: np.ndarray,
    path: Path | None,
    progress: Progress,
    region: str,
    executor: Executor | ExecutorConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The online rasters of spins ``spin`` of runs ``run`` (into a memory-mapped file when
    ``path``) and which of them have no points. The rasters are built in contiguous chunks
    (neighbouring samples share spins) as tasks of ``executor``; each chunk is written into the
    output as it arrives, so the driver holds one at a time."""
    n = cfg.raster_px
    shape = (len(run), 4, n, n)
    tmp = None
    out: np.ndarray
    if path is not None:
        check_writable(path.parent)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + PARTIAL_MARK + os.urandom(4).hex() + ".npy")
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=shape)
    else:
        out = np.zeros(shape, dtype=np.float16)
    empty = np.zeros(len(run), dtype=bool)
    try:
        with progress.stage(f"online rasters ({region})", total=len(run)) as bar, using(executor) as ex:
            # a raster takes ~25 ms: 32 a task keep Ray's cost per task small (docs/notes/scale.md)
            work = chunks(range(len(run)), ex.workers, most=32, least=32)
            shared = ex.share(RasterTasks(store, labels, cfg, run, spin))

            def write(c: int, chunk: tuple[np.ndarray, np.ndarray]) -> None:
                out[work[c]], empty[work[c]] = chunk
                bar.advance(len(work[c]))

            each_result(ex, raster_chunk, shared, work, write)
        if tmp is not None:
            assert path is not None and isinstance(out, np.memmap)  # tmp is set only with path, for open_memmap
            out.flush()
            del out
            os.replace(tmp, path)
            out = np.load(path, mmap_mode="r")
    except BaseException:
        if tmp is not None and tmp.exists():
            tmp.unlink()
        raise
    return out, empty
