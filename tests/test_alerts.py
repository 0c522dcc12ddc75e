"""``gcs alerts`` over real Zenoh sessions on loopback, with the router in its own process."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import logging
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.alerts import (
    BAD_PAYLOAD,
    AlertPrinter,
    BadPayloadError,
    add_alerts_parser,
    fetch_snapshots,
    human_text,
    parse_event,
    run_alerts,
    snapshot_key,
)
from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import Consumer, HumanSink, JsonLinesSink
from adapters.runner import replay
from adapters.zenoh_pub import ZenohPublisher
from gcs.config import ZenohConfig, load_config
from gcs.counters import Counters
from gcs.view import CycleView
from tests import simproc

ROOT = Path(__file__).resolve().parents[1]

# `gcs router` (adapters/router.py) in its own process, until it is killed.

# Malformed payloads, each with a distinct problem the message must name.
_MALFORMED = [
    (b"{not json", "not JSON"),
    (b"[1, 2]", "not a JSON object but list"),
    (b'{"event": "nope", "time": 1.0}', "unknown event 'nope'"),
    (b'{"event": "conflict", "time": 1.0}', "conflict event without 'a'"),
    (b'{"event": "conflict_cleared", "time": "noon", "a": "x", "b": "y", "reason": "r"}',
     "conflict_cleared event field 'time' is str"),
    (b"\xff\xfe", "not JSON"),
]




def _wait_until(cond: Callable[[], bool], what: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def router() -> Iterator[str]:
    port = simproc.free_port()
    with simproc.router_process(port):
        yield f"tcp/127.0.0.1:{port}"


def _client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="gcs")
    add_alerts_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["alerts", *argv])


class _Follower:
    """run_alerts in a thread, writing to a buffer, stopped by an event."""

    def __init__(self, argv: list[str]) -> None:
        self.out = io.StringIO()
        self.counters = Counters(log_first=1000)
        self.stop = threading.Event()
        self.rc: int | None = None
        args = _args(argv)
        self.thread = threading.Thread(target=self._run, args=(args,), daemon=True)

    def _run(self, args: argparse.Namespace) -> None:
        self.rc = run_alerts(args, out=self.out, stop=self.stop, counters=self.counters)

    def __enter__(self) -> _Follower:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=10)


def test_alerts_print_what_the_daemon_prints_and_ignore_bad_payloads(
        router: str, caplog: pytest.LogCaptureFixture) -> None:
    cfg = load_config(SEED4_CONFIG.read_text())
    json_out, human_out = io.StringIO(), io.StringIO()
    replay(SEED4_TLOG, cfg, Counters(), [JsonLinesSink(json_out), HumanSink(human_out, live_table=False)])
    lines = json_out.getvalue().splitlines()  # exactly what JsonLinesSink writes, one event a line
    assert len(lines) > 10

    caplog.set_level(logging.WARNING, logger="gcs.input")
    with _Follower(["--connect", router, "--json", "--station", "seed4"]) as as_json, \
            _Follower(["--connect", router]) as human:
        session = _client(router)
        try:
            pub = session.declare_publisher("gcs/seed4/events")
            other = session.declare_publisher("gcs/elsewhere/events")
            try:
                # Not-JSON probes until both followers are subscribed (each counts one).
                def both_ready() -> bool:
                    pub.put(b"probe")
                    time.sleep(0.05)
                    return as_json.counters[BAD_PAYLOAD] > 0 and human.counters[BAD_PAYLOAD] > 0
                _wait_until(both_ready, "the followers to subscribe")
                for k, line in enumerate(lines):
                    pub.put(line.encode())
                    if k < len(_MALFORMED):
                        pub.put(_MALFORMED[k][0])
                pub.put(lines[0].encode(), encoding=zenoh.Encoding("application/json;gcs/2"))  # refused
                other.put(lines[0].encode())  # another station: only the follower of every station sees it
                pub.put(b'{"event": "end"}')  # the last payload: counted once by each follower
                daemon_lines = human_out.getvalue().splitlines(keepends=True)
                # following every station, each line is named by its station
                expected_human = "".join("[seed4] " + x for x in daemon_lines) + "[elsewhere] " + daemon_lines[0]
                _wait_until(lambda: sum("unknown event 'end'" in r.getMessage() for r in caplog.records) >= 2
                            and len(human.out.getvalue()) >= len(expected_human), "every payload to arrive")
            finally:
                pub.undeclare()
                other.undeclare()
        finally:
            session.close()

    assert as_json.rc == 0 and human.rc == 0
    assert as_json.out.getvalue() == json_out.getvalue()  # the objects exactly as received, in order
    assert human.out.getvalue() == expected_human  # HumanSink's text, plus gcs/elsewhere's event, named
    messages = [r.getMessage() for r in caplog.records]
    for _, problem in _MALFORMED:
        assert sum(f"bad payload on Zenoh key gcs/seed4/events: {problem}" in m for m in messages) >= 2
    assert sum("encoding 'application/json;gcs/2', not 'application/json;gcs/1'" in m for m in messages) == 2
    assert as_json.counters.as_dict().keys() == {BAD_PAYLOAD}
    assert as_json.counters[BAD_PAYLOAD] >= len(_MALFORMED) + 3  # a probe, the malformed ones, gcs/2, the end


def test_parse_event_names_the_problem() -> None:
    assert parse_event(b'{"event": "track_new", "time": 1.5, "track": "sys:1"}')["track"] == "sys:1"
    for payload, problem in [*_MALFORMED,
                             (b'{"event": "ack", "time": true, "vehicle": "v", "command": "c", "result": "r"}',
                              "ack event field 'time' is bool"),
                             (b'{"event": "track_lost", "time": NaN, "track": "sys:1"}',
                              "track_lost event field 'time' is nan")]:
        with pytest.raises(BadPayloadError, match=problem.replace("(", r"\(")):
            parse_event(payload)
    good = b'{"event": "track_new", "time": 1.5, "track": "sys:1"}'
    assert parse_event(good, "application/json;gcs/1") == parse_event(good, "zenoh/bytes")
    with pytest.raises(BadPayloadError, match="another schema version"):
        parse_event(good, "application/json;gcs/2")


def _track_new(track: str, time_s: float) -> bytes:
    return json.dumps({"event": "track_new", "time": time_s, "track": track}, separators=(", ", ": ")).encode()


def test_alerts_in_its_own_process_exits_cleanly_on_sigint(router: str) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "alerts", "--connect", router, "--json",
                             "--station", "s1"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.extend(iter(proc.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    session = _client(router)
    try:
        pub = session.declare_publisher("gcs/s1/events")
        try:
            def ready() -> bool:
                assert proc.poll() is None, "gcs alerts exited"
                pub.put(_track_new("probe", 0.0))
                time.sleep(0.05)
                return bool(got)
            _wait_until(ready, "gcs alerts to subscribe")
            sent = [_track_new(f"sys:{k}", 100.0 + k) for k in range(20)]
            for payload in sent:
                pub.put(payload)
            _wait_until(lambda: len(got) >= 20 and got[-1] == sent[-1].decode() + "\n", "the events")
        finally:
            pub.undeclare()
    finally:
        session.close()
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=15)  # a live callback subscriber at exit would hang here
        finally:
            proc.kill()
            reader.join(timeout=5)
    assert rc == 0
    real = [line for line in got if '"probe"' not in line]
    assert real == [p.decode() + "\n" for p in sent]


def test_alerts_go_on_across_a_router_restart() -> None:
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    def start_router() -> subprocess.Popen[bytes]:
        return simproc.start_router(port)

    router = start_router()
    try:
        with _Follower(["--connect", endpoint, "--json"]) as follower:
            session = _client(endpoint)
            try:
                def delivered(track: str) -> Callable[[], bool]:
                    def check() -> bool:
                        session.put("gcs/s1/events", _track_new(track, 1.0))
                        time.sleep(0.05)
                        return f'"{track}"' in follower.out.getvalue()
                    return check
                _wait_until(delivered("before"), "the first event")
                router.kill()
                router.wait(timeout=10)
                router = start_router()
                # Both clients reconnect on their own (Zenoh client mode retries).
                _wait_until(delivered("after"), "events after the restart", timeout_s=30.0)
                mark = len(follower.out.getvalue())
                sent = [_track_new(f"sys:{k}", 200.0 + k) for k in range(10)]
                for payload in sent:
                    session.put("gcs/s1/events", payload)
                expected = "".join(p.decode() + "\n" for p in sent)
                _wait_until(lambda: len(follower.out.getvalue()) >= mark + len(expected), "the events")
            finally:
                session.close()
        tail = follower.out.getvalue()[mark:]
        assert "".join(line for line in tail.splitlines(keepends=True) if '"after"' not in line) == expected
        assert follower.rc == 0
    finally:
        router.kill()
        router.wait(timeout=10)


def test_alerts_with_no_router_says_so_and_exits_1() -> None:
    endpoint = f"tcp/127.0.0.1:{simproc.free_port()}"  # nothing listens there
    done = subprocess.run([sys.executable, "-m", "adapters.cli", "alerts", "--connect", endpoint], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert f"opening Zenoh session: client to {endpoint}" in done.stderr


def test_daemon_replay_to_alerts_through_the_router(router: str) -> None:
    """The daemon (gcs replay --json, publishing over Zenoh) in its own process: what each follower
    prints equals the daemon's own --json stdout, and HumanSink's lines for the same replay (but the
    summary's input counters, which hold the daemon's own zenoh_state_dropped)."""
    cfg = load_config(SEED4_CONFIG.read_text())
    human_out = io.StringIO()
    replay(SEED4_TLOG, cfg, Counters(), [HumanSink(human_out, live_table=False)])
    with _Follower(["--connect", router, "--json", "--station", "seed4"]) as as_json, \
            _Follower(["--connect", router, "--station", "seed4"]) as human:
        session = _client(router)
        try:
            def both_ready() -> bool:
                session.put("gcs/seed4/events", b"probe")
                time.sleep(0.05)
                return as_json.counters[BAD_PAYLOAD] > 0 and human.counters[BAD_PAYLOAD] > 0
            _wait_until(both_ready, "the followers to subscribe")
        finally:
            session.close()
        daemon = subprocess.run(
            [sys.executable, "-m", "adapters.cli", "replay", str(SEED4_TLOG), "--config", str(SEED4_CONFIG),
             "--speed", "max", "--json", "--log-level", "WARNING", "--set", "zenoh.enabled=true",
             "--set", "zenoh.station=seed4", "--set", f'zenoh.connect=["{router}"]'],
            cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert daemon.returncode == 0, daemon.stderr
        assert '"event": "conflict"' in daemon.stdout and '"event": "summary"' in daemon.stdout
        _wait_until(lambda: as_json.out.getvalue().count("\n") >= daemon.stdout.count("\n")
                    and len(human.out.getvalue()) >= len(human_out.getvalue()), "every event to arrive")
    assert as_json.out.getvalue() == daemon.stdout

    def without_counters(text: str) -> list[str]:  # the daemon's own Zenoh counters vary run to run
        return [line for line in text.splitlines() if not line.startswith("input counters:")]
    assert without_counters(human.out.getvalue()) == without_counters(human_out.getvalue())


class _StartFollowersMidRun(Consumer):
    """At the first cycle with two open conflicts (else one), after the publisher has seen it,
    starts a human and a --json follower and holds the cycle until both printed the snapshot."""

    def __init__(self, pub: ZenohPublisher, json_out: io.StringIO, stack: contextlib.ExitStack) -> None:
        self.pub, self.json_out, self.stack = pub, json_out, stack
        self.started_at: float | None = None
        self.open: list[dict[str, Any]] = []
        self.human: _Follower | None = None
        self.as_json: _Follower | None = None
        self._one_open_at: float | None = None

    def on_cycle(self, view: CycleView) -> None:
        if self.started_at is not None:
            return
        latest: dict[tuple[str, str], dict[str, Any]] = {}
        for line in self.json_out.getvalue().splitlines():
            e = json.loads(line)
            if e["event"] == "conflict":
                latest[(e["a"], e["b"])] = e
            elif e["event"] == "conflict_cleared":
                latest.pop((e["a"], e["b"]), None)
        if len(latest) < 2 and not (latest and view.summary is not None):
            return
        assert self.pub.connected.wait(15), "the publisher never connected"
        self.started_at = round(view.time_s, 3)
        self.open = [latest[k] for k in sorted(latest)]
        argv = ["--connect", self.pub.cfg.connect[0], "--station", "seed4"]
        # The queryable may still be propagating to the router: retry until a snapshot is printed.
        expected = "".join(human_text(c) for c in self.open)
        for _ in range(5):
            self.human = self.stack.enter_context(_Follower(argv))
            self.as_json = self.stack.enter_context(_Follower([*argv, "--json"]))
            try:
                _wait_until(lambda: self.human is not None and self.as_json is not None
                            and self.human.out.getvalue() == expected and self.as_json.out.getvalue() != "",
                            "the followers to print the snapshot", timeout_s=6.0)
                return
            except AssertionError:
                self.human.stop.set()
                self.as_json.stop.set()
        raise AssertionError("no follower printed the snapshot")


def test_alerts_started_mid_run_print_the_open_conflicts_first(router: str) -> None:
    cfg = load_config(SEED4_CONFIG.read_text())
    cfg = dataclasses.replace(cfg, zenoh=ZenohConfig(enabled=True, station="seed4", connect=(router,)))
    out = io.StringIO()
    counters = Counters()
    pub = ZenohPublisher(cfg.zenoh, counters)
    with contextlib.ExitStack() as stack:
        mid = _StartFollowersMidRun(pub, out, stack)
        replay(SEED4_TLOG, cfg, counters, [JsonLinesSink(out), pub, mid])
        assert mid.human is not None and mid.as_json is not None and mid.started_at is not None
        human, as_json = mid.human, mid.as_json
        lines = out.getvalue().splitlines()
        later = [line for line in lines if (json.loads(line)["time"] or math.inf) > mid.started_at]
        assert later and json.loads(later[-1])["event"] == "summary"
        want_human = "".join(human_text(c) for c in mid.open) + "".join(human_text(json.loads(x)) for x in later)
        _wait_until(lambda: len(human.out.getvalue()) >= len(want_human)
                    and as_json.out.getvalue().count("\n") >= 1 + len(later), "every later event")
    assert len(mid.open) >= 1
    assert human.out.getvalue() == want_human  # the open conflicts first, then only the later events
    first, *rest = as_json.out.getvalue().splitlines()
    snap = json.loads(first)
    assert snap["schema"] == 1 and snap["station"] == "seed4" and snap["time"] == mid.started_at
    assert snap["conflicts"] == mid.open
    assert rest == later
    assert human.counters.as_dict() == {} and as_json.counters.as_dict() == {}


def test_alerts_with_no_snapshot_follow_the_live_events(router: str) -> None:
    counters = Counters()
    out = io.StringIO()
    printer = AlertPrinter(out, False, counters)
    session = _client(router)
    try:
        assert fetch_snapshots(session, snapshot_key("nobody"), 1.0, printer) == 0
    finally:
        session.close()
    assert out.getvalue() == "" and printer.snapshot_time == {}
    assert not printer.on_snapshot("gcs/x/snapshot", b'{"schema": 2}')
    assert counters[BAD_PAYLOAD] == 1


def test_following_every_station_names_each_line_s_station() -> None:
    from adapters.zenoh_session import ENCODING

    ev = (b'{"event": "conflict", "time": 1700000000.0, "a": "icao:000001", "b": "sys:1", "t_in_s": 5.0, '
          b'"t_out_s": 9.0, "t_cpa_s": 7.0, "d_cpa_m": 12.0, "confirmed": false}')
    plain, named = io.StringIO(), io.StringIO()
    assert AlertPrinter(plain, False, Counters()).on_payload("gcs/ne/events", ev, ENCODING)
    printer = AlertPrinter(named, False, Counters(), name_stations=True)
    assert printer.on_payload("gcs/ne/events", ev, ENCODING)
    assert named.getvalue() == "[ne] " + plain.getvalue() and "icao:000001" in plain.getvalue()
    snap = (b'{"schema": 1, "station": "sw", "time": 1700000000.0, "tracks": [], "conflicts": [' + ev + b'], '
            b'"plans": [], "commanded": []}')
    out = io.StringIO()
    assert AlertPrinter(out, False, Counters(), name_stations=True).on_snapshot("gcs/sw/snapshot", snap, ENCODING)
    assert out.getvalue().startswith("[sw] ") and out.getvalue()[5:] == plain.getvalue()
    as_json = io.StringIO()  # JSON lines stay exactly the objects received
    assert AlertPrinter(as_json, True, Counters(), name_stations=True).on_payload("gcs/ne/events", ev, ENCODING)
    assert as_json.getvalue() == ev.decode() + "\n"
