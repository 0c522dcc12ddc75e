"""Wall clocks: injected into the core when running live (never used in replay)."""

from __future__ import annotations

import time


class WallClock:
    """UNIX time from the system clock."""

    scale = 1.0  # clock seconds per wall second, as for ScaledClock

    def now_s(self) -> float:
        return time.time()


class ScaledClock:
    """UNIX time that runs ``scale`` times faster than the wall, from the moment it is made.

    ``gcs run --time-scale N`` follows a simulator that runs N x real time (ArduPilot SITL
    ``--speedup N``): velocities and intervals then agree with what the vehicles report.
    Monotonic underneath: it never jumps with the system clock.
    """

    def __init__(self, scale: float = 1.0) -> None:
        if not scale > 0:
            raise ValueError(f"time scale must be > 0, got {scale!r}")
        self.scale = scale
        self._unix0 = time.time()
        self._mono0 = time.monotonic()

    def now_s(self) -> float:
        return self._unix0 + (time.monotonic() - self._mono0) * self.scale
