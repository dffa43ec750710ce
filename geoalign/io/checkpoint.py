"""Resumable per-item work (a stage's registrations): finished items are flushed in small atomic
Parquet chunks to a work folder tagged with the stage's input digests; a run with the same inputs
reuses them, anything else discards them. The vehicle-to-map registrations and the graph's loop
closures both go through it."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

from geoalign.io.atomic import atomic_write_text
from geoalign.io.tables import read_table, write_table

T = TypeVar("T")
INPUTS_FILE = "inputs.json"


class Checkpoint(Generic[T]):
    """``load()`` the items an interrupted run finished; ``record(item)`` each new one."""

    def __init__(
        self,
        work: Path,
        inputs: dict[str, str],
        *,
        to_columns: Callable[[list[T]], dict[str, np.ndarray]],
        from_columns: Callable[[dict[str, np.ndarray]], list[T]],
        key: Callable[[T], Hashable],
        every: int = 25,
    ) -> None:
        self.work, self.inputs, self.every = Path(work), inputs, every
        self.to_columns, self.from_columns, self.key = to_columns, from_columns, key
        self.buffer: list[T] = []

    def load(self) -> dict[Hashable, T]:
        """The items of an interrupted run with the same inputs (a folder of other inputs is removed)."""
        tag = self.work / INPUTS_FILE
        try:
            same = json.loads(tag.read_text()) == self.inputs
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(self.work, ignore_errors=True)
            return {}
        done: dict[Hashable, T] = {}
        for chunk in sorted(self.work.glob("chunk_*.parquet")):
            for item in self.from_columns(read_table(chunk)):
                done[self.key(item)] = item
        return done

    def record(self, item: T) -> None:
        self.buffer.append(item)
        if len(self.buffer) >= self.every:
            self.flush()

    def flush(self) -> None:
        if not self.buffer:
            return
        self.work.mkdir(parents=True, exist_ok=True)
        if not (self.work / INPUTS_FILE).is_file():
            atomic_write_text(self.work / INPUTS_FILE, json.dumps(self.inputs, sort_keys=True))
        n = len(list(self.work.glob("chunk_*.parquet")))
        write_table(self.work / f"chunk_{n:05d}.parquet", self.to_columns(self.buffer))
        self.buffer = []

    def clear(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)
