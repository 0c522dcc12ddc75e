"""``improved+``'s wall-clock deadline, checked between bounded pieces of work (issue 10: punctuality).

A solve with ``deadline_s`` and a clock ``now_s`` must return within about ``deadline_s``
whatever the size.  :class:`Deadline` is that budget less a reserve (:data:`RESERVE`, for
flying and describing the plan once the search stops).  The long phases of ``improved+``
(the beam search, each colony step, the local search's neighbourhoods, their scoring and the
exact first-conflict clearing) call :meth:`Deadline.check` between pieces of bounded work;
it raises :class:`DeadlinePassedError`, which each phase catches where its best plan so far is safe.

Only the clock is read: nothing here draws a random number, so a deadline that does not bind
changes no result.  The work budget (``work_evals``, replay) is not checked here: it keeps its
own, coarser checks (:mod:`gcs.resolver.work`).
"""

from __future__ import annotations

from collections.abc import Callable

RESERVE = 0.05  # the share of the deadline kept for building the plan after the search stops


class DeadlinePassedError(Exception):
    """The search's share of the deadline is spent: unwind to the best plan so far."""


class Deadline:
    """Ends the search at ``start_s + budget_s * (1 - reserve)`` on the clock ``now_s`` (monotonic seconds)."""

    def __init__(self, now_s: Callable[[], float], start_s: float, budget_s: float, reserve: float = RESERVE) -> None:
        self.now_s = now_s
        self.end_s = start_s + budget_s * (1.0 - reserve)
        self.passed = False  # latched: once passed, the clock is not read again

    def due(self) -> bool:
        """Whether the search's time is up."""
        if not self.passed and self.now_s() >= self.end_s:
            self.passed = True
        return self.passed

    def check(self) -> None:
        """Raise :class:`DeadlinePassedError` when the search's time is up."""
        if self.due():
            raise DeadlinePassedError
