"""Events the core emits, and their JSON-line form.

Times: ``time_s`` is the cycle time (UNIX s, log clock in replay); every other ``*_s``
of a conflict is relative to it.  JSON numbers are rounded to the millisecond and
millimetre so that golden replay outputs are stable across platforms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol


def _r(x: float) -> float:
    return round(float(x), 3)


@dataclass(frozen=True, slots=True)
class ConflictEvent:
    """A pair in predicted conflict: emitted on entry, on confirmation and on material change."""

    time_s: float
    a: str
    b: str
    t_in_s: float
    t_out_s: float
    t_cpa_s: float
    d_cpa_m: float
    confirmed: bool

    def to_dict(self) -> dict[str, Any]:
        return {"event": "conflict", "time": _r(self.time_s), "a": self.a, "b": self.b,
                "t_in_s": _r(self.t_in_s), "t_out_s": _r(self.t_out_s), "t_cpa_s": _r(self.t_cpa_s),
                "d_cpa_m": _r(self.d_cpa_m), "confirmed": self.confirmed}


@dataclass(frozen=True, slots=True)
class ConflictCleared:
    """A pair no longer predicted in conflict (or one of its tracks was lost)."""

    time_s: float
    a: str
    b: str
    reason: str = "resolved"  # "resolved": prediction no longer conflicts; "track_lost"

    def to_dict(self) -> dict[str, Any]:
        return {"event": "conflict_cleared", "time": _r(self.time_s), "a": self.a, "b": self.b,
                "reason": self.reason}


@dataclass(frozen=True, slots=True)
class TrackEvent:
    """A track appeared (first usable report) or was dropped for timeout."""

    kind: str  # "track_new" | "track_lost"
    time_s: float
    track_id: str

    def to_dict(self) -> dict[str, Any]:
        return {"event": self.kind, "time": _r(self.time_s), "track": self.track_id}


class Event(Protocol):
    """Anything the core emits: it has a cycle time and a JSON form."""

    @property
    def time_s(self) -> float: ...

    def to_dict(self) -> dict[str, Any]: ...
