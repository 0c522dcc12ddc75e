"""Injected clocks.

The core never reads the wall clock.  Live, the adapters hand in a wall clock; in
replay the log clock (the timestamp of the last record read) drives everything, so a
replay reproduces its events exactly.
"""

from __future__ import annotations

from typing import Protocol


class Clock(Protocol):
    """Source of the current time in UNIX seconds."""

    def now_s(self) -> float: ...


class ManualClock:
    """A clock that only moves when told to: the log clock in replay, and tests."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = start_s

    def now_s(self) -> float:
        return self._now_s

    def set(self, t_s: float) -> None:
        """Move to ``t_s``; a clock never runs backwards, so earlier times are ignored."""
        if t_s > self._now_s:
            self._now_s = t_s
