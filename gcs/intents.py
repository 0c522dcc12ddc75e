"""Other stations' published plans (intent): the book, and the path it gives a foreign vehicle.

A station plans only its own fleet.  Another station's vehicle that flies a plan its
station published (``gcs/<station>/plans/<cluster>`` over Zenoh, one
:class:`~gcs.model.IntentReport` per vehicle) is kept clear of along that plan's path,
not at constant velocity.  :class:`IntentBook` keeps the latest intent per foreign
track; :func:`intent_intruder` turns one into the resolver's piecewise-linear
:class:`~gcs.resolver.Intruder` (see docs/resolver.md, "Intruders on a published plan").

Pure: no I/O, no clock of its own (every call takes the run's time).  Bad input (an
intent for one of OUR vehicles, for a vehicle of another station than the publisher,
non-finite or absurd numbers) is counted with a message naming the problem and ignored.
A station never takes another's word about its own fleet.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Protocol, runtime_checkable

from gcs.config import Config
from gcs.counters import Counters
from gcs.model import IntentReport, vehicle_track_id
from gcs.resolver import Intruder

MAX_INTENT_STEPS = 10_000  # more steps than any plan has: absurd
MAX_HELD = 10_000  # intents held at most (a flood of made-up vehicles is refused, counted as intent_limit)
MAX_WITHDRAWN = 10_000  # withdrawals remembered (the oldest forgotten first), against late, older intents


class IntentBook:
    """The latest intent of each foreign vehicle, by track id.

    ``ingest`` keeps a report unless it is older (``time_s``) than the one held; an empty
    ``heading_deg`` removes the track's intent (the plan ended or was withdrawn).  An
    intent whose last step has ended by the time asked about expires (:meth:`live`).
    ``fleet`` are our own vehicles' track ids, ``station`` our own station name: intents
    for either are ignored.
    """

    def __init__(self, fleet: Iterable[str], station: str = "", counters: Counters | None = None,
                 max_speed_mps: float = 600.0) -> None:
        self.fleet = frozenset(fleet)
        self.station = station
        self.counters = counters if counters is not None else Counters()
        self.max_speed_mps = max_speed_mps
        self._held: dict[str, IntentReport] = {}
        self._withdrawn: dict[str, float] = {}  # track -> time_s of its latest withdrawal

    @classmethod
    def from_config(cls, config: Config, counters: Counters | None = None) -> IntentBook:
        return cls((vehicle_track_id(s) for s in config.fleet.sysids), config.zenoh.station, counters,
                   config.input.max_speed_mps)

    def ingest(self, report: IntentReport) -> bool:
        """Take one intent; False (counted) when it is ignored."""
        tid = report.track_id
        if tid in self.fleet or (self.station and report.station == self.station):
            self.counters.problem("intent_own_fleet", f"intent for {tid!r} from station {report.station!r} "
                                  "ignored: a station plans its own fleet itself")
            return False
        if not tid.startswith("sys:") or not tid.endswith(f"@{report.station}"):
            self.counters.problem("intent_bad", f"intent from station {report.station!r} for {tid!r} ignored: "
                                  "a station publishes plans only for its own vehicles (sys:N@station)")
            return False
        if not math.isfinite(report.time_s):
            self.counters.problem("intent_bad", f"intent from station {report.station!r} for {tid!r} ignored: "
                                  f"time_s {report.time_s!r} is not finite")
            return False
        held = self._held.get(tid)
        latest = held.time_s if held is not None else self._withdrawn.get(tid, -math.inf)
        if report.time_s < latest:  # out of order: an older word than the one we hold
            self.counters.count("intent_stale")
            return False
        if not report.heading_deg:
            self._held.pop(tid, None)
            self._withdrawn.pop(tid, None)
            self._withdrawn[tid] = report.time_s
            if len(self._withdrawn) > MAX_WITHDRAWN:
                del self._withdrawn[next(iter(self._withdrawn))]
            return True
        why = self._invalid(report)
        if why:
            self.counters.problem("intent_bad", f"intent from station {report.station!r} for {tid!r} ignored: {why}")
            return False
        if held is None and len(self._held) >= MAX_HELD:
            self.counters.problem("intent_limit", f"intent for {tid!r} refused: {MAX_HELD} intents held already")
            return False
        self._held[tid] = report
        return True

    def _invalid(self, r: IntentReport) -> str:
        if len(r.heading_deg) != len(r.speed_mps):
            return f"{len(r.heading_deg)} headings but {len(r.speed_mps)} speeds"
        if len(r.heading_deg) > MAX_INTENT_STEPS:
            return f"{len(r.heading_deg)} steps (more than {MAX_INTENT_STEPS})"
        if not math.isfinite(r.start_s):
            return f"start_s {r.start_s!r} is not finite"
        if not (math.isfinite(r.step_s) and r.step_s > 0):
            return f"step_s {r.step_s!r} must be a finite number > 0"
        if not all(math.isfinite(h) for h in r.heading_deg):
            return "a heading_deg is not finite"
        if not all(math.isfinite(v) and 0.0 <= v <= self.max_speed_mps for v in r.speed_mps):
            return f"a speed_mps is not within [0, input.max_speed_mps = {self.max_speed_mps:g}]"
        return ""

    def live(self, time_s: float) -> dict[str, IntentReport]:
        """The intents whose plan has not ended by ``time_s`` (the ended ones are dropped)."""
        for tid in [t for t, r in self._held.items() if r.start_s + len(r.heading_deg) * r.step_s <= time_s]:
            del self._held[tid]
        return dict(self._held)

    def __len__(self) -> int:
        return len(self._held)


@runtime_checkable
class IntentUser(Protocol):
    """A planner that keeps clear of foreign vehicles along their published plans."""

    def use_intents(self, book: IntentBook) -> None: ...


def intent_intruder(track_id: str, pos_m: tuple[float, float], vel_mps: tuple[float, float], t0_s: float,
                    intent: IntentReport, horizon_s: float) -> Intruder:
    """The intruder a foreign vehicle is, flying ``intent`` from ``pos_m`` at the problem's ``t0_s``.

    Velocities come from the intent's steps (``heading_deg`` counter-clockwise from east, the
    seed convention, and ``speed_mps``; a step at speed 0 holds position).  Before the
    intent's first step and after its last, the vehicle flies the track's own ``vel_mps``.
    Legs are relative to ``t0_s``; only those before ``horizon_s`` are kept, and a leg that
    changes nothing is not a leg.
    """
    track = (float(vel_mps[0]), float(vel_mps[1]))
    changes: list[tuple[float, tuple[float, float]]] = []
    for k, (h, v) in enumerate(zip(intent.heading_deg, intent.speed_mps, strict=True)):
        a = math.radians(h)
        changes.append((intent.start_s + k * intent.step_s - t0_s, (v * math.cos(a), v * math.sin(a))))
    changes.append((intent.start_s + len(intent.heading_deg) * intent.step_s - t0_s, track))
    now = track
    legs: list[tuple[float, tuple[float, float]]] = []
    for t, vel in changes:
        if t <= 0.0:
            now = vel  # in force at t0
        elif t < horizon_s and vel != (legs[-1][1] if legs else now):
            legs.append((t, vel))
    return Intruder(track_id, (float(pos_m[0]), float(pos_m[1])), now, tuple(legs))
