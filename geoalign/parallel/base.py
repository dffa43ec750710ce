"""The executor interface and the in-process executor."""

from __future__ import annotations

import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from geoalign.parallel.shared import InlineShared, Shared

S = TypeVar("S")
I = TypeVar("I")  # noqa: E741
R = TypeVar("R")
Task = Callable[[Shared[Any], Any], Any]  # a module-level function: fn(shared, item) -> result


class Executor(ABC):
    """Runs ``fn(shared, item)`` for many items; ``fn`` must be a module-level function (it is
    sent by reference) and the items small and picklable."""

    workers: int

    @abstractmethod
    def share(self, value: S) -> Shared[S]:
        """``value`` made available to every task, sent once (not once per task)."""

    @abstractmethod
    def imap(self, fn: Callable[[Shared[S], I], R], shared: Shared[S], items: Sequence[I]) -> Iterator[tuple[int, R]]:
        """(index, result) of every item, in the order the tasks finish."""

    def release(self, shared: Shared[Any]) -> None:
        """Forget a shared input before the executor closes (a solve that shares a graph's
        partitions on a long-lived executor): here, and where the executor keeps a copy."""
        shared.release()

    def close(self) -> None:  # noqa: B027 (in-process: nothing to stop)
        """Stop what this executor started (a pool, a local Ray)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def new_token() -> str:
    return uuid.uuid4().hex


class InProcessExecutor(Executor):
    """Every task in this process, one after the other, in item order."""

    workers = 1

    def share(self, value: S) -> Shared[S]:
        return InlineShared(new_token(), value)

    def imap(self, fn: Callable[[Shared[S], I], R], shared: Shared[S], items: Sequence[I]) -> Iterator[tuple[int, R]]:
        try:
            for i, item in enumerate(items):
                yield i, fn(shared, item)
        finally:
            shared.release()
