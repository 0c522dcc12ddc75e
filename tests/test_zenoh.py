"""Publishing over Zenoh: real sessions on loopback, the router (`gcs router`) in its own process."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import Consumer, JsonLinesSink
from adapters.runner import replay
from adapters.zenoh_pub import ZenohPublisher
from adapters.zenoh_session import ENCODING, ZenohError, build_config, open_session
from gcs.config import Config, ZenohConfig, load_config
from gcs.counters import Counters
from gcs.view import CycleView
from tests import simproc

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def router_process(port: int) -> Iterator[str]:
    with simproc.router_process(port):
        yield f"tcp/127.0.0.1:{port}"


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    with router_process(simproc.free_port()) as endpoint:
        yield endpoint


def seed4_config(station: str, endpoint: str) -> Config:
    base = load_config(SEED4_CONFIG.read_text())
    return dataclasses.replace(base, zenoh=ZenohConfig(enabled=True, station=station, connect=(endpoint,)))


class Collector:
    """Every sample on a key expression, in arrival order (kind, key, payload, encoding)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, str, str, str]] = []
        self.lock = threading.Lock()

    def __call__(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(s.kind), str(s.key_expr), s.payload.to_string(), str(s.encoding)))


def run_with_zenoh(config: Config, endpoint_station: str) -> tuple[list[dict[str, Any]], Counters, Collector]:
    coll = Collector()
    session = open_session(config.zenoh, connect=list(config.zenoh.connect))
    try:
        sub = session.declare_subscriber(f"gcs/{endpoint_station}/**", coll)
        try:
            time.sleep(0.3)  # the subscription reaches the router before the first put
            out = io.StringIO()
            counters = Counters()
            replay(SEED4_TLOG, config, counters, [JsonLinesSink(out), ZenohPublisher(config.zenoh, counters)])
            want = sum(1 for _ in out.getvalue().splitlines())
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                with coll.lock:
                    if sum(k == f"gcs/{endpoint_station}/events" for _, k, _, _ in coll.samples) >= want:
                        break
                time.sleep(0.05)
            time.sleep(0.2)
        finally:
            sub.undeclare()
    finally:
        session.close()
    return [json.loads(line) for line in out.getvalue().splitlines()], counters, coll


def test_replay_publishes_exactly_the_json_events_in_order(router: str) -> None:
    config = seed4_config("st1", router)
    events, counters, coll = run_with_zenoh(config, "st1")
    got = [json.loads(p) for _, k, p, _ in coll.samples if k == "gcs/st1/events"]
    assert got == events
    assert any(e["event"] == "conflict" for e in events) and events[-1]["event"] == "summary"
    assert {enc for kind, _, _, enc in coll.samples if kind == "SampleKind.PUT"} == {ENCODING}
    assert counters["zenoh_publish_failed"] == 0 and counters["zenoh_open_failed"] == 0
    # conflicts: each pair's key put with its conflict events, then deleted when cleared
    pairs = {(e["a"], e["b"]) for e in events if e["event"] == "conflict"}
    for a, b in pairs:
        key = f"gcs/st1/conflicts/{a}~{b}"
        on_key = [(kind, p) for kind, k, p, _ in coll.samples if k == key]
        puts = [json.loads(p) for kind, p in on_key if kind == "SampleKind.PUT"]
        assert puts == [e for e in events if e["event"] == "conflict" and (e["a"], e["b"]) == (a, b)]
        assert on_key[-1][0] == "SampleKind.DELETE"
    # plans, tracks, health
    plans = [e for e in events if e["event"] == "plan"]
    assert plans
    for plan in plans:
        key = f"gcs/st1/plans/{'+'.join(plan['cluster'])}"
        assert plan in [json.loads(p) for _, k, p, _ in coll.samples if k == key]
    tracks = {json.loads(p)["track"] for _, k, p, _ in coll.samples if k.startswith("gcs/st1/tracks/")}
    assert tracks == {f"sys:{i}" for i in range(1, 5)}
    health = [json.loads(p) for _, k, p, _ in coll.samples if k == "gcs/st1/health"]
    assert health and {"event", "time", "cycle_s", "tracks", "conflicts", "counters", "links",
                       "dropped"} <= set(health[-1])


def test_no_router_never_blocks_the_replay_and_is_counted() -> None:
    config = seed4_config("st2", f"tcp/127.0.0.1:{simproc.free_port()}")  # nobody listens there
    out = io.StringIO()
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters, retry_s=0.2, flush_s=0.5)
    replay(SEED4_TLOG, config, counters, [JsonLinesSink(out), pub])
    events = out.getvalue().splitlines()
    assert events and json.loads(events[-1])["event"] == "summary"
    assert counters["zenoh_open_failed"] >= 1
    assert counters["zenoh_unpublished"] >= len(events)  # counted, not raised
    assert not pub.connected.is_set()


class Forward(Consumer):
    """Hands views to a publisher that outlives one replay (its start/stop are the test's)."""

    def __init__(self, pub: ZenohPublisher) -> None:
        self.pub = pub

    def on_cycle(self, view: CycleView) -> None:
        self.pub.on_cycle(view)


def summaries_received(endpoint: str, station: str, replay_once: Any, timeout_s: float = 15.0) -> int:
    """Replay (via ``replay_once``) until a subscriber on ``endpoint`` receives a summary; the attempts."""
    coll = Collector()
    session = open_session(ZenohConfig(connect=(endpoint,)))
    try:
        sub = session.declare_subscriber(f"gcs/{station}/events", coll)
        try:
            deadline = time.monotonic() + timeout_s
            attempts = 0
            while time.monotonic() < deadline:
                attempts += 1
                replay_once()
                time.sleep(0.3)
                with coll.lock:
                    if any(json.loads(p)["event"] == "summary" for _, _, p, _ in coll.samples):
                        return attempts
            raise AssertionError(f"no summary on gcs/{station}/events after {attempts} replays")
        finally:
            sub.undeclare()
    finally:
        session.close()


def test_router_restarted_publishing_resumes_and_the_replay_never_waits() -> None:
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = seed4_config("st4", endpoint)
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters, flush_s=0.5)

    def replay_once() -> None:
        out = io.StringIO()
        replay(SEED4_TLOG, config, counters, [JsonLinesSink(out), Forward(pub)])
        assert json.loads(out.getvalue().splitlines()[-1])["event"] == "summary"

    try:
        with router_process(port):
            pub.start()
            summaries_received(endpoint, "st4", replay_once)
            assert pub.connected.is_set()
        replay_once()  # the router is down: the replay finishes all the same
        with router_process(port):  # back on the same port: the same session resumes by itself
            summaries_received(endpoint, "st4", replay_once)
    finally:
        pub.stop()
    assert counters["zenoh_open_failed"] == 0 and counters["zenoh_publish_failed"] == 0


def test_state_queue_drops_the_oldest_state_sample_never_an_alert() -> None:
    config = dataclasses.replace(seed4_config("st3", f"tcp/127.0.0.1:{simproc.free_port()}"),
                                 zenoh=ZenohConfig(enabled=True, station="st3", state_queue=3,
                                                   connect=(f"tcp/127.0.0.1:{simproc.free_port()}",)))
    out = io.StringIO()
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters, retry_s=0.2, flush_s=0.2)
    replay(SEED4_TLOG, config, counters, [JsonLinesSink(out), pub])
    n_events = len(out.getvalue().splitlines())
    assert counters["zenoh_state_dropped"] > 0 and pub.dropped == counters["zenoh_state_dropped"]
    assert pub.max_alert_depth >= n_events  # every event kept while no router was there


def test_session_config() -> None:
    conf = build_config(ZenohConfig(mode="peer", connect=("tcp/127.0.0.1:1",), listen=("tcp/127.0.0.1:0",)))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    with pytest.raises(ZenohError, match="opening Zenoh session"):
        open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{simproc.free_port()}",)))
    with pytest.raises(ZenohError, match="config_file"):
        build_config(ZenohConfig(config_file="/nonexistent/zenoh.json5"))


def test_router_from_a_zenoh_config_file(tmp_path: Path) -> None:
    port = simproc.free_port()
    conf = tmp_path / "zenoh.json5"
    conf.write_text('{ // Zenoh JSON5\n  listen: { endpoints: ["tcp/127.0.0.1:' + str(port) + '"] },\n'
                    '  scouting: { multicast: { enabled: false } },\n}\n')
    with simproc.router_process(port, "--config", str(conf)):
        session = open_session(ZenohConfig(config_file=str(conf), connect=(f"tcp/127.0.0.1:{port}",)),
                               listen=[])
        session.close()


def open_conflicts(json_text: str) -> list[dict[str, Any]]:
    """The latest conflict event of each pair not cleared, by pair, from --json lines so far."""
    latest: dict[tuple[str, str], dict[str, Any]] = {}
    for line in json_text.splitlines():
        e = json.loads(line)
        if e["event"] == "conflict":
            latest[(e["a"], e["b"])] = e
        elif e["event"] == "conflict_cleared":
            latest.pop((e["a"], e["b"]), None)
    return [latest[k] for k in sorted(latest)]


def query_snapshot(session: zenoh.Session, station: str, timeout_s: float = 15.0) -> tuple[dict[str, Any], str]:
    """Query gcs/<station>/snapshot until it answers (the queryable may still be propagating)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(f"gcs/{station}/snapshot", timeout=2.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_string()), str(reply.ok.encoding)
        time.sleep(0.1)
    raise AssertionError(f"gcs/{station}/snapshot did not answer")


class SnapshotProbe(Consumer):
    """After the publisher has seen a view, queries the snapshot: at the first cycle with an open
    conflict (mid-run) and at the run's last view (the publisher answers until it stops)."""

    def __init__(self, pub: ZenohPublisher, session: zenoh.Session, json_out: io.StringIO, station: str) -> None:
        self.pub, self.session, self.json_out, self.station = pub, session, json_out, station
        self.got: dict[str, tuple[dict[str, Any], str, list[dict[str, Any]], CycleView]] = {}

    def on_cycle(self, view: CycleView) -> None:
        expected = open_conflicts(self.json_out.getvalue())
        when = "end" if view.summary is not None else "mid" if expected and "mid" not in self.got else None
        if when is None:
            return
        assert self.pub.connected.wait(15), "the publisher never connected"
        snap, enc = query_snapshot(self.session, self.station)
        self.got[when] = (snap, enc, expected, view)


def test_snapshot_mid_run_and_at_the_end_has_the_open_conflicts(router: str) -> None:
    config = seed4_config("st5", router)
    out = io.StringIO()
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters)
    session = open_session(config.zenoh)
    try:
        probe = SnapshotProbe(pub, session, out, "st5")
        replay(SEED4_TLOG, config, counters, [JsonLinesSink(out), pub, probe])
    finally:
        session.close()
    assert set(probe.got) == {"mid", "end"}
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    for when, (snap, enc, expected, view) in probe.got.items():
        assert enc == ENCODING
        assert set(snap) == {"schema", "station", "time", "tracks", "conflicts", "plans", "commanded"}
        assert snap["schema"] == 1 and snap["station"] == "st5" and snap["time"] == round(view.time_s, 3)
        assert snap["conflicts"] == expected, when  # exactly what --json says is open at that time
        assert [t["track"] for t in snap["tracks"]] == list(view.snapshot.ids)
        assert snap["commanded"] == sorted(view.commanded)
        plans_so_far = [e for e in events if e["event"] == "plan" and e["time"] <= snap["time"]]
        open_ids = {t for c in snap["conflicts"] for t in (c["a"], c["b"])} | set(snap["commanded"])
        for plan in snap["plans"]:  # the latest plan of its cluster, still relevant
            same = [p for p in plans_so_far if p["cluster"] == plan["cluster"]]
            assert same and plan == same[-1]
            assert set(plan["cluster"]) & open_ids
    assert probe.got["mid"][0]["conflicts"]  # mid-run there is something open
    assert pub.queries >= 2 and counters["zenoh_publish_failed"] == 0
