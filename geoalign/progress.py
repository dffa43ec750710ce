"""Progress reporting: library code takes a ``Progress`` and never prints itself."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Protocol


class Progress(Protocol):
    def stage(self, name: str, total: int | None = None) -> StageProgress: ...


class StageProgress(Protocol):
    def __enter__(self) -> StageProgress: ...
    def __exit__(self, *exc) -> None: ...
    def advance(self, n: int = 1) -> None: ...


class _NullStage:
    def __enter__(self) -> _NullStage:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def advance(self, n: int = 1) -> None:
        return None


class NullProgress:
    """Reports nothing (tests, library use)."""

    def stage(self, name: str, total: int | None = None) -> _NullStage:
        return _NullStage()


class RichProgress:
    """One rich progress bar per stage, on stderr."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as _P

        self._progress = _P(
            TextColumn("{task.description:<28}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        )

    @contextmanager
    def running(self) -> Iterator[RichProgress]:
        with self._progress:
            yield self

    def stage(self, name: str, total: int | None = None) -> _RichStage:
        return _RichStage(self._progress, name, total)


class _RichStage:
    def __init__(self, progress, name: str, total: int | None) -> None:
        self._p, self._name, self._total = progress, name, total

    def __enter__(self) -> _RichStage:
        self._task = self._p.add_task(self._name, total=self._total or 1)
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self._p.update(self._task, completed=self._total or 1)

    def advance(self, n: int = 1) -> None:
        self._p.advance(self._task, n)
