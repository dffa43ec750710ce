"""Large task inputs sent once, and what a worker derives from them kept once per process.

A ``Shared`` handle is small and picklable; ``get()`` in a worker loads the value the first time
(from the driver's memory, a pickle file of the local pool, or Ray's object store) and keeps it for
the tasks after. ``derived(name, build)`` keeps what a worker builds from it (a prepared DSM
target, an opened store), so a task pays for neither but the first one in each process.
"""

from __future__ import annotations

import pickle
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

T = TypeVar("T")
D = TypeVar("D")

_KEEP_TOKENS = 4  # shared inputs kept per process: a stage uses one or two at a time
_values: OrderedDict[str, Any] = OrderedDict()
_derived: dict[tuple[str, str], Any] = {}


class Shared(ABC, Generic[T]):
    """A handle to one shared input; ``token`` names it in every process."""

    def __init__(self, token: str) -> None:
        self.token = token

    @abstractmethod
    def _load(self) -> T: ...

    def get(self) -> T:
        if self.token not in _values:
            _values[self.token] = self._load()
            while len(_values) > _KEEP_TOKENS:
                old, _ = _values.popitem(last=False)
                for key in [k for k in _derived if k[0] == old]:
                    del _derived[key]
        _values.move_to_end(self.token)
        return _values[self.token]

    def derived(self, name: str, build: Callable[[], D]) -> D:
        """``build()`` once per process and shared input (the value must be ``get()``-able)."""
        self.get()
        key = (self.token, name)
        if key not in _derived:
            _derived[key] = build()
        return _derived[key]

    def release(self) -> None:
        """Forget the value and what was derived from it in this process."""
        _values.pop(self.token, None)
        for key in [k for k in _derived if k[0] == self.token]:
            del _derived[key]


class InlineShared(Shared[T]):
    """For tasks run in this process: the value itself (never pickled)."""

    def __init__(self, token: str, value: T) -> None:
        super().__init__(token)
        self._value = value

    def _load(self) -> T:
        return self._value

    def __getstate__(self) -> dict:
        raise TypeError("an in-process shared input cannot be sent to another process")


class FileShared(Shared[T]):
    """For a local process pool: a pickle file the workers read once."""

    def __init__(self, token: str, path: Path) -> None:
        super().__init__(token)
        self.path = str(path)

    def _load(self) -> T:
        with open(self.path, "rb") as f:
            return pickle.load(f)


class RayShared(Shared[T]):
    """For Ray: an object in Ray's object store (put once by the driver)."""

    def __init__(self, token: str, ref: Any) -> None:
        super().__init__(token)
        self.ref = ref

    def _load(self) -> T:
        import ray

        return ray.get(self.ref)
