"""The wall clock: injected into the core when running live (never used in replay)."""

from __future__ import annotations

import time


class WallClock:
    """UNIX time from the system clock."""

    def now_s(self) -> float:
        return time.time()
