"""The conflict lifecycle: new, updated, confirmed, cleared.

A pair detected in a cycle is *new* the first time; it is *confirmed* once detected in
``confirm_cycles`` consecutive cycles (the moment resolution starts, next issue); it is
re-reported when its prediction changes materially (entry time or CPA distance); and it
is *cleared* at the first cycle it is no longer detected, or when one of its tracks is
dropped.  Pure and deterministic: it sees only what each cycle hands it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from gcs.events import ConflictCleared, ConflictEvent

PairKey = tuple[str, str]


@dataclass(frozen=True, slots=True)
class Prediction:
    """One pair's predicted conflict at one cycle (times relative to the cycle)."""

    t_in_s: float
    t_out_s: float
    t_cpa_s: float
    d_cpa_m: float


@dataclass(slots=True)
class ActiveConflict:
    """A pair currently in predicted conflict, as the lifecycle tracks it."""

    a: str
    b: str
    first_seen_s: float
    cycles: int  # consecutive cycles detected
    confirmed: bool
    last: Prediction  # latest prediction
    last_time_s: float  # cycle of the latest prediction
    reported_entry_s: float  # absolute entry time last reported
    reported_d_cpa_m: float

    @property
    def key(self) -> PairKey:
        return (self.a, self.b)


@dataclass(frozen=True, slots=True)
class LifecycleUpdate:
    """What one cycle changed."""

    events: tuple[ConflictEvent | ConflictCleared, ...]
    newly_confirmed: tuple[ActiveConflict, ...]


class ConflictLifecycle:
    def __init__(self, confirm_cycles: int, update_time_change_s: float, update_distance_change_m: float) -> None:
        if confirm_cycles < 1:
            raise ValueError("confirm_cycles must be >= 1")
        self._confirm = confirm_cycles
        self._dt = update_time_change_s
        self._dd = update_distance_change_m
        self._active: dict[PairKey, ActiveConflict] = {}

    @property
    def active(self) -> Mapping[PairKey, ActiveConflict]:
        return self._active

    def _event(self, time_s: float, c: ActiveConflict) -> ConflictEvent:
        p = c.last
        c.reported_entry_s = time_s + p.t_in_s
        c.reported_d_cpa_m = p.d_cpa_m
        return ConflictEvent(time_s, c.a, c.b, p.t_in_s, p.t_out_s, p.t_cpa_s, p.d_cpa_m, c.confirmed)

    def _changed(self, time_s: float, c: ActiveConflict, p: Prediction) -> bool:
        entry_s = time_s + p.t_in_s
        inside_both = p.t_in_s == 0.0 and c.reported_entry_s <= time_s
        moved = not inside_both and abs(entry_s - c.reported_entry_s) > self._dt
        # Past the CPA (t_cpa = 0, diverging) d_cpa is just the current distance, which grows every
        # cycle: that is not news.  A CPA still ahead that moves is.
        return moved or (p.t_cpa_s > 0.0 and abs(p.d_cpa_m - c.reported_d_cpa_m) > self._dd)

    def update(self, time_s: float, detected: Mapping[PairKey, Prediction],
               lost_tracks: Iterable[str] = ()) -> LifecycleUpdate:
        """Advance one cycle with the pairs detected in it (keys sorted ``a < b``)."""
        events: list[ConflictEvent | ConflictCleared] = []
        confirmed: list[ActiveConflict] = []
        lost = set(lost_tracks)
        for key in sorted(self._active):
            if key not in detected:
                del self._active[key]
                reason = "track_lost" if (key[0] in lost or key[1] in lost) else "resolved"
                events.append(ConflictCleared(time_s, key[0], key[1], reason))
        for key in sorted(detected):
            p = detected[key]
            c = self._active.get(key)
            if c is None:
                c = ActiveConflict(key[0], key[1], time_s, 1, self._confirm <= 1, p, time_s, 0.0, 0.0)
                self._active[key] = c
                events.append(self._event(time_s, c))
                if c.confirmed:
                    confirmed.append(c)
                continue
            c.cycles += 1
            c.last, c.last_time_s = p, time_s
            if not c.confirmed and c.cycles >= self._confirm:
                c.confirmed = True
                confirmed.append(c)
                events.append(self._event(time_s, c))
            elif self._changed(time_s, c, p):
                events.append(self._event(time_s, c))
        return LifecycleUpdate(tuple(events), tuple(confirmed))
