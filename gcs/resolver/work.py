"""The resolver's work clock: a deterministic measure of how much a solve has done.

The unit is the SEPARATION EVALUATION: the exact closest approach of one pair (UAV-UAV or
UAV-intruder) over one step's straight segments (:func:`gcs.resolver.separation.segment_min_distance`,
one element).  Every part of a solve measures separation that way: the colony's tours and
their redraws, the beam-search warm start and re-planning, the local search and the final
check of the plan, so the count follows what the solve has spent, and is the same on every run
and every machine (it depends on the problem and the seed only).

A :class:`WorkMeter` counts while it is :meth:`~WorkMeter.counting` (a context variable: the
solve that runs inside it, in this thread or task, is the one charged); with ``limit_evals`` it
says when the budget is spent, which a solve checks where it checks its wall-clock deadline.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

_ACTIVE: ContextVar[WorkMeter | None] = ContextVar("gcs_resolver_work_meter", default=None)


class WorkMeter:
    """Separation evaluations counted (``evals``) against an optional budget (``limit_evals``)."""

    def __init__(self, limit_evals: int | None = None) -> None:
        if limit_evals is not None and limit_evals < 0:
            raise ValueError(f"limit_evals must be None or >= 0, got {limit_evals!r}")
        self.limit_evals = limit_evals
        self.evals = 0

    def spent(self) -> bool:
        """Whether the budget is used up (never without one)."""
        return self.limit_evals is not None and self.evals >= self.limit_evals

    @contextmanager
    def counting(self) -> Iterator[WorkMeter]:
        """Charge this meter with every separation evaluation made inside the block."""
        token = _ACTIVE.set(self)
        try:
            yield self
        finally:
            _ACTIVE.reset(token)


def charge(evals: int) -> None:
    """Count ``evals`` separation evaluations on the meter counting now, if any."""
    meter = _ACTIVE.get()
    if meter is not None:
        meter.evals += evals


def counted() -> int:
    """The separation evaluations counted so far by the meter counting now (0 without one)."""
    meter = _ACTIVE.get()
    return 0 if meter is None else meter.evals
