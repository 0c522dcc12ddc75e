"""Sharing tracks between stations over Zenoh ([zenoh] share_tracks): real sessions on loopback,
the router (`gcs router`) in its own process; the stations' daemons and simulators as real
processes where it matters."""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import Consumer, JsonLinesSink
from adapters.runner import Pipeline, replay
from adapters.zenoh_session import ENCODING, open_session
from adapters.zenoh_sub import BAD_PAYLOAD, ZenohSubscriber
from gcs.config import ZenohConfig, load_config
from gcs.counters import Counters
from gcs.model import HeartbeatReport, IntentReport, ParamReport, PositionReport, Source
from gcs.view import CycleView
from tests import simproc
from tests.simproc import sim_process

ROOT = Path(__file__).resolve().parents[1]
HEADON = ROOT / "sitl_fixtures" / "scenarios" / "headon.toml"
LAT0, LON0 = 47.397742, 8.545594  # the head-on scenario's origin
TIMEOUT_S = 10.0  # detection.track_timeout_s (the default)
BLOCK = zenoh.CongestionControl.BLOCK  # the test's puts wait rather than drop (Zenoh's default for put)


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    port = simproc.free_port()
    with simproc.router_process(port):
        yield f"tcp/127.0.0.1:{port}"


def wait_for(cond: Callable[[], bool], timeout_s: float = 15.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def track(tid: str, t: float, *, lat: float = LAT0, lon: float = LON0, alt: float = 538.0, ve: float = 0.0,
          vn: float = 0.0, vs: float = 0.0, age: float = 0.0, source: str = "global_position_int",
          callsign: str | None = None) -> dict[str, Any]:
    """A track sample as ZenohPublisher puts it on gcs/<station>/tracks/<id>."""
    return {"event": "track", "time": t, "track": tid, "source": source, "callsign": callsign, "lat_deg": lat,
            "lon_deg": lon, "alt_m": alt, "alt_kind": "msl", "east_m": 0.0, "north_m": 0.0, "vel_north_mps": vn,
            "vel_east_mps": ve, "vs_mps": vs, "age_s": age}


def plan(cluster: list[str], t: float, *, start: float | None = None, step_s: float = 6.0,
         headings: dict[str, list[float]] | None = None, plan_id: str = "") -> dict[str, Any]:
    """A plan event as gcs publishes it on gcs/<station>/plans/<cluster> (the fields the subscriber reads)."""
    headings = headings or {u: [0.0, 90.0, 0.0] for u in cluster}
    d: dict[str, Any] = {"event": "plan", "time": t}
    if plan_id:
        d.update(plan_id=plan_id, reason="conflict", start=t if start is None else start)
    d.update(cluster=cluster, intruders=[], trigger=[], step_s=step_s, algorithm="aco", seed=1, feasible=True,
             total_delay_m=0.0, objective=0.0, min_separation_m=150.0, iterations_run=1, stop_reason="iterations",
             uavs=[{"id": u, "delay_m": 0.0, "arrived_step": None, "path_m": [[0.0, 0.0]], "speed_mps": [5.0] * len(h),
                    "heading_deg": h, "course_deg": h} for u, h in headings.items()])
    return d


class Net:
    """A station's subscriber and a test session putting on the other stations' keys."""

    def __init__(self, sub: ZenohSubscriber, session: zenoh.Session) -> None:
        self.sub = sub
        self.session = session
        self.sent = 0

    def put(self, key: str, payload: bytes | str | dict[str, Any], encoding: str = ENCODING) -> None:
        body = json.dumps(payload) if isinstance(payload, dict) else payload
        self.session.put(key, body, encoding=zenoh.Encoding(encoding), congestion_control=BLOCK)
        self.sent += 1

    def delete(self, key: str) -> None:
        self.session.delete(key)
        self.sent += 1

    def settle(self) -> None:
        """Every sample sent so far has reached the subscriber (accepted, ignored or counted bad)."""
        s = self.sub
        wait_for(lambda: s.received + s.ignored + s.bad >= self.sent, what=f"{self.sent} samples at the subscriber")


@pytest.fixture
def net(router: str) -> Iterator[Net]:
    counters = Counters(log_first=1000)
    sub = ZenohSubscriber(ZenohConfig(enabled=True, station="A", connect=(router,)), counters, timeout_s=TIMEOUT_S)
    session = open_session(ZenohConfig(enabled=True, station="test", connect=(router,)))
    try:
        with sub:
            assert sub.connected.wait(15)
            n = Net(sub, session)
            # the subscription reaches the router: put a sample until one arrives, then forget it
            deadline = time.monotonic() + 15
            while sub.received == 0:
                assert time.monotonic() < deadline, "the subscriber never received"
                n.put("gcs/sync/tracks/icao:000001", track("icao:000001", time.time()))
                time.sleep(0.1)
            n.settle()
            sub.drain(time.time())
            n.sent, sub.received, sub.ignored = 0, 0, 0
            yield n
    finally:
        session.close()


def test_other_stations_tracks_become_shared_reports(net: Net) -> None:
    now = time.time()
    net.put("gcs/B/tracks/sys:1", track("sys:1", now, lat=LAT0 + 0.001, ve=10.0, vn=0.0, age=0.5, callsign=None))
    net.put("gcs/B/tracks/icao:ABC123", track("icao:ABC123", now, source="adsb_vehicle", callsign="N123AB"))
    net.put("gcs/A/tracks/sys:1", track("sys:1", now))  # our own station's: never taken back
    net.put("gcs/B/tracks/sys:2", track("sys:2", now, source="shared"))  # relayed: taken from its owner only
    net.delete("gcs/B/tracks/sys:3")  # lost there: it times out here
    net.settle()
    reports = net.sub.drain(now + 0.2)
    assert all(isinstance(r, PositionReport) and r.source is Source.SHARED for r in reports)
    by_id = {r.track_id: r for r in reports if isinstance(r, PositionReport)}
    assert set(by_id) == {"sys:1@B", "icao:ABC123"}  # a vehicle gets the station, an ICAO target keeps its id
    v = by_id["sys:1@B"]
    # taken back to its last report (0.5 s before the sample's cycle), on its own north/east axes
    assert v.time_s == pytest.approx(now - 0.5)
    assert v.lat_deg == pytest.approx(LAT0 + 0.001, abs=1e-9)
    east_m = math.radians(v.lon_deg - LON0) * 6371008.8 * math.cos(math.radians(v.lat_deg))
    assert east_m == pytest.approx(-5.0, abs=0.01)
    assert (v.vel_east_mps, v.vel_north_mps, v.alt_m) == (10.0, 0.0, 538.0)
    assert by_id["icao:ABC123"].callsign == "N123AB"
    assert net.sub.counters[BAD_PAYLOAD] == 0 and net.sub.ignored == 3


def test_plans_become_intents_until_deleted_superseded_or_flown(net: Net) -> None:
    now = time.time()
    net.put("gcs/B/plans/sys:1+sys:2", plan(["sys:1", "sys:2"], now, start=now + 3.0, plan_id="sys:1+sys:2@1"))
    net.settle()
    intents = net.sub.drain(now + 0.1)
    assert [(i.track_id, i.station, i.plan_id) for i in intents if isinstance(i, IntentReport)] == [
        ("sys:1@B", "B", "sys:1+sys:2@1"), ("sys:2@B", "B", "sys:1+sys:2@1")]
    i = intents[0]
    assert isinstance(i, IntentReport)
    assert (i.start_s, i.step_s, i.heading_deg, i.speed_mps) == (now + 3.0, 6.0, (0.0, 90.0, 0.0), (5.0, 5.0, 5.0))
    # B plans sys:2 with sys:3: sys:1 flies no plan any more, sys:2 and sys:3 fly the new one
    net.put("gcs/B/plans/sys:2+sys:3", plan(["sys:2", "sys:3"], now + 1))  # an advisory plan: starts at its time
    net.settle()
    got = {(i.track_id, len(i.heading_deg), i.start_s) for i in net.sub.drain(now + 1.1) if isinstance(i, IntentReport)}
    assert got == {("sys:1@B", 0, now + 1.1), ("sys:2@B", 3, now + 1), ("sys:3@B", 3, now + 1)}
    # the last step ends at start + 3 x 6 s: withdrawn then, once
    assert net.sub.drain(now + 18.9) == []
    ended = net.sub.drain(now + 19.01)
    assert {(i.track_id, i.heading_deg) for i in ended if isinstance(i, IntentReport)} == {
        ("sys:2@B", ()), ("sys:3@B", ())}
    assert net.sub.drain(now + 19.5) == []
    # a plan withdrawn by deleting its key; a plan that has already been flown
    net.put("gcs/C/plans/sys:7", plan(["sys:7"], now + 2))
    net.delete("gcs/C/plans/sys:7")
    net.put("gcs/C/plans/sys:8", plan(["sys:8"], now - 5.0, step_s=1.0))
    net.settle()
    got = [(i.track_id, i.heading_deg) for i in net.sub.drain(now + 2.5) if isinstance(i, IntentReport)]
    assert got == [("sys:7@C", (0.0, 90.0, 0.0)), ("sys:7@C", ()), ("sys:8@C", ())]
    assert net.sub.counters[BAD_PAYLOAD] == 0


def test_plans_already_flying_are_read_from_the_other_stations_snapshots(router: str) -> None:
    """A plan is put once: a station started later learns of it from the snapshot queryable."""
    now = time.time()
    flying = plan(["sys:4"], now - 60.0, step_s=10.0, headings={"sys:4": [90.0] * 12}, plan_id="sys:4@1")
    flown = plan(["sys:5"], now - 60.0, step_s=1.0, headings={"sys:5": [0.0] * 3})
    snaps = {"B": {"schema": 1, "station": "B", "time": now, "tracks": [], "conflicts": [], "plans": [flying, flown],
                   "commanded": []},
             "C": {"schema": 1, "station": "D", "time": now, "tracks": [], "conflicts": [], "plans": [flying],
                   "commanded": []}}  # answered on C's key: refused

    def answer(station: str) -> Callable[[zenoh.Query], None]:
        def reply(query: zenoh.Query) -> None:
            query.reply(f"gcs/{station}/snapshot", json.dumps(snaps[station]), encoding=zenoh.Encoding(ENCODING))
        return reply

    session = open_session(ZenohConfig(enabled=True, station="test", connect=(router,)))
    queryables = [session.declare_queryable(f"gcs/{st}/snapshot", answer(st)) for st in snaps]
    counters = Counters()
    sub = ZenohSubscriber(ZenohConfig(enabled=True, station="A", connect=(router,)), counters, timeout_s=TIMEOUT_S)
    try:
        time.sleep(0.5)  # the queryables reach the router
        with sub:
            assert sub.connected.wait(15)
            reports = sub.drain(now + 1.0)
    finally:
        for q in queryables:
            q.undeclare()
        session.close()
    got = [(r.track_id, r.plan_id, len(r.heading_deg)) for r in reports if isinstance(r, IntentReport)]
    assert got == [("sys:4@B", "sys:4@1", 12)]  # flying for 60 s of its 120 s; sys:5's is over: nothing
    assert counters[BAD_PAYLOAD] == 1


def bad_samples(now: float) -> list[tuple[str, bytes | str | dict[str, Any], str, str]]:
    """(key, payload, encoding, what the message says): each is counted and ignored."""
    good = track("sys:9", now)
    cases: list[tuple[str, bytes | str | dict[str, Any], str, str]] = [
        ("gcs/X/tracks/sys:9", b'{"event": "track", "time": ', ENCODING, "not JSON"),
        ("gcs/X/tracks/sys:9", b"\xff\xfe\x00", ENCODING, "not JSON"),
        ("gcs/X/tracks/sys:9", "[1, 2, 3]", ENCODING, "not a JSON object"),
        ("gcs/X/tracks/sys:9", json.dumps(good), "application/json;gcs/2", "another schema version"),
        ("gcs/X/tracks/sys:9", json.dumps(good), "text/plain", "encoding"),
        ("gcs/X/tracks/sys:9", {**good, "event": "conflict"}, ENCODING, "event"),
        ("gcs/X/tracks/sys:9", {k: v for k, v in good.items() if k != "lat_deg"}, ENCODING, "no 'lat_deg'"),
        ("gcs/X/tracks/sys:9", {**good, "lat_deg": 91.0}, ENCODING, "'lat_deg'"),
        ("gcs/X/tracks/sys:9", {**good, "lon_deg": "8.5"}, ENCODING, "'lon_deg' is str"),
        ("gcs/X/tracks/sys:9", {**good, "alt_m": 25_000.0}, ENCODING, "'alt_m'"),
        ("gcs/X/tracks/sys:9", {**good, "vel_east_mps": 300.0, "vel_north_mps": 300.0}, ENCODING,
         "horizontal speed"),
        ("gcs/X/tracks/sys:9", {**good, "vs_mps": True}, ENCODING, "'vs_mps' is bool"),
        ("gcs/X/tracks/sys:9", json.dumps(good).replace('"alt_m": 538.0', '"alt_m": NaN'), ENCODING, "not JSON"),
        ("gcs/X/tracks/sys:9", {**good, "time": now - 100.0}, ENCODING, "from this station's clock"),
        ("gcs/X/tracks/sys:9", {**good, "time": now + 3600.0}, ENCODING, "from this station's clock"),
        ("gcs/X/tracks/sys:9", track("sys:10", now), ENCODING, "does not match the key"),
        ("gcs/X/tracks/sys:0", track("sys:0", now), ENCODING, "track id"),
        ("gcs/X/tracks/icao:abc", track("icao:abc", now), ENCODING, "track id"),
        ("gcs/X/tracks/sys:9", {**good, "station": "Y"}, ENCODING, "station 'Y' does not match"),
        ("gcs/X/tracks/sys:9", '{"event": "track", "x": "' + "A" * (2 << 20) + '"}', ENCODING, "bytes (at most"),
        ("gcs/X/tracks/sys:9", "[" * 100_000 + "]" * 100_000, ENCODING, "not JSON"),
        ("gcs/X/plans/sys:9", plan(["sys:9"], now, headings={"sys:9": [0.0, math.inf]}), ENCODING, "not JSON"),
        ("gcs/X/plans/sys:9", plan(["sys:9"], now, headings={"sys:9": [0.0, 1e9]}), ENCODING, "heading_deg"),
        ("gcs/X/plans/sys:9", plan(["sys:9"], now, step_s=0.0), ENCODING, "step_s"),
        ("gcs/X/plans/sys:9", plan(["sys:10"], now), ENCODING, "does not match the key"),
        ("gcs/X/plans/sys:9+icao:ABC123", plan(["sys:9", "icao:ABC123"], now), ENCODING, "cluster"),
        ("gcs/X/plans/sys:9", {**plan(["sys:9"], now), "uavs": "none"}, ENCODING, "'uavs'"),
        ("gcs/X/plans/sys:9", plan(["sys:9"], now - 100.0), ENCODING, "plan time"),
        ("gcs/X/plans/sys:9", {**plan(["sys:9"], now), "event": "track"}, ENCODING, "event"),
    ]
    return cases


def test_bad_payloads_are_counted_and_never_make_a_track(net: Net, caplog: pytest.LogCaptureFixture) -> None:
    now = time.time()
    cases = bad_samples(now)
    with caplog.at_level(logging.WARNING, logger="gcs.input"):
        for key, payload, encoding, _ in cases:
            net.put(key, payload, encoding)
        net.settle()
        reports = net.sub.drain(now + 0.5)
    assert reports == []
    assert net.sub.counters[BAD_PAYLOAD] == len(cases) == net.sub.bad
    messages = [r.getMessage() for r in caplog.records if BAD_PAYLOAD in r.getMessage()]
    assert len(messages) == len(cases)
    for key, _, _, what in cases:  # each names the key and the problem (the clock's at drain, after the others)
        match = next((m for m in messages if f"Zenoh {key}: " in m and what in m), None)
        assert match is not None, (key, what, messages)
        messages.remove(match)


def test_a_full_queue_drops_the_oldest_and_counts_it(router: str) -> None:
    counters = Counters()
    sub = ZenohSubscriber(ZenohConfig(enabled=True, station="A", connect=(router,)), counters, timeout_s=TIMEOUT_S,
                          max_queue=3)
    now = time.time()
    for k in range(1, 6):
        assert sub.offer(f"gcs/B/tracks/sys:{k}", False, json.dumps(track(f"sys:{k}", now)).encode(), ENCODING)
    assert [r.track_id for r in sub.drain(now)] == ["sys:3@B", "sys:4@B", "sys:5@B"]
    assert counters["zenoh_shared_dropped"] == 2 == sub.dropped


def test_a_replay_takes_the_shared_tracks_on_its_log_clock(net: Net) -> None:
    """`gcs replay` drains the subscriber before each cycle too, and judges times on the log clock."""
    t0 = 1700000000.0  # seed4.tlog starts here
    net.put("gcs/B/tracks/sys:1", track("sys:1", t0 + 0.5, lat=30.0, lon=120.0, ve=20.0))
    net.put("gcs/B/tracks/sys:2", track("sys:2", t0 + 500.0, lat=30.0, lon=120.01))  # far from the log's clock
    net.settle()
    out = io.StringIO()
    config = dataclasses.replace(load_config(SEED4_CONFIG.read_text()),
                                 zenoh=ZenohConfig(enabled=True, station="A", share_tracks=True))
    replay(SEED4_TLOG, config, net.sub.counters, [JsonLinesSink(out), net.sub])
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    shared = [(e["event"], e["track"]) for e in events if e["event"].startswith("track_") and "@" in e["track"]]
    assert shared == [("track_new", "sys:1@B"), ("track_lost", "sys:1@B")]
    assert all("sys:1@B" not in p["cluster"] for p in events if p["event"] == "plan")
    assert events[-1]["counters"][BAD_PAYLOAD] == 1


FLEET_CONFIG = """
[station]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[detection]
horizontal_separation_m = 30.0
lookahead_s = 40.0
[fleet]
sysids = [1]
[resolver]
step_s = 6.0
steps = 20
speeds_mps = [2.5, 5.0, 7.5]
separation_m = 36.0
iterations = 60
[resolution]
command = true
lead_s = 2.0
[zenoh]
enabled = true
station = "A"
share_tracks = true
"""


def test_a_foreign_sys1_next_to_our_fleet_sys1_is_traffic_never_commanded(net: Net) -> None:
    """Our fleet's sys:1 and station B's sys:1 head-on: B's is sys:1@B, an intruder our plan keeps
    clear of; only our sys:1 is ever commanded, and our sys:1's track is ours alone."""
    config = load_config(FLEET_CONFIG)
    counters = Counters()
    views: list[CycleView] = []

    class Views(Consumer):
        def on_cycle(self, view: CycleView) -> None:
            views.append(view)

    sub = net.sub
    with Pipeline(config, counters, [Views(), sub]) as pipe:  # the subscriber is drained before each cycle
        t0 = time.time()
        pipe.monitor.ingest(HeartbeatReport("sys:1", t0, 1, 1, 2, 3, 217, 4, 4, mode="GUIDED", armed=True))
        pipe.monitor.ingest(ParamReport("sys:1", t0, "WPNAV_SPEED", 600.0))
        # B's sys:1 flies a published plan (west at 5 m/s): its intent reaches the monitor too
        net.put("gcs/B/plans/sys:1", plan(["sys:1"], t0, plan_id="sys:1@1", headings={"sys:1": [180.0] * 10}))
        for k in range(12):
            t = t0 + k
            dx = 80.0 - 5.0 * k  # each 80 m from the middle, closing at 5 m/s each
            dlon = math.degrees(dx / (6371008.8 * math.cos(math.radians(LAT0))))
            pipe.monitor.ingest(HeartbeatReport("sys:1", t, 1, 1, 2, 3, 217, 4, 4, mode="GUIDED", armed=True))
            pipe.monitor.ingest(PositionReport("sys:1", t, LAT0, LON0 - dlon, 538.0, 0.0, 5.0, 0.0,
                                               Source.GLOBAL_POSITION))
            net.put("gcs/B/tracks/sys:1", track("sys:1", t, lon=LON0 + dlon, ve=-5.0))
            net.settle()
            pipe.step(t + 0.5, None)
    events = [e.to_dict() for v in views for e in v.events]
    plans = [e for e in events if e["event"] == "plan"]
    assert plans, events
    assert all(p["cluster"] == ["sys:1"] and "sys:1@B" in p["intruders"] for p in plans)
    conflicts = {(e["a"], e["b"]) for e in events if e["event"] == "conflict"}
    assert conflicts == {("sys:1", "sys:1@B")}
    assert {e["vehicle"] for e in events if e["event"] in ("command", "release", "alarm")} <= {"sys:1"}
    orders = [v.orders for v in views if v.orders is not None and v.orders.vehicles]
    assert orders and all(set(o.vehicles) == {1} for o in orders)
    assert all(v.commanded <= {"sys:1"} for v in views)
    last = views[-1].snapshot
    k = last.ids.index("sys:1")
    assert last.pos_m[k, 0] < 0  # our sys:1 (west, flying east), never B's positions mixed in
    assert last.vel_mps[k, 0] > 0 and last.vel_mps[last.ids.index("sys:1@B"), 0] < 0


# -- stations as real processes ----------------------------------------------------------------

def scenario(tmp: Path, name: str, start_x_m: float) -> Path:
    """The head-on scenario with one vehicle, sysid 1, from ``start_x_m`` to the other side, and
    its distant ADS-B target (relayed by the vehicle, icao A1B2C3)."""
    text = HEADON.read_text()
    head, rest = text.split("[[vehicle]]", 1)
    traffic = "[[traffic]]" + rest.split("[[traffic]]", 1)[1]
    vehicle = f"""[[vehicle]]
sysid = 1
start_m = [{start_x_m}, 0.0]
goal_m = [{-start_x_m}, 0.0]
speed_mps = 10.0
alt_m = 538.0
mode = "GUIDED"

"""
    path = tmp / f"{name}.toml"
    path.write_text(head + vehicle + traffic)
    return path


def station_config(tmp: Path, station: str, endpoint: str) -> Path:
    path = tmp / f"{station}.gcs.toml"
    path.write_text(f"""
[station]
lat_deg = {LAT0}
lon_deg = {LON0}
alt_m = 488.0

[zenoh]
enabled = true
station = "{station}"
connect = ["{endpoint}"]
share_tracks = true
""")
    return path


def daemon(config: Path, sim_tcp: str, duration_s: float = 90.0) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "adapters.cli", "run", "--json", "--config", str(config),
                             "--connect", f"tcp:127.0.0.1:{sim_tcp}", "--duration-s", str(duration_s)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "GCS_LOG_LEVEL": "INFO"})


def stop(proc: subprocess.Popen[str]) -> tuple[list[dict[str, Any]], str, int]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return [json.loads(line) for line in out.splitlines() if line.strip()], err, proc.returncode


def snapshot(session: zenoh.Session, station: str) -> dict[str, Any] | None:
    for reply in session.get(f"gcs/{station}/snapshot", timeout=2.0):
        if reply.ok is not None:
            snap: dict[str, Any] = json.loads(reply.ok.payload.to_string())
            return snap
    return None


def wait_snapshot(session: zenoh.Session, station: str, cond: Callable[[dict[str, Any]], bool],
                  timeout_s: float = 40.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = snapshot(session, station)
        if last is not None and cond(last):
            return last
        time.sleep(0.2)
    raise AssertionError(f"gcs/{station}/snapshot never showed what was expected; last: {last}")


def track_ids(snap: dict[str, Any]) -> list[str]:
    return [t["track"] for t in snap["tracks"]]


def test_two_stations_detect_the_cross_station_conflict_and_share_one_adsb_track(tmp_path: Path) -> None:
    """Stations A and B, each a `gcs run` daemon on its own simulator, each with a sysid 1 on the
    other's path, and both relaying the same ADS-B target: through the router, each detects the
    conflict between its sys:1 and the other's, and holds the target as one track."""
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with simproc.router_process(port):
        session = open_session(ZenohConfig(enabled=True, station="test", connect=(endpoint,)))
        procs: dict[str, subprocess.Popen[str]] = {}
        try:
            with sim_process(scenario(tmp_path, "west", -600.0), "--tcp", "0", "--duration-s", "200") as (_, ra, _), \
                    sim_process(scenario(tmp_path, "east", 600.0), "--tcp", "0", "--duration-s", "200") as (_, rb, _):
                procs["A"] = daemon(station_config(tmp_path, "A", endpoint), ra["tcp"])
                procs["B"] = daemon(station_config(tmp_path, "B", endpoint), rb["tcp"])
                want = {"A": {"sys:1", "sys:1@B", "icao:A1B2C3"}, "B": {"sys:1", "sys:1@A", "icao:A1B2C3"}}
                snaps = {st: wait_snapshot(session, st, lambda s, st=st: set(track_ids(s)) == want[st]  # type: ignore[misc]
                                           and bool(s["conflicts"])) for st in ("A", "B")}
                alive = {st: p.poll() is None for st, p in procs.items()}
                results = {st: stop(p) for st, p in procs.items()}
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.communicate()
            session.close()
    assert alive == {"A": True, "B": True}
    for st, other in (("A", "B"), ("B", "A")):
        events, err, code = results[st]
        assert code == 0, err[-3000:]
        snap = snaps[st]
        ids = track_ids(snap)
        assert sorted(ids) == sorted(want[st]) and ids.count("icao:A1B2C3") == 1  # one track, whoever saw it
        assert [(c["a"], c["b"]) for c in snap["conflicts"]] == [("sys:1", f"sys:1@{other}")]
        conflicts = {(e["a"], e["b"]) for e in events if e["event"] == "conflict"}
        assert conflicts == {("sys:1", f"sys:1@{other}")}
        new = [e["track"] for e in events if e["event"] == "track_new"]
        assert new.count("icao:A1B2C3") == 1 and f"icao:A1B2C3@{other}" not in new, new
        summary = events[-1]
        assert summary["event"] == "summary" and summary["counters"].get(BAD_PAYLOAD, 0) == 0, summary
        assert summary["tracks"] == 3


def test_a_station_takes_bad_network_input_without_a_crash_or_a_phantom_track(tmp_path: Path) -> None:
    """A `gcs run` daemon (station A, on the head-on simulator) with share_tracks; this test process
    puts malformed payloads on gcs/X/tracks/* and plans/*: each is counted, the daemon goes on, and
    its snapshot (over the queryable) never shows a track of X but the one valid marker."""
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with simproc.router_process(port):
        session = open_session(ZenohConfig(enabled=True, station="test", connect=(endpoint,)))
        proc: subprocess.Popen[str] | None = None
        try:
            with sim_process(HEADON, "--tcp", "0", "--duration-s", "200") as (_, ready, _):
                proc = daemon(station_config(tmp_path, "A", endpoint), ready["tcp"])
                own = {"sys:1", "sys:2", "icao:A1B2C3"}
                wait_snapshot(session, "A", lambda s: set(track_ids(s)) == own)
                now = time.time()
                cases = bad_samples(now)
                for key, payload, encoding, _ in cases:
                    body = json.dumps(payload) if isinstance(payload, dict) else payload
                    session.put(key, body, encoding=zenoh.Encoding(encoding), congestion_control=BLOCK)
                # a valid track of X after them: once the station shows it, it has read them all
                marker = track("icao:ABCDEF", time.time(), lat=LAT0 + 0.05)
                deadline = time.monotonic() + 30
                snap = None
                while snap is None or "icao:ABCDEF" not in track_ids(snap):
                    assert time.monotonic() < deadline, f"the marker never showed: {snap}"
                    marker["time"] = time.time()
                    session.put("gcs/X/tracks/icao:ABCDEF", json.dumps(marker), encoding=zenoh.Encoding(ENCODING))
                    time.sleep(0.3)
                    snap = snapshot(session, "A")
                assert set(track_ids(snap)) == own | {"icao:ABCDEF"}
                alive = proc.poll() is None
                events, err, code = stop(proc)
        finally:
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate()
            session.close()
    assert alive and code == 0, err[-3000:]
    new = {e["track"] for e in events if e["event"] == "track_new"}
    assert new == own | {"icao:ABCDEF"}, new  # no phantom, ever
    assert events[-1]["counters"][BAD_PAYLOAD] == len(cases), events[-1]["counters"]
    assert BAD_PAYLOAD in err and "gcs/X/tracks/sys:9" in err
