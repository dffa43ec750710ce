"""The executor choice: ``local`` (this machine's cores) or ``ray`` (a local Ray or a cluster)."""

from __future__ import annotations

import os
from dataclasses import dataclass

from geoalign.errors import GeoalignError

EXECUTOR_KINDS = ("local", "ray")


def machine_cores() -> int:
    """The cores this process may run on (its CPU affinity, not the whole machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class ExecutorConfig:
    """``kind``: ``local`` runs tasks in a process pool of ``workers`` (default: the machine's
    cores; 1 runs them in this process; a stage given no executor at all runs them in this
    process too); ``ray`` runs them as Ray tasks, on a local Ray started on
    ``workers`` cores or, with ``ray_address``, on that cluster (``workers`` default: its CPUs).

    Not part of any stage's config: where the tasks run does not change their results."""

    kind: str = "local"
    workers: int | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTOR_KINDS:
            raise GeoalignError(f"executor must be one of {', '.join(EXECUTOR_KINDS)}, got {self.kind!r}")
        if self.workers is not None and self.workers < 1:
            raise GeoalignError(f"executor workers must be >= 1, got {self.workers}")
        if self.ray_address is not None and self.kind != "ray":
            raise GeoalignError("--ray-address needs --executor ray")
