"""Feeding the view: a daemon's own cycles (:class:`ViewFeed`), or a station's Zenoh keys
(:class:`ZenohViewFeed`, ``gcs view``), into a :class:`~adapters.web.model.ViewModel` whose
frames go to a :class:`~adapters.web.server.ViewServer`.

Both turn what they get into the station's JSON objects (:mod:`adapters.feed`) on a thread of
their own and hand them to the same model: the detection cycle only appends a reference.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from adapters.feed import LinkStatus, cycle_tracks, health_sample, station_info
from adapters.output import Consumer
from adapters.web.model import ViewModel
from adapters.web.server import ViewServer
from gcs.config import Config
from gcs.counters import Counters
from gcs.events import Event
from gcs.view import CycleView

_log = logging.getLogger("gcs.view")

PENDING_CYCLES = 8  # cycles waiting for the view's thread at most; older ones keep only their events


class ViewFeed(Consumer):
    """A pipeline consumer that feeds the view from each cycle (``on_cycle`` appends, O(1)).

    Live, if the view's thread falls behind by more than ``pending`` cycles, the oldest
    waiting cycle's state is dropped (counted as ``view_cycles_dropped``) but its events are
    kept and applied: the conflict table, plans and alarms never miss an event.  In a replay
    (``block``) the view is an output of the replay like ``--json``: the replay waits for it,
    so that the time slider has every cycle.  Browsers never slow either: the server gives
    each a one-frame slot.
    """

    def __init__(self, model: ViewModel, server: ViewServer, config: Config, counters: Counters, *,
                 station: str = "gcs", pending: int = PENDING_CYCLES, block: bool = False) -> None:
        self.model, self.server, self.config, self.counters = model, server, config, counters
        self.station = station
        self.pending = pending
        self.block = block
        self._queue: deque[tuple[CycleView, float | None]] = deque()
        self._orphans: list[Event] = []  # events of dropped cycles, applied before the next one
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._last_wall: float | None = None
        self._links: LinkStatus | None = None
        self._busy = False  # the view's thread is making a frame
        self.cycles_dropped = 0
        self.frames = 0

    def use_links(self, status: Callable[[], dict[str, Any]]) -> None:
        self._links = status

    def on_cycle(self, view: CycleView) -> None:
        now = time.monotonic()
        cycle_s = None if self._last_wall is None else now - self._last_wall
        self._last_wall = now
        with self._cond:
            while self.block and len(self._queue) >= self.pending and self._thread is not None:
                self._cond.wait(1.0)
            self._queue.append((view, cycle_s))
            if len(self._queue) > self.pending:
                old, _ = self._queue.popleft()
                self._orphans.extend(old.events)
                self.cycles_dropped += 1
                self.counters.count("view_cycles_dropped")
            self._cond.notify()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._work, name="view-feed", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Apply what is waiting (the last frame shows the end of the run), then stop."""
        if self._thread is None:
            return
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(30.0)
        self._thread = None

    def flush(self, timeout_s: float = 30.0) -> bool:
        """Wait until every cycle handed over so far has made its frame (tests, the end of a replay)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue:
                    return
                view, cycle_s = self._queue.popleft()
                orphans, self._orphans = self._orphans, []
                self._busy = True
                self._cond.notify_all()
            try:
                self._apply(view, cycle_s, orphans)
            except Exception:  # a bug in the view must never reach the run
                self.counters.problem("view_failed", "view: making a frame failed (see the traceback)")
                _log.exception("view: making a frame failed")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _apply(self, view: CycleView, cycle_s: float | None, orphans: list[Event]) -> None:
        m = self.model
        for ev in (*orphans, *view.events):
            m.on_event(ev.to_dict())
        tracks, _ = cycle_tracks(view)
        m.on_tracks(tracks.dicts())
        links = self._links() if self._links is not None else {}
        health = health_sample(view, cycle_s=cycle_s, links=links, dropped=0,
                               station=station_info(self.config, self.station, view),
                               fleet_sysids=self.config.fleet.sysids)
        self.server.publish(m.on_health(health))
        self.frames += 1
