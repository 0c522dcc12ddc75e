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

import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import Any, NamedTuple

import zenoh

from adapters.feed import CycleTracks, FeedState, LinkStatus, cycle_tracks, dumps, health_sample, station_info
from adapters.output import Consumer
from adapters.zenoh_session import ENCODING, SCHEMA_VERSION, ZenohError, open_session
from gcs.config import Config, ZenohConfig
from gcs.counters import Counters
from gcs.model import Source
from gcs.view import CycleView

_log = logging.getLogger("gcs.zenoh")


class _Item(NamedTuple):  # one sample for the worker to put (or delete)
    key: str
    payload: str | None  # None (and no job): delete the key
    job: CycleTracks | None = None  # a track sample: row ``row`` of that cycle's tracks, serialised by the worker
    row: int = 0


class _Batch:
    """One cycle's track samples in the state queue: rows ``rows[pos:]`` of ``job`` still to put.

    Made on the cycle's thread in O(1) per cycle (not per track); the worker takes one row at a
    time (alerts still go first between two rows) and names its key.  ``skip`` holds the tracks
    lost since (their key is being deleted: a sample of theirs must not put it back)."""

    __slots__ = ("job", "pos", "rows", "skip")

    def __init__(self, job: CycleTracks, rows: Sequence[int]) -> None:
        self.job, self.rows, self.pos = job, rows, 0
        self.skip: set[str] = set()

    def __len__(self) -> int:
        return len(self.rows) - self.pos


class ZenohPublisher(Consumer):
    """Publishes every cycle's view under ``gcs/<station>/`` from a worker thread.

    ``retry_s`` is the wait between two attempts to open the session; ``flush_s`` how long
    ``stop`` waits for the queues to drain (what is left is counted as ``zenoh_unpublished``).
    ``links`` returns the links' state for the health sample's ``links`` (``{}`` without it: a
    replay); a live run hands it over later with :meth:`use_links`.  ``poll_s``: how often a
    client session with no router connected looks again.
    """

    def __init__(self, cfg: ZenohConfig, counters: Counters, *, retry_s: float = 1.0,
                 flush_s: float = 3.0, links: LinkStatus | None = None, poll_s: float = 0.05,
                 site: Config | None = None) -> None:
        self.cfg = cfg
        self.site = site if site is not None else Config(zenoh=cfg)  # the station's separations and fleet, for health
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
        self._feed = FeedState()  # the snapshot's open conflicts and active plans (on_cycle only)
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
        dicts = [ev.to_dict() for ev in view.events]
        for d in dicts:
            text = dumps(d)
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
        job, sources = cycle_tracks(view)
        self._update_snapshot(view, job, dicts)
        shared = Source.SHARED
        # another station's tracks are never published back (no echo loop)
        rows: Sequence[int] = (range(len(sources)) if shared not in sources else
                               [k for k, src in enumerate(sources) if src is not shared])
        now = time.monotonic()
        cycle_s = None if self._last_cycle_wall is None else now - self._last_cycle_wall
        self._last_cycle_wall = now
        health = health_sample(view, cycle_s=cycle_s, links=self._link_status(), dropped=self.dropped,
                               station=station_info(self.site, self.cfg.station, view),
                               fleet_sysids=self.site.fleet.sysids)
        state: list[_Item | _Batch] = [_Batch(job, rows)] if rows else []
        state.append(_Item(f"{p}/health", dumps(health)))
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

    def _update_snapshot(self, view: CycleView, tracks: CycleTracks, events: list[dict[str, Any]]) -> None:
        """The snapshot as of this cycle (open conflicts and active plans as :class:`FeedState`
        keeps them), built in new containers and swapped in (copy-on-write)."""
        for d in events:
            self._feed.on_event(d)
        commanded = view.commanded
        self._feed.retire(commanded)
        snap = {"schema": SCHEMA_VERSION, "station": self.cfg.station, "time": round(view.time_s, 3),
                "tracks": tracks, "conflicts": self._feed.open_conflicts(), "plans": self._feed.active_plans(),
                "commanded": sorted(commanded)}
        with self._snap_lock:
            self._snap = snap

    def snapshot(self) -> dict[str, Any]:
        """The latest snapshot object (what the queryable answers); do not modify it."""
        with self._snap_lock:
            snap = self._snap
        tracks = snap["tracks"]
        return {**snap, "tracks": tracks.dicts()} if isinstance(tracks, CycleTracks) else snap

    def _on_query(self, query: zenoh.Query) -> None:  # on a Zenoh thread: quick, never the monitor
        try:
            query.reply(f"{self.prefix}/snapshot", dumps(self.snapshot()), encoding=zenoh.Encoding(ENCODING))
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
