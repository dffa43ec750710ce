"""The Ray executor: tasks on a local Ray (the machine's cores) or on a cluster (``address``).

Shared inputs go into Ray's object store once (``ray.put``); a task fetches one the first time its
worker process needs it (``Shared.get``). A worker that dies has its task retried by Ray
(``max_retries``) on another worker. The store a stage reads must be at the same path on every
node (a shared file system); results come back to the driver, which writes them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from geoalign.errors import GeoalignError
from geoalign.parallel.base import Executor, new_token
from geoalign.parallel.config import machine_cores
from geoalign.parallel.shared import RayShared, Shared

S = TypeVar("S")
I = TypeVar("I")  # noqa: E741
R = TypeVar("R")


def _call(fn: Callable[[Shared[Any], Any], Any], shared: Shared[Any], item: Any) -> Any:
    return fn(shared, item)


class RayExecutor(Executor):
    def __init__(self, workers: int | None = None, address: str | None = None, max_retries: int = 3) -> None:
        self._requested, self.address, self.max_retries = workers, address, max_retries
        self._started = False  # whether this executor called ray.init (and so shuts it down)
        self._remote: Any = None
        self.workers = workers or (machine_cores() if address is None else 1)

    def _ray(self) -> Any:
        try:
            import ray
        except ImportError:
            raise GeoalignError("--executor ray needs the ray package: pip install 'ray>=2.9'") from None
        if not ray.is_initialized():
            try:
                if self.address is None:
                    ray.init(
                        num_cpus=self.workers,
                        include_dashboard=False,
                        logging_level=logging.WARNING,
                        configure_logging=False,
                    )
                else:
                    ray.init(address=self.address, logging_level=logging.WARNING, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = self.address or "a local Ray"
                raise GeoalignError(f"could not start or join Ray ({where}): {exc}") from None
            self._started = True
        if self._remote is None:
            cpus = int(ray.cluster_resources().get("CPU", 1))
            self.workers = min(self._requested, cpus) if self._requested else cpus
            self._remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(_call)
        return ray

    def share(self, value: S) -> Shared[S]:
        ray = self._ray()
        return RayShared(new_token(), ray.put(value))

    def imap(self, fn: Callable[[Shared[S], I], R], shared: Shared[S], items: Sequence[I]) -> Iterator[tuple[int, R]]:
        ray = self._ray()
        todo = list(range(len(items)))[::-1]
        running: dict[Any, int] = {}
        try:
            while todo or running:
                while todo and len(running) < 2 * self.workers:  # a bounded window: results stream
                    i = todo.pop()
                    running[self._remote.remote(fn, shared, items[i])] = i
                finished, _ = ray.wait(list(running), num_returns=1)
                for ref in finished:
                    yield running.pop(ref), _get(ray, ref)
        finally:
            for ref in running:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started, self._remote = False, None


def _get(ray: Any, ref: Any) -> Any:
    """The task's result; its own exception as itself (a GeoalignError stays one line)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise
    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as exc:
        raise GeoalignError(f"a Ray worker died and its task ran out of retries: {exc}") from None
