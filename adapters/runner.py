"""Drivers: replay a tlog on its own clock, or run live on MAVLink links on the wall clock.

Both feed the same pure core (:class:`gcs.monitor.Monitor` behind a
:class:`gcs.scheduler.Scheduler`) with the same typed reports; only the clock and the
source differ.  In replay the log clock drives everything, so a replay at any
``speed`` yields exactly the same events.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters.clock import WallClock
from adapters.decode import Translator
from adapters.links import LinkSet
from adapters.output import EventSink
from adapters.tlog import TlogReader, TlogWriter
from gcs.clock import ManualClock
from gcs.config import Config
from gcs.counters import Counters
from gcs.monitor import ConfirmedConflictHandler, Monitor
from gcs.resolution import ResolutionHandler
from gcs.scheduler import Scheduler

_log = logging.getLogger("gcs.runner")


@dataclass
class RunStats:
    records: int = 0
    reports: int = 0
    cycles: int = 0
    first_s: float | None = None
    last_s: float | None = None

    def as_dict(self, monitor: Monitor, counters: Counters) -> dict[str, Any]:
        return {"time": None if self.last_s is None else round(self.last_s, 3), "records": self.records,
                "reports": monitor.reports, "cycles": monitor.cycles, "tracks": len(monitor.store),
                "active_conflicts": len(monitor.lifecycle.active), "counters": counters.as_dict()}


class Pipeline:
    """Translator → monitor → scheduler → sink, shared by replay and live.

    ``handler`` is the resolution seam; by default a :class:`ResolutionHandler`, with a
    deadline measured by ``solve_clock`` (live) or none (replay: exact and reproducible).
    """

    def __init__(self, config: Config, counters: Counters, sink: EventSink,
                 handler: ConfirmedConflictHandler | None = None,
                 solve_clock: Callable[[], float] | None = None) -> None:
        self.counters = counters
        if handler is None:
            handler = ResolutionHandler(config, now_s=solve_clock)
        self.translator = Translator(config.input, counters)
        self.monitor = Monitor(config, counters, handler)
        self.scheduler = Scheduler(self.monitor, config.detection.cycle_s)
        self.sink = sink
        self.stats = RunStats()

    def advance(self, now_s: float, inclusive: bool = False) -> None:
        for res in self.scheduler.advance(now_s, inclusive):
            self.sink.cycle(res, self.monitor)

    def feed(self, msg: Any, time_s: float) -> None:
        report = self.translator.translate(msg, time_s)
        if report is not None:
            self.monitor.ingest(report)

    def close(self) -> dict[str, Any]:
        summary = self.stats.as_dict(self.monitor, self.counters)
        self.sink.close(summary, self.monitor)
        return summary


def replay(path: str | Path, config: Config, counters: Counters, sink: EventSink, *,
           speed: float | None = None, record: str | Path | None = None,
           handler: ConfirmedConflictHandler | None = None,
           stop: threading.Event | None = None) -> dict[str, Any]:
    """Replay a tlog; ``speed`` None = as fast as possible, else x``speed`` real time."""
    pipe = Pipeline(config, counters, sink, handler)
    clock = ManualClock(float("-inf"))
    want = None if record is not None else Translator.WANTED_IDS
    wall0: float | None = None
    log0 = 0.0
    with contextlib.ExitStack() as stack:
        reader = stack.enter_context(TlogReader(path, counters, want_ids=want))
        writer = stack.enter_context(TlogWriter(record)) if record is not None else None
        for rec in reader:
            if stop is not None and stop.is_set():
                break
            clock.set(rec.time_s)  # the log clock never runs backwards
            now = clock.now_s()
            if speed is not None:
                if wall0 is None:
                    wall0, log0 = time.monotonic(), now
                delay = wall0 + (now - log0) / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pipe.advance(now)
            pipe.stats.records += 1
            if writer is not None:
                writer.write(rec.time_s, rec.packet)
            if rec.msg is not None:
                pipe.feed(rec.msg, rec.time_s)
        if pipe.stats.records:
            pipe.stats.last_s = clock.now_s()
            pipe.advance(clock.now_s(), inclusive=True)
    return pipe.close()


def run_live(urls: Sequence[str], config: Config, counters: Counters, sink: EventSink, *,
             record: str | Path | None = None, duration_s: float | None = None,
             handler: ConfirmedConflictHandler | None = None,
             stop: threading.Event | None = None, link_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run on live links until ``stop`` is set (or ``duration_s`` of wall time has passed)."""
    pipe = Pipeline(config, counters, sink, handler, solve_clock=time.perf_counter)
    clock = WallClock()
    stop = stop or threading.Event()
    end_s = None if duration_s is None else clock.now_s() + duration_s
    with contextlib.ExitStack() as stack:
        writer = stack.enter_context(TlogWriter(record)) if record is not None else None
        lock = threading.Lock()

        def on_sent(t_s: float, packet: bytes) -> None:
            if writer is not None:
                with lock:
                    writer.write(t_s, packet)

        links = stack.enter_context(LinkSet(list(urls), clock, counters, on_sent=on_sent,
                                            **(link_kwargs or {})))
        _log.info("listening on %s", ", ".join(urls))
        while not stop.is_set():
            now = clock.now_s()
            if end_s is not None and now >= end_s:
                break
            nxt = pipe.scheduler.next_cycle_s
            wait = 0.5 if nxt is None else min(0.5, max(0.0, nxt - now))
            pkt = links.get(wait)
            if pkt is not None:
                pipe.advance(pkt.time_s)
                pipe.stats.records += 1
                pipe.stats.last_s = pkt.time_s
                if writer is not None:
                    with lock:
                        writer.write(pkt.time_s, pkt.packet)
                pipe.feed(pkt.msg, pkt.time_s)
            pipe.advance(clock.now_s())
    return pipe.close()
