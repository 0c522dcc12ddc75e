"""Counters of bad and ignored input.

Bad input never kills the daemon: it is counted under a short ``kind`` and reported
with a clear message through :mod:`logging` (configured at the edge, stderr by
default).  To keep a flood of garbage from drowning the log, each kind is logged the
first ``log_first`` times, then every ``log_every``-th time.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter

_log = logging.getLogger("gcs.input")


class Counters:
    """A tally of problems by kind, with rate-limited log messages.

    Thread-safe: link reader threads count while the main thread reads.
    """

    def __init__(self, log_first: int = 5, log_every: int = 1000) -> None:
        self._counts: Counter[str] = Counter()
        self._log_first = log_first
        self._log_every = log_every
        self._lock = threading.Lock()

    def problem(self, kind: str, message: str) -> None:
        """Count one problem of ``kind`` and log ``message`` (rate-limited)."""
        with self._lock:
            self._counts[kind] += 1
            n = self._counts[kind]
        if n <= self._log_first or n % self._log_every == 0:
            suffix = "" if n <= self._log_first else f" ({n} so far)"
            _log.warning("%s [%s]%s", message, kind, suffix)

    def count(self, kind: str, n: int = 1) -> None:
        """Count without logging (for expected, benign events such as a stale report)."""
        with self._lock:
            self._counts[kind] += n

    def __getitem__(self, kind: str) -> int:
        return self._counts[kind]

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
