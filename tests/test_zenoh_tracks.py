"""Track samples over Zenoh: WGS84 and own-frame velocity exact enough to rebuild the track elsewhere,
another station's tracks never published back, a lost track's key deleted, the links in health.

Real sessions on loopback through ``gcs router`` in its own process; a live run on a real UDP link.
"""

from __future__ import annotations

import dataclasses
import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from adapters.mav import mavlink
from adapters.runner import Pipeline, replay, run_live
from adapters.zenoh_pub import ZenohPublisher
from adapters.zenoh_session import open_session
from gcs.config import Config, ZenohConfig, load_config
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import PositionReport, Source
from gcs.view import CycleView
from tests import simproc
from tests.test_event_schema import VALIDATOR
from tests.test_zenoh import SEED4_TLOG, Collector, Forward, query_snapshot, seed4_config

T0 = 1_700_000_000.0


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    port = simproc.free_port()
    with simproc.router_process(port):
        yield f"tcp/127.0.0.1:{port}"


class Views(Forward):
    """Keeps each cycle's tracks as the view has them (station frame), then forwards the view."""

    def __init__(self, pub: ZenohPublisher) -> None:
        super().__init__(pub)
        self.rows: dict[tuple[float, str], tuple[float, float, float, float, float, float]] = {}
        self.origin: LocalFrame | None = None

    def on_cycle(self, view: CycleView) -> None:
        s = view.snapshot
        self.origin = view.origin or self.origin
        for k, tid in enumerate(s.ids):
            self.rows[(round(view.time_s, 3), tid)] = (float(s.pos_m[k, 0]), float(s.pos_m[k, 1]),
                                                       float(s.alt_m[k]), float(s.vel_mps[k, 0]),
                                                       float(s.vel_mps[k, 1]), float(s.vs_mps[k]))
        super().on_cycle(view)


def wait_for(cond: Any, timeout_s: float = 15.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def subscribe(endpoint: str, keyexpr: str) -> tuple[Any, Any, Collector]:
    coll = Collector()
    session = open_session(ZenohConfig(connect=(endpoint,)))
    sub = session.declare_subscriber(keyexpr, coll)
    time.sleep(0.3)  # the subscription reaches the router before the first put
    return session, sub, coll


def test_track_samples_give_back_the_station_frame_track_exactly(router: str) -> None:
    """Each sample's lat/lon/alt projects back onto the station frame within 1 cm, and its own-frame
    velocity rotates back to the station frame's within 1 mm/s: another station rebuilds the track."""
    config = dataclasses.replace(seed4_config("trk1", router),
                                 zenoh=ZenohConfig(enabled=True, station="trk1", connect=(router,), state_queue=100_000))
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters)
    views = Views(pub)
    session, sub, coll = subscribe(router, "gcs/trk1/tracks/**")
    try:
        pub.start()
        try:
            assert pub.connected.wait(15)
            replay(SEED4_TLOG, config, counters, [views])
            wait_for(lambda: pub.published >= len(views.rows), what="every track sample published")
        finally:
            pub.stop()
        wait_for(lambda: len(coll.samples) >= len(views.rows), what="every track sample received")
    finally:
        sub.undeclare()
        session.close()
    samples = [json.loads(p) for _, _, p, _ in coll.samples]
    assert len(samples) == len(views.rows) > 1000 and counters["zenoh_state_dropped"] == 0
    origin = views.origin
    assert origin is not None
    lat = np.array([s["lat_deg"] for s in samples])
    lon = np.array([s["lon_deg"] for s in samples])
    alt = np.array([s["alt_m"] for s in samples])
    east, north, _ = origin.to_enu(lat, lon, alt)  # what the receiving store does with a report
    vu = np.array([s["vs_mps"] for s in samples])  # the report's climb rate, as such
    ve, vn, _ = origin.velocity_to_frame(lat, lon, [s["vel_north_mps"] for s in samples],
                                         [s["vel_east_mps"] for s in samples], vu)
    want = np.array([views.rows[(s["time"], s["track"])] for s in samples])
    assert np.abs(east - want[:, 0]).max() < 0.01 and np.abs(north - want[:, 1]).max() < 0.01
    assert np.abs(alt - want[:, 2]).max() <= 0.005
    assert np.abs(ve - want[:, 3]).max() < 1e-3 and np.abs(vn - want[:, 4]).max() < 1e-3
    assert np.abs(vu - want[:, 5]).max() <= 5e-4
    # the own-frame velocity is not the station frame's: the tracks are km away from the origin
    assert max(abs(s["vel_north_mps"] - w[4]) for s, w in zip(samples, want, strict=True)) > 1e-3
    assert {s["source"] for s in samples} == {"global_position_int"}
    for s in samples[:50]:
        assert list(VALIDATOR.iter_errors(s)) == []


def report(tid: str, t_s: float, lat: float, source: Source = Source.GLOBAL_POSITION,
           callsign: str | None = None) -> PositionReport:
    return PositionReport(tid, t_s, lat, 120.0, 500.0, 10.0, 0.0, 0.0, source, callsign=callsign)


def test_shared_tracks_are_not_published_back_and_a_lost_track_is_deleted(router: str) -> None:
    config: Config = dataclasses.replace(load_config("[station]\nlat_deg = 30.0\nlon_deg = 120.0\nalt_m = 10.0\n"
                                                     "[detection]\ncycle_s = 1.0\ntrack_timeout_s = 3.0\n"),
                                         zenoh=ZenohConfig(enabled=True, station="trk2", connect=(router,)))
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters)
    session, sub, coll = subscribe(router, "gcs/trk2/**")
    try:
        with Pipeline(config, counters, [pub]) as pipe:
            assert pub.connected.wait(15)
            for k in range(4):  # ours and another station's, side by side; then ours falls silent
                pipe.monitor.ingest(report("sys:1", T0 + k, 30.001 + k * 1e-4, callsign="OURS"))
                pipe.monitor.ingest(report("sys:1@B", T0 + k, 30.002, Source.SHARED))
                pipe.step(T0 + k + 0.5)
                wait_for(lambda: pub.pending == 0, what="the samples published")
            for k in range(4, 10):
                pipe.monitor.ingest(report("sys:1@B", T0 + k, 30.002, Source.SHARED))
                pipe.step(T0 + k + 0.5)
            assert "sys:1" not in pipe.monitor.view(None).snapshot.ids
            snap, _ = query_snapshot(session, "trk2")
            wait_for(lambda: any(k == "gcs/trk2/events" and '"track_lost"' in p for _, k, p, _ in coll.samples),
                     what="the track_lost event")
            for k in range(10, 15):  # now the shared track falls silent too: lost, and its key (never put) not deleted
                pipe.step(T0 + k + 0.5)
            wait_for(lambda: any(k == "gcs/trk2/events" and '"sys:1@B"' in p and '"track_lost"' in p
                                 for _, k, p, _ in coll.samples), what="the shared track's track_lost event")
            time.sleep(0.3)
    finally:
        sub.undeclare()
        session.close()
    keys = [(kind, k) for kind, k, _, _ in coll.samples if "/tracks/" in k]
    assert ("SampleKind.PUT", "gcs/trk2/tracks/sys:1") in keys
    assert not any("sys:1@B" in k for _, k in keys), "another station's track published back"
    assert keys[-1] == ("SampleKind.DELETE", "gcs/trk2/tracks/sys:1")  # after every sample of it
    assert sum(kind == "SampleKind.DELETE" for kind, _ in keys) == 1
    puts = [json.loads(p) for kind, k, p, _ in coll.samples if k == "gcs/trk2/tracks/sys:1" and kind.endswith("PUT")]
    assert {p["callsign"] for p in puts} == {"OURS"} and {p["source"] for p in puts} == {"global_position_int"}
    # the snapshot (taken once sys:1 was lost) still has the shared track
    assert [t["track"] for t in snap["tracks"]] == ["sys:1@B"] and snap["tracks"][0]["source"] == "shared"


def test_live_health_reports_the_links(router: str) -> None:
    """A live run on a real UDP link: the health sample names the link, connected, the packets it
    received and the vehicle heard; it validates against the schema."""
    port = simproc.free_port()
    url = f"udpin:127.0.0.1:{port}"
    config = dataclasses.replace(load_config("[station]\nlat_deg = 30.0\nlon_deg = 120.0\nalt_m = 10.0\n"),
                                 zenoh=ZenohConfig(enabled=True, station="trk3", connect=(router,)))
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters)
    stop = threading.Event()
    session, sub, coll = subscribe(router, "gcs/trk3/health")
    run = threading.Thread(target=run_live, args=([url], config, counters, [pub]), kwargs={"stop": stop})
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def heard() -> bool:
        with coll.lock:
            last = [json.loads(p) for _, _, p, _ in coll.samples[-1:]]
        if not last or url not in last[0]["links"]:
            return False
        link = last[0]["links"][url]
        return bool(link["connected"] and link["packets_in"] >= 2 and link["vehicles"] == [7])

    try:
        run.start()
        deadline = time.monotonic() + 20
        while not heard():
            assert time.monotonic() < deadline, f"no health sample with the link: {coll.samples[-1:]}"
            hb = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            pos = mav.global_position_int_encode(0, 300_010_000, 1_200_000_000, 500_000, 490_000, 0, 0, 0, 0)
            for msg in (hb, pos):
                sock.sendto(msg.pack(mav), ("127.0.0.1", port))
            time.sleep(0.2)
    finally:
        stop.set()
        run.join(20)
        sock.close()
        sub.undeclare()
        session.close()
    assert not run.is_alive()
    health = json.loads(coll.samples[-1][2])
    assert list(VALIDATOR.iter_errors(health)) == []
    assert health["links"][url]["url"] == url and health["links"][url]["packets_out"] >= 1


def test_alerts_are_held_while_no_router_is_connected_and_put_once_one_is_back() -> None:
    """The router killed: the cycles go on (on_cycle only enqueues), the publisher counts the outage,
    takes nothing off its queues and lets the state queue drop its oldest; back on the same port,
    every held alert is put (none failed, none left at stop)."""
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config: Config = dataclasses.replace(load_config("[station]\nlat_deg = 30.0\nlon_deg = 120.0\nalt_m = 10.0\n"
                                                     "[detection]\ncycle_s = 1.0\n"),
                                         zenoh=ZenohConfig(enabled=True, station="trk4", connect=(endpoint,),
                                                           state_queue=5))
    counters = Counters()
    pub = ZenohPublisher(config.zenoh, counters)
    router = simproc.start_router(port)
    try:
        with Pipeline(config, counters, [pub]) as pipe:
            assert pub.connected.wait(15)
            pipe.monitor.ingest(report("sys:1", T0, 30.001))
            pipe.step(T0 + 0.5)
            wait_for(lambda: pub.pending == 0, what="the first cycle published")
            router.kill()
            router.wait()
            k = 0
            deadline = time.monotonic() + 15
            while pub.outages == 0:  # cycles until the worker finds no router (a put before that is lost)
                assert time.monotonic() < deadline, "the outage was never noticed"
                k += 1
                pipe.monitor.ingest(report("sys:1", T0 + k, 30.001))
                pipe.step(T0 + k + 0.5)
                time.sleep(0.05)
            with pub._cond:
                before = len(pub._alerts)
            for j in range(k + 1, k + 11):  # ten cycles, a new track in each: ten track_new events held
                pipe.monitor.ingest(report("sys:1", T0 + j, 30.001))
                pipe.monitor.ingest(report(f"sys:{j + 1}", T0 + j, 30.01 + j * 0.01))
                pipe.step(T0 + j + 0.5)
            with pub._cond:
                held = len(pub._alerts)
            assert held == before + 10 and counters["zenoh_no_router"] >= 1
            assert counters["zenoh_state_dropped"] > 0  # tracks and health, drop-oldest meanwhile
            published = pub.published
            router = simproc.start_router(port)
            wait_for(lambda: pub.pending == 0, 30, what="the held alerts put")
            assert pub.published >= published + held
    finally:
        router.terminate()
        router.wait(10)
    assert counters["zenoh_publish_failed"] == 0 and counters["zenoh_unpublished"] == 0
