"""How a stage gets an executor, and its results in item order."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from geoalign.parallel.base import Executor, InProcessExecutor
from geoalign.parallel.config import ExecutorConfig, machine_cores
from geoalign.parallel.local import ProcessPoolTaskExecutor
from geoalign.parallel.ray_executor import RayExecutor
from geoalign.parallel.shared import Shared

S = TypeVar("S")
I = TypeVar("I")  # noqa: E741
R = TypeVar("R")


def open_executor(cfg: ExecutorConfig | None = None) -> Executor:
    """The executor ``cfg`` names; a pool or a Ray starts on first use, not here."""
    cfg = cfg or ExecutorConfig()
    if cfg.kind == "ray":
        return RayExecutor(cfg.workers, cfg.ray_address)
    workers = cfg.workers or machine_cores()
    if workers == 1:
        return InProcessExecutor()
    return ProcessPoolTaskExecutor(workers)


@contextmanager
def using(executor: Executor | ExecutorConfig | None) -> Iterator[Executor]:
    """An executor for one stage: a given ``Executor`` is used as it is (its owner closes it); a
    config opens one that is closed afterwards; None runs the tasks in this process, as a library
    call always did (the command line passes a config: ``--executor local`` is the pool)."""
    if isinstance(executor, Executor):
        yield executor
        return
    ex = open_executor(executor) if executor is not None else InProcessExecutor()
    try:
        yield ex
    finally:
        ex.close()


def run_ordered(
    executor: Executor,
    fn: Callable[[Shared[S], I], R],
    shared: Shared[S],
    items: Sequence[I],
    on_result: Callable[[int, R], None] | None = None,
) -> list[R]:
    """Every item's result in item order, whatever order the tasks finish in; ``on_result(index,
    result)`` is called as each one arrives (to checkpoint it or advance a progress bar)."""
    out: list[Any] = [None] * len(items)

    def keep(i: int, r: R) -> None:
        out[i] = r
        if on_result is not None:
            on_result(i, r)

    each_result(executor, fn, shared, items, keep)
    return out


def each_result(
    executor: Executor,
    fn: Callable[[Shared[S], I], R],
    shared: Shared[S],
    items: Sequence[I],
    on_result: Callable[[int, R], None],
) -> None:
    """``on_result(index, result)`` for every item as its task finishes, nothing kept (a stage that
    writes each result away, such as the online rasters into their cache); an error if the
    executor returned fewer results than items."""
    got = [False] * len(items)
    for i, r in executor.imap(fn, shared, items):
        got[i] = True
        on_result(i, r)
    missing = got.count(False)
    if missing:
        raise RuntimeError(f"the executor returned no result for {missing} of {len(items)} tasks")


def chunks(items: Sequence[I], workers: int, most: int = 16, per_worker: int = 4, least: int = 1) -> list[list[I]]:
    """``items`` cut into contiguous chunks: about ``per_worker`` chunks per worker (so a slow one
    does not hold the stage up) and at most ``most`` items each (so a kill loses little); one item
    each for one worker (in this process a chunk saves nothing, and each result is recorded as it
    finishes), but never fewer than ``least``: items that take about as long as a task's round trip
    through Ray (~10 ms) need several per task on any executor."""
    if not items:
        return []
    size = 1 if workers == 1 else max(1, min(most, -(-len(items) // (per_worker * workers))))
    return [list(items[i : i + max(size, least)]) for i in range(0, len(items), max(size, least))]
