"""Publishing the station over Zenoh: events, conflicts, plans, tracks, health (``docs/zenoh.md``).

:class:`ZenohPublisher` is an :class:`~adapters.output.EventConsumer`.  ``on_cycle`` only
enqueues, it never blocks the detection cycle: every event (and the conflict and plan keys
derived from it) goes to an unbounded queue that is never dropped (its depth is counted);
state samples (one per track per cycle, and the health sample) go to a bounded queue of
``[zenoh] state_queue`` samples that drops the oldest (counted as ``zenoh_state_dropped``).
A cycle's track samples go in as one batch (constant work on the cycle's thread, whatever the
number of tracks): the worker takes them a row at a time, names each key and formats it.
A worker thread opens the session and publishes; while no router is reachable it retries
(counted as ``zenoh_open_failed``), and the queues wait.  A publishing error is counted
(``zenoh_publish_failed``), never raised into the run.

The worker also declares a queryable on ``gcs/<station>/snapshot``.  ``on_cycle`` keeps the
state it answers from (tracks of this cycle, open conflicts, active plans, vehicles under
command) in fresh lists and swaps the reference under a lock (copy-on-write); the Zenoh
callback only takes that reference, serialises it and replies: it never touches the monitor.

Track samples carry WGS84 ``lat_deg``/``lon_deg`` and the velocity on the track's own
north/east axes, so that another station can turn them into position reports
(``[zenoh] share_tracks``).  Tracks that came from another station (``Source.SHARED``) are
not published again (no echo loop), but stay in the snapshot.  A lost track's key is
deleted, through the alert queue, after any sample of it.  A client session with no router
connected holds the alerts (they go out once it is back) and lets the state queue drop its
oldest: what it could not publish is counted, the cycle never waits.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
import zenoh

from adapters.output import Consumer
from adapters.zenoh_session import ENCODING, SCHEMA_VERSION, ZenohError, open_session
from gcs.config import ZenohConfig
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import Source
from gcs.tracks import TrackInfo, TrackSnapshot
from gcs.view import CycleView

_log = logging.getLogger("gcs.zenoh")


class _Item(NamedTuple):  # one sample for the worker to put (or delete)
    key: str
    payload: str | None  # None (and no job): delete the key
    job: _CycleTracks | None = None  # a track sample: row ``row`` of that cycle's tracks, serialised by the worker
    row: int = 0


class _Batch:
    """One cycle's track samples in the state queue: rows ``rows[pos:]`` of ``job`` still to put.

    Made on the cycle's thread in O(1) per cycle (not per track); the worker takes one row at a
    time (alerts still go first between two rows) and names its key.  ``skip`` holds the tracks
    lost since (their key is being deleted: a sample of theirs must not put it back)."""

    __slots__ = ("job", "pos", "rows", "skip")

    def __init__(self, job: _CycleTracks, rows: Sequence[int]) -> None:
        self.job, self.rows, self.pos = job, rows, 0
        self.skip: set[str] = set()

    def __len__(self) -> int:
        return len(self.rows) - self.pos


_frames = threading.local()  # a LocalFrame per thread and origin (a pyproj Transformer is not thread-safe)


def _frame(origin: tuple[float, float, float]) -> LocalFrame:
    frames: dict[tuple[float, float, float], LocalFrame] | None = getattr(_frames, "by_origin", None)
    if frames is None:
        frames = _frames.by_origin = {}
    frame = frames.get(origin)
    if frame is None:
        frame = frames[origin] = LocalFrame(*origin)
    return frame


_TRACK_FIELDS = ("time", "track", "source", "callsign", "lat_deg", "lon_deg", "alt_m", "alt_kind", "east_m",
                 "north_m", "vel_north_mps", "vel_east_mps", "vs_mps", "age_s")
# The text json.dumps(d, separators=(", ", ": ")) gives for a sample with finite numbers: floats by repr,
# strings escaped as json does (ensure_ascii), formatted in one step (a third of the time of json.dumps).
_TRACK_FORMAT = '{"event": "track", ' + ", ".join(f'"{f}": %s' for f in _TRACK_FIELDS) + "}"
_q = json.encoder.encode_basestring_ascii
_CHUNK = 64  # track samples formatted at a time


class _CycleTracks:
    """One cycle's track samples, built once, off the cycle's thread, by whoever needs them first
    (the worker publishing them, or a snapshot query).  Holds only what cannot change: the view's
    read-only snapshot arrays, the origin, and each track's (frozen) ``TrackInfo``."""

    __slots__ = ("_dicts", "_lock", "_rows", "_texts", "infos", "origin", "snap", "time_s")

    def __init__(self, time_s: float, snap: TrackSnapshot, origin: tuple[float, float, float] | None,
                 infos: list[TrackInfo] | None) -> None:
        self.time_s, self.snap, self.origin, self.infos = time_s, snap, origin, infos
        self._rows: list[tuple[Any, ...]] | None = None
        self._dicts: list[dict[str, Any]] | None = None
        self._texts: list[str] | None = None
        self._lock = threading.Lock()

    def dicts(self) -> list[dict[str, Any]]:
        """The samples as objects (the snapshot's ``tracks``)."""
        with self._lock:
            if self._dicts is None:
                self._dicts = [{"event": "track", **dict(zip(_TRACK_FIELDS, row, strict=True))}
                               for row in self._values()]
            return self._dicts

    def text(self, row: int) -> str:
        """Row ``row``'s sample as JSON text (what ``tracks/<id>`` carries), formatted a chunk of
        rows at a time (the worker holds the interpreter briefly, the cycle's thread gets it back soon)."""
        with self._lock:
            values = self._values()
            if self._texts is None:
                self._texts = []
            texts = self._texts
            while len(texts) <= row:
                texts.extend(_TRACK_FORMAT % (repr(r[0]), _q(r[1]), _q(r[2]), "null" if r[3] is None else _q(r[3]),
                                              *map(repr, r[4:7]), _q(r[7]), *map(repr, r[8:]))
                             if all(map(math.isfinite, (r[0], *r[4:7], *r[8:]))) else
                             _dumps({"event": "track", **dict(zip(_TRACK_FIELDS, r, strict=True))})
                             for r in values[len(texts):len(texts) + _CHUNK])
            return texts[row]

    def _values(self) -> list[tuple[Any, ...]]:
        """One row per snapshot track, in ``_TRACK_FIELDS`` order: station ENU (east/north of the
        origin), the WGS84 lat/lon of that point at ``alt_m`` (the exact inverse of the store's
        projection), the velocity on the track's own north/east axes (true north at the track), all
        extrapolated to the cycle.  Called under the lock."""
        if self._rows is not None:
            return self._rows
        snap = self.snap
        if not snap.ids or self.origin is None:
            self._rows = []
            return self._rows
        frame = _frame(self.origin)
        east, north = snap.pos_m[:, 0], snap.pos_m[:, 1]
        lat, lon = frame.geodetic_at_altitude(east, north, snap.alt_m)
        v_n, v_e = _own_velocity(frame, lat, lon, snap.vel_mps[:, 0], snap.vel_mps[:, 1], snap.vs_mps)
        t = round(self.time_s, 3)
        if self.infos is None:  # the snapshot's own frozen last reports and callsigns
            cs = snap.callsigns
            meta = [(r.source.value, cs.get(tid), r.alt_kind.value) for tid, r in zip(snap.ids, snap.last_reports,
                                                                                      strict=True)]
        else:
            meta = [(i.source.value, i.callsign, i.alt_kind.value) for i in self.infos]
        cols = zip(snap.ids, meta, np.round(lat, 8).tolist(), np.round(lon, 8).tolist(),
                   np.round(snap.alt_m, 2).tolist(), np.round(east, 2).tolist(), np.round(north, 2).tolist(),
                   np.round(v_n, 3).tolist(), np.round(v_e, 3).tolist(), np.round(snap.vs_mps, 3).tolist(),
                   np.round(snap.age_s, 3).tolist(), strict=True)
        self._rows = [(t, tid, src, callsign, la, lo, alt, kind, e, n, vn, ve, vs, age)
                      for tid, (src, callsign, kind), la, lo, alt, e, n, vn, ve, vs, age in cols]
        return self._rows


def _own_velocity(frame: LocalFrame, lat: Any, lon: Any, v_east: Any, v_north: Any, vs: Any) -> tuple[Any, Any]:
    """North/east on the track's own axes whose station-frame east/north (with the track's own
    climb rate ``vs`` as its up, as the store rotates a report) are ``v_east``/``v_north``.

    The station-frame up the store dropped is rebuilt from a first guess: one step makes the
    error second order in the tilt between the two verticals (well under 1 mm/s at 100 km)."""
    n0, e0, _ = frame.velocity_from_frame(lat, lon, v_east, v_north, vs)
    _, _, up = frame.velocity_to_frame(lat, lon, n0, e0, vs)
    n1, e1, _ = frame.velocity_from_frame(lat, lon, v_east, v_north, up)
    return n1, e1


LinkStatus = Callable[[], dict[str, Any]]  # the links' state for the health sample, called once a cycle


def _dumps(d: dict[str, Any]) -> str:
    """The same text as a ``--json`` line (``JsonLinesSink``), without the newline."""
    return json.dumps(d, separators=(", ", ": "))


class ZenohPublisher(Consumer):
    """Publishes every cycle's view under ``gcs/<station>/`` from a worker thread.

    ``retry_s`` is the wait between two attempts to open the session; ``flush_s`` how long
    ``stop`` waits for the queues to drain (what is left is counted as ``zenoh_unpublished``).
    ``links`` returns the links' state for the health sample's ``links`` (``{}`` without it: a
    replay); a live run hands it over later with :meth:`use_links`.  ``poll_s``: how often a
    client session with no router connected looks again.
    """

    def __init__(self, cfg: ZenohConfig, counters: Counters, *, retry_s: float = 1.0,
                 flush_s: float = 3.0, links: LinkStatus | None = None, poll_s: float = 0.05) -> None:
        self.cfg = cfg
        self._links = links
        self.poll_s = poll_s
        self.counters = counters
        self.prefix = f"gcs/{cfg.station}"
        self.retry_s = retry_s
        self.flush_s = flush_s
        self._alerts: deque[_Item] = deque()
        self._state: deque[_Item | _Batch] = deque()  # health samples and whole cycles of track samples
        self._state_len = 0  # samples waiting in _state
        self._cond = threading.Condition()
        self._stopping = False
        self._abandon = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_cycle_wall: float | None = None
        self.dropped = 0
        self.published = 0
        self.unpublished = 0
        self.max_alert_depth = 0
        self.connected = threading.Event()  # set once a session is open and the queryable declared
        # The snapshot's state (on_cycle only): open conflicts by pair, latest plan by cluster.
        self._open_conflicts: dict[tuple[str, str], dict[str, Any]] = {}
        self._plans: dict[str, dict[str, Any]] = {}
        self._snap_lock = threading.Lock()
        self._snap: dict[str, Any] = {"schema": SCHEMA_VERSION, "station": cfg.station, "time": None,
                                      "tracks": [], "conflicts": [], "plans": [], "commanded": []}
        self.queries = 0
        self._tracks_prefix = f"{self.prefix}/tracks/"
        self._put_keys: set[str] = set()  # track keys put and not deleted since (the worker's)
        self.outages = 0  # times the client session found no router connected
        self.held_max = 0  # alerts waiting at most while no router was connected

    @property
    def pending(self) -> int:
        """Samples waiting in the two queues."""
        with self._cond:
            return len(self._alerts) + self._state_len

    def use_links(self, status: LinkStatus) -> None:
        """The links' state for the health sample from now on (``run_live`` calls it with its links)."""
        self._links = status

    # -- the cycle side: enqueue only -------------------------------------------------------
    def on_cycle(self, view: CycleView) -> None:
        p = self.prefix
        alerts: list[_Item] = []
        lost: set[str] = set()
        for ev in view.events:
            d = ev.to_dict()
            text = _dumps(d)
            alerts.append(_Item(f"{p}/events", text))
            kind = d.get("event")
            if kind == "conflict":
                alerts.append(_Item(f"{p}/conflicts/{d['a']}~{d['b']}", text))
            elif kind == "conflict_cleared":
                alerts.append(_Item(f"{p}/conflicts/{d['a']}~{d['b']}", None))
            elif kind == "plan":
                alerts.append(_Item(f"{p}/plans/{'+'.join(d['cluster'])}", text))
            elif kind == "track_lost":  # the worker deletes the key if it ever put it
                lost.add(d["track"])
                alerts.append(_Item(f"{p}/tracks/{d['track']}", None))
        snap = view.snapshot
        infos: list[TrackInfo] | None = None
        if len(snap.last_reports) == len(snap.ids):  # a store's snapshot: its frozen reports, read by the worker
            sources: Sequence[Source] = snap.sources
        else:  # one built by hand: the view's (frozen) TrackInfos
            infos = list(map(view.tracks.__getitem__, snap.ids))
            sources = [info.source for info in infos]
        origin = None if view.origin is None else (view.origin.lat_deg, view.origin.lon_deg, view.origin.alt_m)
        job = _CycleTracks(view.time_s, snap, origin, infos)
        self._update_snapshot(view, job)
        shared = Source.SHARED
        # another station's tracks are never published back (no echo loop)
        rows: Sequence[int] = (range(len(sources)) if shared not in sources else
                               [k for k, src in enumerate(sources) if src is not shared])
        now = time.monotonic()
        cycle_s = None if self._last_cycle_wall is None else now - self._last_cycle_wall
        self._last_cycle_wall = now
        health = {"event": "health", "time": round(view.time_s, 3), "cycle_s": cycle_s,
                  "tracks": len(view.snapshot.ids), "conflicts": len(view.active),
                  "counters": dict(view.counters), "links": self._link_status(), "dropped": self.dropped}
        state: list[_Item | _Batch] = [_Batch(job, rows)] if rows else []
        state.append(_Item(f"{p}/health", _dumps(health)))
        n_new = len(rows) + 1
        with self._cond:
            if lost:  # a sample of a lost track still waiting would put the key back after its delete
                for queued in self._state:
                    if isinstance(queued, _Batch):
                        queued.skip |= lost
            self._alerts.extend(alerts)
            self.max_alert_depth = max(self.max_alert_depth, len(self._alerts))
            # At least this cycle's samples fit: the newest cycle is never cut short by a small state_queue.
            over = n_new - (max(self.cfg.state_queue, n_new) - self._state_len)
            if over > 0:
                self._drop_oldest(over)
                self.dropped += over
                self.counters.count("zenoh_state_dropped", over)
            self._state.extend(state)
            self._state_len += n_new
            self._cond.notify()

    def _drop_oldest(self, n: int) -> None:
        """Drop the ``n`` oldest waiting state samples (under the lock; they are all there)."""
        while n > 0:
            head = self._state[0]
            if isinstance(head, _Batch) and len(head) > n:
                head.pos += n
                self._state_len -= n
                return
            self._state.popleft()
            k = len(head) if isinstance(head, _Batch) else 1
            self._state_len -= k
            n -= k

    def _link_status(self) -> dict[str, Any]:
        if self._links is None:
            return {}
        try:
            return self._links()
        except Exception as exc:  # the links are read from their own threads: never let that stop the cycle
            self.counters.problem("zenoh_links_status_failed", f"Zenoh: reading the links' state: {exc}")
            return {}

    def _update_snapshot(self, view: CycleView, tracks: _CycleTracks) -> None:
        """The snapshot as of this cycle, built in new containers and swapped in (copy-on-write).

        Open conflicts: the latest ``conflict`` event of each pair not yet cleared.  Active
        plans: the latest ``plan`` event of each cluster, dropped when a newer plan shares a
        member with it (superseded) or when none of its members is in an open conflict or
        under command any more (finished).
        """
        for ev in view.events:
            d = ev.to_dict()
            kind = d.get("event")
            if kind == "conflict":
                self._open_conflicts[(d["a"], d["b"])] = d
            elif kind == "conflict_cleared":
                self._open_conflicts.pop((d["a"], d["b"]), None)
            elif kind == "plan":
                members = set(d["cluster"])
                for cluster in [c for c, old in self._plans.items() if members & set(old["cluster"])]:
                    del self._plans[cluster]
                self._plans["+".join(d["cluster"])] = d
        commanded = view.commanded
        in_conflict = {t for pair in self._open_conflicts for t in pair}
        for cluster in [c for c, old in self._plans.items()
                        if not set(old["cluster"]) & (in_conflict | commanded)]:
            del self._plans[cluster]
        snap = {"schema": SCHEMA_VERSION, "station": self.cfg.station, "time": round(view.time_s, 3),
                "tracks": tracks, "conflicts": [self._open_conflicts[k] for k in sorted(self._open_conflicts)],
                "plans": [self._plans[k] for k in sorted(self._plans)], "commanded": sorted(commanded)}
        with self._snap_lock:
            self._snap = snap

    def snapshot(self) -> dict[str, Any]:
        """The latest snapshot object (what the queryable answers); do not modify it."""
        with self._snap_lock:
            snap = self._snap
        tracks = snap["tracks"]
        return {**snap, "tracks": tracks.dicts()} if isinstance(tracks, _CycleTracks) else snap

    def _on_query(self, query: zenoh.Query) -> None:  # on a Zenoh thread: quick, never the monitor
        try:
            query.reply(f"{self.prefix}/snapshot", _dumps(self.snapshot()), encoding=zenoh.Encoding(ENCODING))
            self.queries += 1
        except Exception as exc:  # zenoh.ZError: counted, never raised into Zenoh
            self.counters.problem("zenoh_publish_failed", f"Zenoh: answering {self.prefix}/snapshot: {exc}")

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._work, name="zenoh-publisher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Let the worker drain the queues for at most ``flush_s``, then close the session."""
        if self._thread is None:
            return
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(self.flush_s)
        self._abandon.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(5.0)
        self._thread = None
        with self._cond:
            left = len(self._alerts) + self._state_len
            self._alerts.clear()
            self._state.clear()
            self._state_len = 0
        if left:
            self.unpublished += left
            self.counters.count("zenoh_unpublished", left)
            _log.warning("Zenoh: %d samples for %s not published at stop (no router reachable at %s) "
                         "[zenoh_unpublished]", left, self.prefix, ", ".join(self.cfg.connect) or "no endpoint")

    # -- the worker -----------------------------------------------------------------------
    def _open(self) -> zenoh.Session | None:
        while not self._abandon.is_set():
            try:
                session = open_session(self.cfg)
            except ZenohError as exc:
                self.counters.problem("zenoh_open_failed", f"{exc} (retrying every {self.retry_s:g} s)")
                with self._cond:
                    if self._stopping:  # stopping with no router: nothing more to wait for
                        return None
                self._abandon.wait(self.retry_s)
                continue
            return session
        return None

    def _next(self) -> _Item | None:
        """The next sample to publish: an alert first, else the oldest state sample (one row of a
        cycle's tracks, named by its key here), None when stopping with nothing left."""
        with self._cond:
            while True:
                while not self._alerts and not self._state:
                    if self._stopping or self._abandon.is_set():
                        return None
                    self._cond.wait()
                if self._alerts:
                    return self._alerts.popleft()
                head = self._state[0]
                self._state_len -= 1
                if not isinstance(head, _Batch):
                    self._state.popleft()
                    return head
                row = head.rows[head.pos]
                head.pos += 1
                if not len(head):
                    self._state.popleft()
                tid = head.job.snap.ids[row]
                if tid in head.skip:
                    continue
                return _Item(self._tracks_prefix + tid, None, head.job, row)

    def _routed(self, session: zenoh.Session) -> bool:
        """Whether a put now can reach anybody: a client session needs a router connected (a peer
        session publishes regardless)."""
        if self.cfg.mode != "client":
            return True
        try:
            return bool(list(session.info.routers_zid()))
        except Exception:  # zenoh.ZError: a closing session
            return False

    def _await_router(self, session: zenoh.Session) -> None:
        """No router connected: hold the alerts (they are never dropped) while the state queue drops
        its oldest (counted), until one is back or the publisher is abandoned at stop."""
        self.outages += 1
        with self._cond:
            waiting = len(self._alerts)
        self.counters.problem("zenoh_no_router", f"Zenoh: no router connected at {', '.join(self.cfg.connect)}: "
                              f"holding the alerts ({waiting} waiting) until one is back, state samples drop-oldest")
        while not self._abandon.is_set() and not self._routed(session):
            with self._cond:
                self.held_max = max(self.held_max, len(self._alerts))
            self._abandon.wait(self.poll_s)
        if not self._abandon.is_set():
            with self._cond:
                waiting = len(self._alerts)
            _log.info("Zenoh: a router is connected again; publishing the %d alerts held", waiting)

    def _work(self) -> None:
        session = self._open()
        if session is None:
            return
        enc = zenoh.Encoding(ENCODING)
        # Zenoh's default for a put is to drop it, silently, when its transmit queue is full: block
        # instead.  Only the worker waits; the state queue in front of it drops its oldest (counted).
        block = zenoh.CongestionControl.BLOCK
        queryable: zenoh.Queryable[None] | None = None
        try:
            try:
                queryable = session.declare_queryable(f"{self.prefix}/snapshot", self._on_query)
            except Exception as exc:  # zenoh.ZError: counted, publishing goes on without it
                self.counters.problem("zenoh_publish_failed", f"Zenoh: declaring {self.prefix}/snapshot: {exc}")
            self.connected.set()
            while not self._abandon.is_set():
                if not self._routed(session):
                    self._await_router(session)
                    continue
                item = self._next()
                if item is None:
                    return
                try:
                    payload = item.payload if item.job is None else item.job.text(item.row)
                    if payload is None:
                        if item.key.startswith(self._tracks_prefix):  # a lost track: its key, if it was ever put
                            if item.key not in self._put_keys:
                                continue
                            self._put_keys.discard(item.key)
                        session.delete(item.key, congestion_control=block)
                    else:
                        session.put(item.key, payload, encoding=enc, congestion_control=block)
                        if item.job is not None:
                            self._put_keys.add(item.key)
                    self.published += 1
                except Exception as exc:  # zenoh.ZError: counted, the run goes on
                    self.counters.problem("zenoh_publish_failed", f"Zenoh: publishing {item.key}: {exc}")
        finally:
            try:
                if queryable is not None:
                    queryable.undeclare()
            finally:
                session.close()


__all__ = ["SCHEMA_VERSION", "ZenohPublisher"]
