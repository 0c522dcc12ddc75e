"""The pipeline and its consumers: read-only cycle views, one ExitStack of consumers, one loop body.

Real parts: the bundled seed4 tlog through the real reader, translator, monitor and resolver;
live, a real TCP socket on loopback carrying that log's packets to ``run_live``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import socket
import threading
from collections.abc import Iterator
from types import TracebackType
from typing import Any, Self

import numpy as np
import pytest

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import Consumer, EventConsumer, HumanSink, JsonLinesSink
from adapters.runner import Pipeline, replay, run_live
from adapters.tlog import TlogReader, TlogRecord
from gcs.config import Config, load_config
from gcs.counters import Counters
from gcs.events import SummaryEvent
from gcs.monitor import Monitor
from gcs.view import CycleView


def seed4() -> Config:
    return load_config(SEED4_CONFIG.read_text())


def seed4_records(n: int | None = None) -> list[TlogRecord]:
    from adapters.decode import Translator

    with TlogReader(SEED4_TLOG, Counters(), want_ids=Translator.WANTED_IDS) as reader:
        return [rec for k, rec in zip(range(n if n is not None else 10**9), reader, strict=False)]


class Recorder(Consumer):
    """Keeps every view, and logs its lifecycle into a journal shared with other consumers."""

    def __init__(self, name: str = "rec", journal: list[str] | None = None, fail_start: bool = False,
                 fail_on_cycle: int | None = None) -> None:
        self.name = name
        self.journal = journal if journal is not None else []
        self.fail_start = fail_start
        self.fail_on_cycle = fail_on_cycle
        self.views: list[CycleView] = []
        self.started = self.stopped = 0

    def start(self) -> None:
        if self.fail_start:
            raise RuntimeError(f"{self.name} cannot start")
        self.started += 1
        self.journal.append(f"start {self.name}")

    def stop(self) -> None:
        self.stopped += 1
        self.journal.append(f"stop {self.name}")

    def on_cycle(self, view: CycleView) -> None:
        assert self.started == 1 and self.stopped == 0, "a view outside start/stop"
        self.views.append(view)
        if self.fail_on_cycle is not None and len(self.views) == self.fail_on_cycle:
            raise RuntimeError(f"{self.name} fails on cycle {len(self.views)}")


def test_consumers_get_read_only_views_then_the_summary_alone() -> None:
    rec = Recorder()
    out = io.StringIO()
    summary = replay(SEED4_TLOG, seed4(), Counters(), [rec, JsonLinesSink(out)])
    views, last = rec.views[:-1], rec.views[-1]
    assert rec.started == rec.stopped == 1
    assert len(views) == summary["cycles"] == 1799
    assert [v.cycles for v in views] == list(range(1, 1800))
    assert all(v.summary is None and not any(isinstance(e, SummaryEvent) for e in v.events) for v in views)
    # The last view: the summary alone, at the time of the last packet, as the JSON line and the return value.
    assert len(last.events) == 1 and last.summary is last.events[0]
    assert last.summary.to_dict() == {"event": "summary", **summary} == json.loads(out.getvalue().splitlines()[-1])
    assert last.time_s == last.summary.last_s == pytest.approx(summary["time"], abs=1e-3)
    # What a view holds cannot be changed from a consumer.
    v = next(v for v in views if v.active and any(c.confirmed for c in v.active))
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.time_s = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        v.snapshot.pos_m[0, 0] = 0.0
    with pytest.raises(TypeError):
        v.counters["x"] = 1  # type: ignore[index]
    with pytest.raises(TypeError):
        v.tracks["sys:1"] = v.tracks["sys:1"]  # type: ignore[index]
    assert isinstance(v.events, tuple) and isinstance(v.active, tuple)
    # tracks: exactly the snapshot's, in its order, with the store's metadata.
    assert list(v.tracks) == list(v.snapshot.ids) == ["sys:1", "sys:2", "sys:3", "sys:4"]
    assert len(v.tracks) == 4 and "sys:1" in v.tracks and "sys:9" not in v.tracks and 1 not in v.tracks
    assert v.tracks["sys:2"].track_id == "sys:2" and v.tracks["sys:2"].reports > 0
    with pytest.raises(KeyError):
        v.tracks["sys:9"]
    assert v.origin is not None and v.origin.lat_deg == seed4().station.lat_deg


def test_a_view_keeps_its_cycle_while_later_cycles_run() -> None:
    """The lifecycle updates its conflicts in place; a view's conflicts are its cycle's, not the latest."""
    rec = Recorder()
    replay(SEED4_TLOG, seed4(), Counters(), [rec])
    views = rec.views[:-1]
    k = next(i for i, v in enumerate(views) if v.active)
    first = views[k].active[0]
    assert first.cycles == 1 and not first.confirmed  # seen once: not yet confirmed
    later = next(c for c in views[k + 5].active if c.key == first.key)
    assert later.cycles == 6 and later.confirmed
    assert views[k].active[0].cycles == 1  # unchanged by the five cycles since
    assert views[k].active[0].last_time_s == views[k].time_s


def test_idle_steps_between_packets_change_nothing() -> None:
    """The loop body live: time passes with no packet (a link timeout).  Extra steps on any clock
    reading between packets, and a step per record on the packet's own time, give replay's views."""
    records = seed4_records(9000)  # past the first confirmation (465 s) and its plan
    cfg = seed4()

    def drive(idle: bool) -> list[dict[str, Any]]:
        rec = Recorder()
        with Pipeline(cfg, Counters(), [rec]) as pipe:
            for a, b in zip(records, [*records[1:], None], strict=True):
                pipe.step(a.time_s, a)
                if idle and b is not None:
                    for f in (0.1, 0.5, 0.99):
                        pipe.step(a.time_s + f * (b.time_s - a.time_s))
            pipe.finish(records[-1].time_s)
        return [e.to_dict() for v in rec.views for e in v.events]

    plain, idle = drive(False), drive(True)
    assert plain == idle
    assert {"track_new", "conflict", "plan", "summary"} <= {e["event"] for e in plain}


def test_consumers_start_in_order_and_stop_in_reverse_also_on_failure() -> None:
    journal: list[str] = []
    a, b, c = (Recorder(n, journal) for n in "abc")
    b.fail_on_cycle = 3
    with pytest.raises(RuntimeError, match="b fails on cycle 3"):
        replay(SEED4_TLOG, seed4(), Counters(), [a, b, c])
    assert journal == ["start a", "start b", "start c", "stop c", "stop b", "stop a"]
    assert (len(a.views), len(b.views), len(c.views)) == (3, 3, 2)  # c never saw the failed cycle; no summary


def test_a_consumer_that_fails_to_start_stops_those_already_started() -> None:
    journal: list[str] = []
    a, b, c = Recorder("a", journal), Recorder("b", journal, fail_start=True), Recorder("c", journal)
    with pytest.raises(RuntimeError, match="b cannot start"):
        replay(SEED4_TLOG, seed4(), Counters(), [a, b, c])
    assert journal == ["start a", "stop a"]
    assert not a.views and not c.views and c.started == 0


def test_pipeline_before_any_cycle_still_ends_with_a_summary() -> None:
    rec = Recorder()
    counters = Counters()
    counters.count("bad_crc", 2)
    with Pipeline(seed4(), counters, [rec]) as pipe:
        summary = pipe.finish()
    assert rec.stopped == 1 and len(rec.views) == 1
    v = rec.views[0]
    assert summary == {"time": None, "records": 0, "reports": 0, "cycles": 0, "tracks": 0, "active_conflicts": 0,
                       "counters": {"bad_crc": 2}}
    assert v.summary is not None and v.summary.to_dict() == {"event": "summary", **summary}
    assert np.isnan(v.time_s) and len(v.snapshot) == 0 and v.snapshot.pos_m.shape == (0, 2)
    assert not v.tracks and v.active == () and dict(v.counters) == {"bad_crc": 2}
    pipe.stop()  # idempotent
    assert rec.stopped == 1
    with pipe, pytest.raises(RuntimeError, match="already started"):
        pipe.start()


def test_human_sink_prints_the_summary_without_redrawing() -> None:
    out = io.StringIO()
    sink = HumanSink(out, live_table=True, redraw_s=0.0)
    with Pipeline(seed4(), Counters(), [sink]) as pipe:
        pipe.finish()
    assert out.getvalue() == ("\n" + "-" * 60 + "\nsummary: time None, records 0, reports 0, cycles 0, tracks 0, "
                              "active_conflicts 0\n")


def test_monitor_view_is_the_one_place_views_are_built() -> None:
    cfg = seed4()
    monitor = Monitor(cfg, Counters())
    empty = monitor.view(None)
    assert np.isnan(empty.time_s) and empty.events == () and empty.cycles == 0 and empty.origin is not None


class ContextOnly:
    """A consumer written from the protocol alone, without the Consumer base."""

    def __init__(self) -> None:
        self.events: list[str] = []

    def on_cycle(self, view: CycleView) -> None:
        self.events += [e.to_dict()["event"] for e in view.events]

    def start(self) -> None:
        self.events.append("<start>")

    def stop(self) -> None:
        self.events.append("<stop>")

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


@pytest.fixture
def tcp_vehicle() -> Iterator[tuple[int, threading.Event]]:
    """A TCP server on loopback that sends the first 400 records of seed4 to whoever connects."""
    packets = b"".join(r.packet for r in seed4_records(400))
    done = threading.Event()
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(30.0)

        def serve() -> None:
            conn, _ = server.accept()
            with conn:
                conn.sendall(packets)
                done.wait(60.0)

        t = threading.Thread(target=serve, daemon=True)
        t.start()
        try:
            yield server.getsockname()[1], done
        finally:
            done.set()
            t.join(10.0)


def test_live_runs_the_same_loop_with_the_same_consumers(tcp_vehicle: tuple[int, threading.Event]) -> None:
    port, done = tcp_vehicle
    stop = threading.Event()

    class StopWhenAllFour(Recorder):
        def on_cycle(self, view: CycleView) -> None:
            super().on_cycle(view)
            if len(view.snapshot) == 4:
                stop.set()

    rec, proto, out = StopWhenAllFour(), ContextOnly(), io.StringIO()
    consumers: list[EventConsumer] = [rec, proto, JsonLinesSink(out)]
    summary = run_live([f"tcp:127.0.0.1:{port}"], seed4(), Counters(), consumers, stop=stop, duration_s=60.0)
    done.set()
    assert stop.is_set(), "no cycle saw the four vehicles"
    assert rec.started == rec.stopped == 1
    assert proto.events[0] == "<start>" and proto.events[-2:] == ["summary", "<stop>"]
    assert "track_new" in proto.events
    last = rec.views[-1]
    assert last.summary is not None and last.summary.to_dict() == {"event": "summary", **summary}
    assert summary["records"] == 400 and summary["reports"] > 0 and summary["cycles"] == len(rec.views) - 1
    assert json.loads(out.getvalue().splitlines()[-1]) == {"event": "summary", **summary}
    cycle_s = seed4().detection.cycle_s
    assert all(v.time_s / cycle_s == round(v.time_s / cycle_s) for v in rec.views[:-1])  # on the cycle grid
