"""One detection cycle: tracks, then detection, then the conflict lifecycle.

:class:`Monitor` is the pure heart of the daemon.  Adapters feed it typed reports
(:meth:`Monitor.ingest`) and a scheduler calls :meth:`Monitor.cycle` every ``cycle_s``
on the injected clock.  A confirmed conflict is handed to the resolution seam
(:class:`ConfirmedConflictHandler`), which the resolver plugs into.  Consumers never see
the monitor: :meth:`Monitor.view` turns a cycle into a read-only
:class:`~gcs.view.CycleView`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Protocol

import numpy as np

from gcs import detect_kernel
from gcs.config import Config
from gcs.counters import Counters
from gcs.detection import Conflicts, DetectionParams, detect
from gcs.events import Event, TrackEvent
from gcs.intents import IntentBook, IntentUser
from gcs.lifecycle import ActiveConflict, ConflictLifecycle, ConflictTable, LifecycleUpdate
from gcs.model import (
    AckReport,
    HeartbeatReport,
    IntentReport,
    PositionBatch,
    PositionReport,
    Report,
    TargetReport,
    vehicle_track_id,
)
from gcs.orders import Orders
from gcs.sectors import Sector, SectorSplit
from gcs.tracks import TrackSnapshot, TrackStore
from gcs.vehicles import VehicleRegistry
from gcs.view import CycleView, TrackInfos, empty_snapshot


def _select(found: Conflicts, keep: np.ndarray) -> Conflicts:
    """The pairs of ``found`` where ``keep`` (a boolean per pair) holds."""
    return dataclasses.replace(found, i=found.i[keep], j=found.j[keep], t_in_s=found.t_in_s[keep],
                               t_out_s=found.t_out_s[keep], t_cpa_s=found.t_cpa_s[keep], d_cpa_m=found.d_cpa_m[keep])


class ConfirmedConflictHandler(Protocol):
    """The resolution seam: called in the cycle where conflicts become confirmed.

    ``newly_confirmed`` are the pairs confirmed in this cycle; ``active`` is every pair
    currently in predicted conflict (so a handler can build conflict clusters);
    ``goals_m`` the east/north of the position targets known for the tracks involved.
    Returns the events it wants published (a plan).
    """

    def on_confirmed(self, time_s: float, newly_confirmed: Sequence[ActiveConflict],
                     active: Sequence[ActiveConflict], snapshot: TrackSnapshot,
                     goals_m: Mapping[str, tuple[float, float]] | None = None) -> Sequence[Event]: ...


class CycleController(Protocol):
    """The closed loop's seam: called every cycle; returns its events and the uplink's orders."""

    def on_cycle(self, time_s: float, newly_confirmed: Sequence[ActiveConflict], active: Sequence[ActiveConflict],
                 snapshot: TrackSnapshot, goals_m: Mapping[str, tuple[float, float]],
                 acks: Sequence[AckReport] = ()) -> tuple[list[Event], Orders]: ...


class _IdColumns:
    """What a cycle needs per snapshot row, kept from one cycle to the next: each track's lifecycle
    serial, its name (an object array, for the conflict table) and whether it is another station's.

    Between two cycles the snapshot's rows mostly stay as they were, new tracks coming at the end
    (rows are in first-seen order); while the last cycle's ids are a prefix of this one's, only
    the new rows are looked at."""

    def __init__(self) -> None:
        self.ids: tuple[str, ...] = ()
        self.serial = np.zeros(0, dtype=np.int64)
        self.names = np.empty(0, dtype=object)
        self.foreign = np.zeros(0, dtype=bool)
        self.any_foreign = False

    def update(self, ids: tuple[str, ...], lifecycle: ConflictLifecycle) -> int:
        """Bring the columns to ``ids`` (dropped tracks already forgotten); how many leading rows were kept."""
        m = len(self.ids)
        if not (len(ids) >= m and ids[:m] == self.ids):
            m = 0
        tail = ids[m:]
        names = np.empty(len(tail), dtype=object)
        names[:] = tail
        foreign = np.fromiter(("@" in t for t in tail), dtype=bool, count=len(tail))
        self.serial = np.concatenate((self.serial[:m], lifecycle.serials(tail)))
        self.names = np.concatenate((self.names[:m], names))
        self.foreign = np.concatenate((self.foreign[:m], foreign))
        self.any_foreign = bool(self.foreign.any())
        self.ids = ids
        return m


@dataclass(frozen=True)
class CycleResult:
    time_s: float
    events: tuple[Event, ...]
    snapshot: TrackSnapshot
    conflicts: Conflicts
    active: ConflictTable
    orders: Orders | None = None
    goals_m: Mapping[str, tuple[float, float]] | None = None


class Monitor:
    def __init__(self, config: Config, counters: Counters,
                 handler: ConfirmedConflictHandler | None = None) -> None:
        det = config.detection
        self.config = config
        self.counters = counters
        self.params = DetectionParams.from_config(det)
        detect_kernel.ready()  # detection's pair search is compiled: built or loaded now, before the first cycle
        self.store = TrackStore(config.station, det.track_timeout_s, counters, config.input,
                                max_tracks=config.input.max_tracks)
        self.lifecycle = ConflictLifecycle(det.confirm_cycles, det.update_time_change_s,
                                           det.update_distance_change_m)
        self.handler = handler
        self.vehicles = VehicleRegistry()
        self.controller: CycleController | None = None  # the closed loop, when gcs commands its fleet
        self._acks: list[AckReport] = []
        self._fleet = frozenset(vehicle_track_id(s) for s in config.fleet.sysids)
        self._known: set[str] = set()  # tracks announced (track_new) and not yet lost
        self._id_columns = _IdColumns()
        # other stations' published plans: the planner keeps clear of their vehicles along them
        self.intents = IntentBook.from_config(config, counters)
        if isinstance(handler, IntentUser):
            handler.use_intents(self.intents)
        self.split: SectorSplit | None = None  # [zenoh] sector_deg: built once the station frame is known
        self.cycles = 0

    @property
    def reports(self) -> int:
        """Position reports taken into tracks (those held for the auto origin once ingested)."""
        return self.store.accepted

    def ingest(self, report: Report) -> None:
        if isinstance(report, PositionReport):
            self.store.ingest(report)
        elif isinstance(report, HeartbeatReport):
            self.store.ingest_heartbeat(report)
            self.vehicles.ingest(report)
        elif isinstance(report, TargetReport):
            self.store.ingest_target(report)
            self.vehicles.ingest(report)
        elif isinstance(report, AckReport):
            self._acks.append(report)
        elif isinstance(report, IntentReport):
            self.intents.ingest(report)
        else:
            self.vehicles.ingest(report)

    def ingest_batch(self, batch: PositionBatch) -> None:
        """Position reports as columns (replay's array decode): the same as :meth:`ingest` of each."""
        self.store.ingest_batch(batch)

    def fleet_goals_m(self) -> dict[str, tuple[float, float]]:
        """East/north of the goals the registry holds for the fleet (frozen while under command)."""
        frame = self.store.frame
        out: dict[str, tuple[float, float]] = {}
        if frame is None:
            return out
        for t in self._fleet:
            v = self.vehicles.get(t)
            if v is None or v.goal is None:
                continue
            g = v.goal
            h = self.config.station.alt_m if g.alt_m is None else g.alt_m
            e, n, _ = frame.to_enu(np.array([g.lat_deg]), np.array([g.lon_deg]), np.array([h]))
            out[t] = (float(e[0]), float(n[0]))
        return out

    def cycle(self, now_s: float) -> CycleResult:
        snap = self.store.snapshot(now_s)
        events: list[Event] = []
        # track_lost only for a track announced by track_new: one that was created and timed out between two
        # cycles was never seen, and is not lost either.
        for tid in snap.dropped:
            if tid in self._known:
                self._known.discard(tid)
                events.append(TrackEvent("track_lost", now_s, tid))
        if len(snap.dropped) > len(self._known):  # a flood went: a set never shrinks on deletion, rebuild it
            self._known = set(self._known)
        lc = self.lifecycle
        lc.forget(snap.dropped)
        cols = self._id_columns
        kept = cols.update(snap.ids, lc)
        for tid in snap.ids[kept:]:  # the rows kept from the last cycle's snapshot are all known
            if tid not in self._known:
                self._known.add(tid)
                events.append(TrackEvent("track_new", now_s, tid))
        split = self._split()
        if split is None:
            found = detect(snap.pos_m, snap.vel_mps, snap.alt_m, snap.vs_mps, self.params)
        else:  # a sector: detect among the tracks it takes, rows mapped back to the snapshot's
            rows = split.take(snap)
            found = detect(snap.pos_m[rows], snap.vel_mps[rows], snap.alt_m[rows], snap.vs_mps[rows], self.params)
            found = dataclasses.replace(found, i=rows[found.i], j=rows[found.j])
        # Two other stations' vehicles (sys:N@B): theirs to report, not ours.
        foreign = cols.foreign
        if cols.any_foreign:
            found = _select(found, ~(foreign[found.i] & foreign[found.j]))
        if split is not None:  # only the pairs this daemon reports go on (gcs/sectors.py)
            found = _select(found, split.reported(snap, found.i, found.j))
        serial, names = cols.serial, cols.names
        upd = lc.update_columns(now_s, serial[found.i], serial[found.j], names[found.i], names[found.j],
                                found.t_in_s, found.t_out_s, found.t_cpa_s, found.d_cpa_m, snap.dropped)
        active = lc.table
        if split is not None:
            split.cleared(upd.events)
        events.extend(upd.events)
        orders: Orders | None = None
        goals_m: Mapping[str, tuple[float, float]] | None = None
        if self.controller is not None:
            near, newly = self._near_fleet(upd)
            goals_m = self.fleet_goals_m()
            acks, self._acks = self._acks, []
            loop_events, orders = self.controller.on_cycle(now_s, newly, near, snap, goals_m, acks)
            events.extend(loop_events)
        elif len(upd.newly_rows) and self.handler is not None:
            near, newly = self._near_fleet(upd)
            goals = self.store.goals_m({x for c in near for x in (c.a, c.b)})
            events.extend(self.handler.on_confirmed(now_s, newly, near, snap, goals))
        self.cycles += 1
        return CycleResult(now_s, tuple(events), snap, found, active, orders, goals_m)

    def _near_fleet(self, upd: LifecycleUpdate) -> tuple[ConflictTable, tuple[ActiveConflict, ...]]:
        """What resolution looks at: the conflicts of the confirmed clusters that hold a fleet vehicle
        (:meth:`ConflictTable.around`), and those confirmed this cycle among them.  A cluster with
        no fleet vehicle is not resolution's business, and at airspace scale the rest of the table
        is hundreds of thousands of pairs."""
        rows = upd.table.around_rows(self.lifecycle.known_serials(self._fleet))
        return upd.table.take(rows), upd.confirmed_in(rows)

    def _split(self) -> SectorSplit | None:
        """The sector split of ``[zenoh] sector_deg`` (None: the whole airspace), once the frame is known."""
        if self.split is None and self.config.zenoh.sector_deg and self.store.frame is not None:
            z = self.config.zenoh
            self.split = SectorSplit(Sector.from_config(z.sector_deg, self.store.frame), self.params,
                                     self.config.detection.cycle_s, z.sector_margin_m)
        return self.split

    def view(self, result: CycleResult | None, events: Sequence[Event] | None = None,
             time_s: float | None = None) -> CycleView:
        """The read-only view of ``result`` for consumers: the one place a view is built.

        ``result`` None: before the first cycle (an empty snapshot, no conflicts).  ``events``
        and ``time_s`` replace the cycle's own (the run's last view: the summary alone, at
        the time of the last packet).
        """
        active = ConflictTable.empty()
        own: tuple[Event, ...] = ()
        if result is None:
            snap = empty_snapshot(math.nan if time_s is None else time_s)
        else:  # each cycle's table is its own (read-only columns): the view holds it as it is
            snap, active, own = result.snapshot, result.active, result.events
        return CycleView(time_s=snap.time_s if time_s is None else time_s,
                         events=own if events is None else tuple(events),
                         snapshot=snap, conflicts=active, tracks=TrackInfos(snap, self.store.info),
                         origin=self.store.frame, counters=MappingProxyType(self.counters.as_dict()),
                         cycles=self.cycles, reports=self.reports,
                         orders=None if result is None else result.orders,
                         goals_m=MappingProxyType(dict(result.goals_m or {})) if result is not None
                         else MappingProxyType({}),
                         vehicles=MappingProxyType(self.vehicles.view()))
