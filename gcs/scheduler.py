"""Runs the monitor every ``cycle_s`` of the injected clock.

Cycle times lie on a fixed grid (multiples of ``cycle_s`` in UNIX time), so that a
replay reproduces its cycles, and so its events, exactly.  A cycle at time T sees
every report stamped <= T: the driver calls :meth:`Scheduler.advance` with a record's
time *before* ingesting it, and that runs only the cycles strictly earlier.
"""

from __future__ import annotations

import math

from gcs.monitor import CycleResult, Monitor


class Scheduler:
    def __init__(self, monitor: Monitor, cycle_s: float) -> None:
        if cycle_s <= 0:
            raise ValueError("cycle_s must be > 0")
        self.monitor = monitor
        self.cycle_s = cycle_s
        self._next_k: int | None = None

    @property
    def next_cycle_s(self) -> float | None:
        """Time of the next cycle, or None before the first data."""
        return None if self._next_k is None else self._next_k * self.cycle_s

    def _first_not_due(self, now_s: float, inclusive: bool) -> int:
        k = math.ceil(now_s / self.cycle_s)
        if k * self.cycle_s < now_s or (inclusive and k * self.cycle_s == now_s):
            k += 1
        return k

    def advance(self, now_s: float, inclusive: bool = False) -> list[CycleResult]:
        """Run every due cycle before ``now_s`` (or at it, with ``inclusive``)."""
        if self._next_k is None:
            self._next_k = self._first_not_due(now_s, inclusive)
        results: list[CycleResult] = []
        while True:
            t = self._next_k * self.cycle_s
            if t > now_s or (t == now_s and not inclusive):
                break
            if len(self.monitor.store) == 0 and not len(self.monitor.lifecycle):
                # Nothing to watch: jump over the idle stretch instead of spinning through it.
                self._next_k = max(self._next_k, self._first_not_due(now_s, inclusive))
                break
            results.append(self.monitor.cycle(t))
            self._next_k += 1
        return results
