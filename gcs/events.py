"""Events the core emits, and their JSON-line form.

Times: ``time_s`` is the cycle time (UNIX s, log clock in replay); every other ``*_s``
of a conflict is relative to it.  JSON numbers are rounded to the millisecond and
millimetre so that golden replay outputs are stable across platforms.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import json
import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

_SEPARATORS = (", ", ": ")  # the --json line's (and the Zenoh samples')
_PLAIN = re.compile(r"[ !#-\[\]-~]*")  # printable ASCII but the quote and the backslash: JSON as it is


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector paused while a cycle's events are made, then as it was.

    Every event made is kept (none is garbage), yet each 700 allocations set the collector off,
    and its older generations walk every object alive: at 30,000 busy tracks, with 30,000 events
    a cycle, that was a third of the lifecycle's time.  Paused, the new objects are looked at
    once, at the next collection after."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _r(x: float) -> float:
    return round(float(x), 3)


def _num(x: float) -> str:
    """``json.dumps(_r(x))``, faster (a --json line holds five, and a busy cycle tens of thousands of lines).

    ``f"{x:.3f}"`` rounds correctly, as ``round`` does; below 1e11 the doubles are finer than a
    thousandth, so its digits, less the trailing zeros, are ``repr(round(x, 3))``'s.  NaN, the
    infinities and larger values go the long way."""
    if -1e11 < x < 1e11:  # False for NaN
        s = f"{x:.3f}".rstrip("0")
        return s + "0" if s[-1] == "." else s
    v = _r(x)
    return repr(v) if math.isfinite(v) else json.dumps(v)


@functools.lru_cache(maxsize=1 << 16)
def _str(s: str) -> str:
    """``json.dumps(s)``, faster for the names that come again and again."""
    return f'"{s}"' if _PLAIN.fullmatch(s) else json.dumps(s)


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

    def to_json(self) -> str:
        """``json_line`` of it: the JSON of :meth:`to_dict`, built directly (thousands a cycle at scale)."""
        return (f'{{"event": "conflict", "time": {_num(self.time_s)}, "a": {_str(self.a)}, "b": {_str(self.b)}, '
                f'"t_in_s": {_num(self.t_in_s)}, "t_out_s": {_num(self.t_out_s)}, "t_cpa_s": {_num(self.t_cpa_s)}, '
                f'"d_cpa_m": {_num(self.d_cpa_m)}, "confirmed": {"true" if self.confirmed else "false"}}}')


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

    def to_json(self) -> str:
        return (f'{{"event": "conflict_cleared", "time": {_num(self.time_s)}, "a": {_str(self.a)}, '
                f'"b": {_str(self.b)}, "reason": {_str(self.reason)}}}')


@dataclass(frozen=True, slots=True)
class TrackEvent:
    """A track appeared (first usable report) or was dropped for timeout."""

    kind: str  # "track_new" | "track_lost"
    time_s: float
    track_id: str

    def to_dict(self) -> dict[str, Any]:
        return {"event": self.kind, "time": _r(self.time_s), "track": self.track_id}

    def to_json(self) -> str:
        return f'{{"event": {_str(self.kind)}, "time": {_num(self.time_s)}, "track": {_str(self.track_id)}}}'


@dataclass(frozen=True, slots=True)
class CommandEvent:
    """gcs acts on a fleet vehicle: ``takeover`` (to ``mode``), ``setpoint`` (a plan step starts) or ``hold``.

    ``course_deg`` is a compass course (clockwise from north); ``at_s`` when the step
    starts (absolute, UNIX s on the injected clock).
    """

    time_s: float
    vehicle: str
    action: str  # "takeover" | "setpoint" | "hold"
    plan: str
    mode: str | None = None  # takeover: the mode flown in; its restore mode in ``restore_mode``
    restore_mode: str | None = None
    step: int | None = None
    course_deg: float | None = None
    speed_mps: float | None = None
    at_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"event": "command", "time": _r(self.time_s), "vehicle": self.vehicle,
                               "action": self.action, "plan": self.plan}
        for key in ("mode", "restore_mode", "step"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        for key in ("course_deg", "speed_mps", "at_s"):
            value = getattr(self, key)
            if value is not None:
                out[key] = _r(value)
        return out


@dataclass(frozen=True, slots=True)
class AckEvent:
    """A vehicle's COMMAND_ACK to one of our commands."""

    time_s: float
    vehicle: str
    command: str  # e.g. "MAV_CMD_DO_SET_MODE"
    result: str  # e.g. "ACCEPTED"

    def to_dict(self) -> dict[str, Any]:
        return {"event": "ack", "time": _r(self.time_s), "vehicle": self.vehicle, "command": self.command,
                "result": self.result}


@dataclass(frozen=True, slots=True)
class ReleaseEvent:
    """A vehicle handed back, in ``mode`` (its mode before the takeover).

    ``reason``: ``plan_done`` (its plan ended or it reached its goal), ``clear`` (flying
    straight to its goal no longer conflicts within the look-ahead) or ``shutdown``.
    """

    time_s: float
    vehicle: str
    plan: str
    mode: str
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"event": "release", "time": _r(self.time_s), "vehicle": self.vehicle, "plan": self.plan,
                "mode": self.mode, "reason": self.reason}


@dataclass(frozen=True, slots=True)
class AlarmEvent:
    """Something an operator must see: gcs could not do what separation needs.

    ``reason``: ``pilot_took_over``, ``not_commandable``, ``takeover_refused``,
    ``non_conforming``, ``link_lost``, ``infeasible``, ``release_unconfirmed``.
    """

    time_s: float
    vehicle: str | None
    reason: str
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return {"event": "alarm", "time": _r(self.time_s), "vehicle": self.vehicle, "reason": self.reason,
                "detail": self.detail}


@dataclass(frozen=True, slots=True)
class SummaryEvent:
    """The run's totals: the last event of every run (replay or live), in a view of its own.

    ``last_s`` is the time of the last packet read (None when there was none); ``counters``
    the input problem counts by kind, sorted by kind.
    """

    last_s: float | None
    records: int  # packets read (tlog records, or packets received on the links)
    reports: int  # position reports accepted by the track store
    cycles: int
    tracks: int  # tracks held at the end
    active_conflicts: int
    counters: tuple[tuple[str, int], ...] = ()

    @property
    def time_s(self) -> float:
        return math.nan if self.last_s is None else self.last_s

    def to_dict(self) -> dict[str, Any]:
        return {"event": "summary", "time": None if self.last_s is None else _r(self.last_s),
                "records": self.records, "reports": self.reports, "cycles": self.cycles, "tracks": self.tracks,
                "active_conflicts": self.active_conflicts, "counters": dict(self.counters)}


class Event(Protocol):
    """Anything the core emits: it has a cycle time and a JSON form."""

    @property
    def time_s(self) -> float: ...

    def to_dict(self) -> dict[str, Any]: ...


_FAST_JSON: dict[type, Callable[[Any], str]] = {ConflictEvent: ConflictEvent.to_json,
                                                ConflictCleared: ConflictCleared.to_json,
                                                TrackEvent: TrackEvent.to_json}


def json_line(event: Any) -> str:
    """The event's ``--json`` line (without the newline): ``json.dumps(event.to_dict())`` with the
    line's separators, built directly for the events that come by the thousand."""
    fast = _FAST_JSON.get(type(event))
    return fast(event) if fast is not None else json.dumps(event.to_dict(), separators=_SEPARATORS)

