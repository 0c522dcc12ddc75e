"""``gcs alerts`` over real Zenoh sessions on loopback, with the router in its own process."""

from __future__ import annotations

import argparse
import io
import json
import logging
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from adapters.alerts import BAD_PAYLOAD, BadPayloadError, add_alerts_parser, parse_event, run_alerts
from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import HumanSink, JsonLinesSink
from adapters.runner import replay
from gcs.config import load_config
from gcs.counters import Counters

ROOT = Path(__file__).resolve().parents[1]

# A Zenoh router in its own process, multicast scouting off, until it is killed.
_ROUTER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%s"]' % sys.argv[1])
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
try:
    while True:
        time.sleep(1.0)
finally:
    session.close()
"""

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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _wait_until(cond: Callable[[], bool], what: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def router() -> Iterator[str]:
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-c", _ROUTER, str(port)], cwd=ROOT)
    try:
        def listening() -> bool:
            assert proc.poll() is None, "the router exited"
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            except OSError:
                return False
            return True
        _wait_until(listening, "the router to listen")
        yield f"tcp/127.0.0.1:{port}"
    finally:
        proc.kill()
        proc.wait(timeout=10)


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
                other.put(lines[0].encode())  # another station: only the follower of every station sees it
                pub.put(b'{"event": "end"}')  # the last payload: counted once by each follower
                expected_human = human_out.getvalue() + human_out.getvalue().splitlines(keepends=True)[0]
                _wait_until(lambda: sum("unknown event 'end'" in r.getMessage() for r in caplog.records) >= 2
                            and len(human.out.getvalue()) >= len(expected_human), "every payload to arrive")
            finally:
                pub.undeclare()
                other.undeclare()
        finally:
            session.close()

    assert as_json.rc == 0 and human.rc == 0
    assert as_json.out.getvalue() == json_out.getvalue()  # the objects exactly as received, in order
    assert human.out.getvalue() == expected_human  # HumanSink's text, plus gcs/elsewhere's event
    messages = [r.getMessage() for r in caplog.records]
    for _, problem in _MALFORMED:
        assert sum(f"bad payload on Zenoh key gcs/seed4/events: {problem}" in m for m in messages) >= 2
    assert as_json.counters.as_dict().keys() == {BAD_PAYLOAD}
    assert as_json.counters[BAD_PAYLOAD] >= len(_MALFORMED) + 2  # a probe, the malformed ones, the end


def test_parse_event_names_the_problem() -> None:
    assert parse_event(b'{"event": "track_new", "time": 1.5, "track": "sys:1"}')["track"] == "sys:1"
    for payload, problem in [*_MALFORMED,
                             (b'{"event": "ack", "time": true, "vehicle": "v", "command": "c", "result": "r"}',
                              "ack event field 'time' is bool"),
                             (b'{"event": "track_lost", "time": NaN, "track": "sys:1"}',
                              "track_lost event field 'time' is nan")]:
        with pytest.raises(BadPayloadError, match=problem.replace("(", r"\(")):
            parse_event(payload)
