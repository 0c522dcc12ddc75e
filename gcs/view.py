"""What a consumer sees of a cycle: a read-only :class:`CycleView`, never the monitor.

Consumers (JSON lines, the human table, later the uplink, Zenoh, a web view) get one
view per cycle, built in one place, :meth:`gcs.monitor.Monitor.view`.  Nothing in a view
changes after it is built, except that :attr:`CycleView.tracks` reads each track's
metadata from the store on first access (see :class:`TrackInfos`): read it while
handling the view.  The run's last view carries a single
:class:`~gcs.events.SummaryEvent` (see :attr:`CycleView.summary`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np

from gcs.events import Event, SummaryEvent
from gcs.geodesy import LocalFrame
from gcs.lifecycle import ActiveConflict, ConflictTable
from gcs.orders import OrderKind, Orders
from gcs.tracks import TrackInfo, TrackSnapshot
from gcs.vehicles import Vehicle

NO_COUNTERS: Mapping[str, int] = MappingProxyType({})


class TrackInfos(Mapping[str, TrackInfo]):
    """Read-only ``track_id -> TrackInfo`` for the tracks of one snapshot, built lazily.

    The keys are fixed when the view is built (the snapshot's ids, in its row order); a
    value is fetched from the store the first time it is read, then kept, so a view costs
    nothing per track unless a consumer asks (the human table reads 25 callsigns, the JSON
    sink none).  Read it while handling the view: a track dropped from the store by a
    later cycle can no longer be looked up.
    """

    __slots__ = ("_got", "_lookup", "_snapshot")

    def __init__(self, snapshot: TrackSnapshot, lookup: Callable[[str], TrackInfo]) -> None:
        self._snapshot = snapshot
        self._lookup = lookup
        self._got: dict[str, TrackInfo] = {}

    def __getitem__(self, track_id: str) -> TrackInfo:
        info = self._got.get(track_id)
        if info is None:
            self._snapshot.index(track_id)  # KeyError for a track not in the snapshot
            info = self._got[track_id] = self._lookup(track_id)
        return info

    def __contains__(self, track_id: object) -> bool:
        if not isinstance(track_id, str):
            return False
        try:
            self._snapshot.index(track_id)
        except KeyError:
            return False
        return True

    def __iter__(self) -> Iterator[str]:
        return iter(self._snapshot.ids)

    def __len__(self) -> int:
        return len(self._snapshot.ids)


def _frozen_empty(*shape: int) -> np.ndarray:
    a = np.zeros(shape, dtype=np.float64)
    a.flags.writeable = False
    return a


def empty_snapshot(time_s: float) -> TrackSnapshot:
    """A snapshot with no tracks, for a view before the first cycle."""
    return TrackSnapshot(time_s=time_s, ids=(), pos_m=_frozen_empty(0, 2), alt_m=_frozen_empty(0),
                         vel_mps=_frozen_empty(0, 2), vs_mps=_frozen_empty(0), age_s=_frozen_empty(0), dropped=())


@dataclass(frozen=True, eq=False)
class CycleView:
    """One cycle, read-only, as every consumer receives it.

    ``time_s`` the cycle time (UNIX s, the log clock in replay); ``events`` what the cycle
    emitted, in order; ``snapshot`` the tracks extrapolated to ``time_s`` (read-only arrays,
    station ENU); ``conflicts`` the pairs in predicted conflict as columns (the cycle's own
    table: later cycles make new ones), and ``active`` the same as objects, sorted by pair
    (built when first asked for: a consumer of a busy airspace counts and ranks the columns);
    ``tracks`` the metadata (callsign, source, ...) of the snapshot's tracks; ``origin``
    the station frame (None until it is known); ``counters`` the input problem counts so
    far; ``cycles`` and ``reports`` the monitor's totals after this cycle.
    """

    time_s: float
    events: tuple[Event, ...]
    snapshot: TrackSnapshot
    conflicts: ConflictTable
    tracks: Mapping[str, TrackInfo]
    origin: LocalFrame | None
    counters: Mapping[str, int]
    cycles: int
    reports: int
    orders: Orders | None = None  # the closed loop's orders for the uplink (None: gcs is not commanding)
    goals_m: Mapping[str, tuple[float, float]] = field(default_factory=dict)  # fleet goals, station east/north
    vehicles: Mapping[str, Vehicle] = field(default_factory=dict)  # the registry, as of this cycle

    @cached_property
    def active(self) -> tuple[ActiveConflict, ...]:
        return self.conflicts.as_tuple()

    @property
    def commanded(self) -> frozenset[str]:
        """Track ids of the fleet vehicles under command (ordered to fly or being handed back)."""
        if self.orders is None:
            return frozenset()
        return frozenset(f"sys:{s}" for s, o in self.orders.vehicles.items() if o.kind != OrderKind.LET_GO)

    @property
    def summary(self) -> SummaryEvent | None:
        """The run's summary if this is the run's last view, else None."""
        for ev in self.events:
            if isinstance(ev, SummaryEvent):
                return ev
        return None
