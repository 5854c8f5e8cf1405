"""A window of the last N values of one interval, with percentiles that cost no sort.

Both sides of the CAN path keep such windows on their critical thread: the backend the SYNC-to-last-
frame latency of every good reading (drivers/can/backend.py ``CanStats``, read by a status query),
the emulator the SYNC and command timings of every period (drivers/can/emulator.py, printed every
``--status-period``). Sorting a full window of 65536 floats takes ~25 ms on this project's VM: in the
emulator, at SCHED_FIFO, three such sorts per status line stalled the SYNC answers for up to 78 ms
and tripped the target's ``stale_sensor`` (bench/bench_can_stats.py measures the two ways).
"""

from __future__ import annotations

import math
from array import array
from collections import deque

import numpy as np

WINDOW = 1 << 16  # values a window keeps by default


class LatencyWindow:
    """The last ``size`` values (s) of one interval. :meth:`add` is O(1): the value goes into a ring
    and its 1 us bin (0 .. ``top``, plus one overflow bin) into a histogram, the value it overwrites
    leaves its bin; values in the overflow bin (beyond ``top``: rare) are also kept, in order, in a
    FIFO. :meth:`percentiles_us` reads p50, p99 and max off the cumulative counts: the upper edge of
    their bin (1 us resolution, rounded up), exact in the overflow bin. Its cost is that of a cumsum
    over ``top`` in us bins plus a sort of the overflow values only. Negative values count in bin 0."""

    __slots__ = ("size", "values", "n", "counts", "_mask", "_top", "_over")

    def __init__(self, top: float, size: int = WINDOW) -> None:
        if size <= 0 or size & (size - 1):
            raise ValueError(f"LatencyWindow size must be a power of two, got {size}")
        if not top > 0.0:
            raise ValueError(f"LatencyWindow top must be > 0 s, got {top}")
        self.size = size
        self._mask = size - 1
        self.values = array("d", bytes(8 * size))
        self.n = 0  # values seen
        self._top = max(1, math.ceil(top * 1e6))  # the overflow bin: >= top (whole us)
        self.counts = array("q", bytes(8 * (self._top + 1)))
        self._over: deque[float] = deque()  # the window's overflow values, oldest first

    def add(self, x: float) -> None:
        """One value, s (a NaN or infinite one is not a duration: ignored)."""
        if not math.isfinite(x):
            return
        i = self.n & self._mask
        top = self._top
        c = self.counts
        if self.n >= self.size:
            b = int(self.values[i] * 1e6)
            if b >= top:
                c[top] -= 1
                self._over.popleft()  # FIFO: the oldest value in the window is the oldest overflow
            else:
                c[b if b > 0 else 0] -= 1
        self.values[i] = x
        b = int(x * 1e6)
        if b >= top:
            c[top] += 1
            self._over.append(x)
        else:
            c[b if b > 0 else 0] += 1
        self.n += 1

    @property
    def overflow(self) -> int:
        """Values in the window beyond ``top``."""
        return len(self._over)

    def ordered(self) -> list[float]:
        """The window's values (s), oldest first."""
        n = self.n
        if n <= self.size:
            return self.values[:n].tolist()
        k = n & self._mask
        return (self.values[k:] + self.values[:k]).tolist()

    def percentiles_us(self) -> dict:
        """{"n", "p50", "p99", "max"} over the window (n: the values in it), us; None when empty."""
        counts = np.frombuffer(self.counts, dtype=np.int64)
        cum = np.cumsum(counts)
        n = int(cum[-1])
        if n <= 0:
            return {"n": 0, "p50": None, "p99": None, "max": None}
        top = self._top
        over = sorted(self._over.copy())  # copy(): atomic under the GIL, whoever adds meanwhile
        below = int(cum[top - 1])

        def at(rank: int) -> float:
            if rank < below or not over:
                return float(np.searchsorted(cum, min(rank, below - 1), side="right") + 1)
            return over[min(rank - below, len(over) - 1)] * 1e6

        return {"n": n, "p50": at(n // 2), "p99": at(min(n - 1, int(n * 0.99))), "max": at(n - 1)}
