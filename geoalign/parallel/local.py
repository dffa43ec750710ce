"""The local executor: a pool of worker processes over this machine's cores.

Processes, not threads: small_gicp's Python binding keeps the GIL during a registration
(docs/scale.md measures it), so threads would run one registration at a time. Workers are started
with ``spawn`` (a fork of a process that already runs gtsam's or torch's threads can deadlock).
A worker that dies (killed, out of memory) breaks the pool: a new pool takes the tasks that had
not finished, up to ``restarts`` times. A driver that dies takes its workers with it (Linux: the
kernel signals them), so a killed stage leaves no registrations running on.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import pickle
import shutil
import signal
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TypeVar

from geoalign.errors import GeoalignError
from geoalign.io.atomic import hold_folder, remove_if_abandoned
from geoalign.parallel.base import Executor, new_token
from geoalign.parallel.shared import FileShared, Shared

S = TypeVar("S")
I = TypeVar("I")  # noqa: E741
R = TypeVar("R")


_PR_SET_PDEATHSIG = 1  # prctl(2): the signal this process gets when its parent dies
SHARED_PREFIX = "geoalign-shared-"  # the folders (in the temporary directory) of the shared inputs


def _die_with_parent(parent: int) -> None:
    """Pool initializer: a worker is killed when the driver that started it dies (elsewhere than
    Linux, it notices only when it asks for its next task)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the driver died before the call above
        os._exit(1)


class ProcessPoolTaskExecutor(Executor):
    def __init__(self, workers: int, restarts: int = 3) -> None:
        self.workers, self.restarts = workers, restarts
        self._pool: ProcessPoolExecutor | None = None
        self._folder: Path | None = None
        self._folder_lock: int | None = None  # an flock on _folder while this executor lives

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_die_with_parent,
                initargs=(os.getpid(),),
            )
        return self._pool

    def share(self, value: S) -> Shared[S]:
        if self._folder is None:
            for old in Path(tempfile.gettempdir()).glob(SHARED_PREFIX + "*"):
                remove_if_abandoned(old)  # a killed driver's (kill -9 leaves its inputs, tens of MB)
            self._folder = Path(tempfile.mkdtemp(prefix=SHARED_PREFIX))
            self._folder_lock = hold_folder(self._folder)
        token = new_token()
        path = self._folder / f"{token}.pickle"
        with open(path, "wb") as f:
            pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
        return FileShared(token, path)

    def release(self, shared: Shared[S]) -> None:
        super().release(shared)
        if isinstance(shared, FileShared):
            Path(shared.path).unlink(missing_ok=True)  # workers that loaded it keep their copy

    def imap(self, fn: Callable[[Shared[S], I], R], shared: Shared[S], items: Sequence[I]) -> Iterator[tuple[int, R]]:
        todo = list(range(len(items)))[::-1]  # popped from the end: submitted in item order
        running: dict[Future, int] = {}
        deaths = 0
        try:
            while todo or running:
                pool = self._get_pool()
                try:
                    while todo and len(running) < 2 * self.workers:  # a bounded window: results stream
                        i = todo.pop()
                        running[pool.submit(fn, shared, items[i])] = i
                    finished, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        result = fut.result()  # a dead worker raises here: fut stays to be resubmitted
                        yield running.pop(fut), result
                except BrokenProcessPool:
                    deaths += 1
                    if deaths > self.restarts:
                        raise GeoalignError(
                            f"a worker process died {deaths} times (killed, out of memory, or unable to "
                            "start: a script read from standard input, or one without an "
                            "`if __name__ == '__main__':` guard, cannot start spawned workers; run it from "
                            "a file with the guard, or with one worker); rerun to resume from the finished tasks"
                        ) from None
                    todo.extend(sorted(running.values(), reverse=True))  # resubmitted, item order kept
                    running.clear()
                    self._drop_pool()
        finally:
            for fut in running:
                fut.cancel()

    def _drop_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None
        if self._folder_lock is not None:
            os.close(self._folder_lock)
            self._folder_lock = None
