"""Publishing the station over Zenoh: events, conflicts, plans, tracks, health (``docs/zenoh.md``).

:class:`ZenohPublisher` is an :class:`~adapters.output.EventConsumer`.  ``on_cycle`` only
enqueues, it never blocks the detection cycle: every event (and the conflict and plan keys
derived from it) goes to an unbounded queue that is never dropped (its depth is counted);
state samples (one per track per cycle, and the health sample) go to a bounded queue of
``[zenoh] state_queue`` samples that drops the oldest (counted as ``zenoh_state_dropped``).
A worker thread opens the session and publishes; while no router is reachable it retries
(counted as ``zenoh_open_failed``), and the queues wait.  A publishing error is counted
(``zenoh_publish_failed``), never raised into the run.

The worker also declares a queryable on ``gcs/<station>/snapshot``.  ``on_cycle`` keeps the
state it answers from (tracks of this cycle, open conflicts, active plans, vehicles under
command) in fresh lists and swaps the reference under a lock (copy-on-write); the Zenoh
callback only takes that reference, serialises it and replies: it never touches the monitor.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import zenoh

from adapters.output import Consumer
from adapters.zenoh_session import ENCODING, SCHEMA_VERSION, ZenohError, open_session
from gcs.config import ZenohConfig
from gcs.counters import Counters
from gcs.view import CycleView

_log = logging.getLogger("gcs.zenoh")


@dataclass(frozen=True, slots=True)
class _Item:
    key: str
    payload: str | None  # None: delete the key


def _dumps(d: dict[str, Any]) -> str:
    """The same text as a ``--json`` line (``JsonLinesSink``), without the newline."""
    return json.dumps(d, separators=(", ", ": "))


class ZenohPublisher(Consumer):
    """Publishes every cycle's view under ``gcs/<station>/`` from a worker thread.

    ``retry_s`` is the wait between two attempts to open the session; ``flush_s`` how long
    ``stop`` waits for the queues to drain (what is left is counted as ``zenoh_unpublished``).
    """

    def __init__(self, cfg: ZenohConfig, counters: Counters, *, retry_s: float = 1.0,
                 flush_s: float = 3.0) -> None:
        self.cfg = cfg
        self.counters = counters
        self.prefix = f"gcs/{cfg.station}"
        self.retry_s = retry_s
        self.flush_s = flush_s
        self._alerts: deque[_Item] = deque()
        self._state: deque[_Item] = deque()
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

    # -- the cycle side: enqueue only -------------------------------------------------------
    def on_cycle(self, view: CycleView) -> None:
        p = self.prefix
        alerts: list[_Item] = []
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
        tracks = self._track_dicts(view)
        self._update_snapshot(view, tracks)
        state = [_Item(f"{p}/tracks/{d['track']}", _dumps(d)) for d in tracks]
        now = time.monotonic()
        cycle_s = None if self._last_cycle_wall is None else now - self._last_cycle_wall
        self._last_cycle_wall = now
        health = {"event": "health", "time": round(view.time_s, 3), "cycle_s": cycle_s,
                  "tracks": len(view.snapshot.ids), "conflicts": len(view.active),
                  "counters": dict(view.counters), "links": {}, "dropped": self.dropped}
        state.append(_Item(f"{p}/health", _dumps(health)))
        with self._cond:
            self._alerts.extend(alerts)
            self.max_alert_depth = max(self.max_alert_depth, len(self._alerts))
            room = self.cfg.state_queue - len(self._state)
            over = len(state) - room
            if over > 0:
                drop_old = min(over, len(self._state))
                for _ in range(drop_old):
                    self._state.popleft()
                if over > drop_old:  # more samples this cycle than the whole queue: keep the newest
                    state = state[over - drop_old:]
                self.dropped += over
                self.counters.count("zenoh_state_dropped", over)
            self._state.extend(state)
            self._cond.notify()

    def _update_snapshot(self, view: CycleView, tracks: list[dict[str, Any]]) -> None:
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
            return self._snap

    def _on_query(self, query: zenoh.Query) -> None:  # on a Zenoh thread: quick, never the monitor
        try:
            query.reply(f"{self.prefix}/snapshot", _dumps(self.snapshot()), encoding=zenoh.Encoding(ENCODING))
            self.queries += 1
        except Exception as exc:  # zenoh.ZError: counted, never raised into Zenoh
            self.counters.problem("zenoh_publish_failed", f"Zenoh: answering {self.prefix}/snapshot: {exc}")

    def _track_dicts(self, view: CycleView) -> list[dict[str, Any]]:
        snap = view.snapshot
        out = []
        for k, tid in enumerate(snap.ids):
            ve, vn = snap.vel_mps[k]
            d = {"event": "track", "time": round(view.time_s, 3), "track": tid,
                 "east_m": round(float(snap.pos_m[k, 0]), 2), "north_m": round(float(snap.pos_m[k, 1]), 2),
                 "alt_m": round(float(snap.alt_m[k]), 2), "vel_east_mps": round(float(ve), 3),
                 "vel_north_mps": round(float(vn), 3), "vs_mps": round(float(snap.vs_mps[k]), 3),
                 "age_s": round(float(snap.age_s[k]), 3)}
            out.append(d)
        return out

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
            left = len(self._alerts) + len(self._state)
            self._alerts.clear()
            self._state.clear()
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
        with self._cond:
            while not self._alerts and not self._state:
                if self._stopping or self._abandon.is_set():
                    return None
                self._cond.wait()
            return self._alerts.popleft() if self._alerts else self._state.popleft()

    def _work(self) -> None:
        session = self._open()
        if session is None:
            return
        enc = zenoh.Encoding(ENCODING)
        queryable: zenoh.Queryable[None] | None = None
        try:
            try:
                queryable = session.declare_queryable(f"{self.prefix}/snapshot", self._on_query)
            except Exception as exc:  # zenoh.ZError: counted, publishing goes on without it
                self.counters.problem("zenoh_publish_failed", f"Zenoh: declaring {self.prefix}/snapshot: {exc}")
            self.connected.set()
            while not self._abandon.is_set():
                item = self._next()
                if item is None:
                    return
                try:
                    if item.payload is None:
                        session.delete(item.key)
                    else:
                        session.put(item.key, item.payload, encoding=enc)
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
