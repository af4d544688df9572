"""A fixed-size window of the latest values (latencies), preallocated so that memory stays flat.

A ``collections.deque(maxlen=N)`` of Python floats grows by ~32 bytes per value until it is full:
at 1 kHz with a 10-minute window that is +32 KB/s for ten minutes, which looks like a leak in a
long session. :class:`Window` holds its values in one float64 array allocated up front.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np


class Window:
    """The last ``size`` values appended, oldest first.

    Supports ``len()``, iteration (oldest first), truthiness, :meth:`append`, :meth:`extend` and
    :meth:`array` (a copy, oldest first).
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"window size must be >= 1, got {size}")
        self._data = np.empty(int(size))
        self._next = 0  # values appended so far

    @property
    def size(self) -> int:
        return self._data.size

    def __len__(self) -> int:
        return min(self._next, self._data.size)

    def __bool__(self) -> bool:
        return self._next > 0

    def append(self, value: float) -> None:
        self._data[self._next % self._data.size] = value
        self._next += 1

    def extend(self, values: Iterable[float]) -> None:
        for v in values:
            self.append(v)

    def array(self) -> np.ndarray:
        n, size = self._next, self._data.size
        if n <= size:
            return self._data[:n].copy()
        k = n % size
        return np.concatenate([self._data[k:], self._data[:k]])

    def latest(self, n: int) -> np.ndarray:
        """The last ``n`` values (fewer if fewer were appended), oldest first."""
        a = self.array()
        return a[max(0, a.size - int(n)):]

    def __iter__(self) -> Iterator[float]:
        return iter(self.array().tolist())
