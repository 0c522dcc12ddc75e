"""Recording and replaying a sharing station's shared input (``X.tlog.shared.jsonl``): the other
stations' tracks and plans, recorded beside the tlog by ``--record`` and played back by ``gcs replay``,
each batch before the cycle it was ingested before live, so that the replay gives the live events.

Real parts: the real writer and reader on files, the real pipeline, tlog writer and reader and
``replay``; and (slow) a ``gcs run`` process on a simulator process taking another station's track and
plan through a ``gcs router`` process, then ``gcs replay`` as a process."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters import cli
from adapters.links import LinkPacket
from adapters.mav import mavlink
from adapters.output import Consumer, JsonLinesSink
from adapters.recording import TlogWriter, reopen_record
from adapters.runner import Pipeline, replay
from adapters.shared_record import (
    BAD_LINE,
    SharedBatch,
    SharedWriter,
    batch_line,
    parse_line,
    read_batches,
    report_from_dict,
    report_to_dict,
    sidecar_path,
)
from adapters.zenoh_session import ENCODING, open_session
from adapters.zenoh_sub import ZenohSubscriber
from gcs.config import ZenohConfig, load_config
from gcs.counters import Counters
from gcs.model import (
    AckReport,
    AltitudeKind,
    HeartbeatReport,
    IntentReport,
    LandedReport,
    MissionCurrentReport,
    ParamReport,
    PositionReport,
    Report,
    Source,
    TargetReport,
)
from gcs.view import CycleView
from tests import simproc
from tests.simproc import sim_process
from tests.test_zenoh_share import scenario

ROOT = Path(__file__).resolve().parents[1]
LAT0, LON0 = 47.397742, 8.545594
T0 = 1_700_000_000.0
M_PER_DEG_LAT = math.radians(1.0) * 6371008.8


def east_deg(x_m: float) -> float:
    return math.degrees(x_m / (6371008.8 * math.cos(math.radians(LAT0))))


def shared_pos(tid: str, t: float, x_m: float, ve: float = 0.0, y_m: float = 0.0) -> PositionReport:
    return PositionReport(tid, t, LAT0 + y_m / M_PER_DEG_LAT, LON0 + east_deg(x_m), 538.0, 0.0, ve, 0.0,
                          Source.SHARED, AltitudeKind.MSL, None)


# -- the format --------------------------------------------------------------------------------

def every_report() -> list[Report]:
    """One of every report type, with floats that only survive an exact round trip."""
    return [
        PositionReport("sys:1@B", T0 + 0.1 + 0.2, 47.39774212345678, -8.5e-300, None, 0.1 + 0.7, -0.0, 1e300,
                       Source.SHARED, AltitudeKind.PRESSURE, "N123AB"),
        PositionReport("icao:ABC123", T0 + 1 / 3, 1 / 7, 2 / 3, 538.0000000000001, None, None, None, Source.ADSB),
        IntentReport("sys:2@B", T0 + 2.5, "B", "sys:2@7", T0 + 4.000001, 6.0, (0.1, 179.99999999999997, -90.0),
                     (5.0, 7.123456789012345, 0.0)),
        IntentReport("sys:3@C", T0, "C", "", T0, 0.0, (), ()),
        HeartbeatReport("sys:4", T0, 4, 1, 2, 3, 217, 4, 4, mode="GUIDED", armed=True, link="tcp:x"),
        TargetReport("sys:4", T0 + 0.5, 47.1, 8.2, None),
        ParamReport("sys:4", T0, "WPNAV_SPEED", 600.0),
        MissionCurrentReport("sys:4", T0, 3),
        LandedReport("sys:4", T0, "in_air"),
        AckReport("sys:4", T0, "MAV_CMD_DO_SET_MODE", "ACCEPTED"),
    ]


def test_every_report_round_trips_exactly() -> None:
    reports = every_report()
    for r in reports:
        d = report_to_dict(r)
        assert d["type"] == type(r).__name__
        back = report_from_dict(json.loads(json.dumps(d)))
        assert back == r and type(back) is type(r)
        assert all(type(getattr(back, f)) is type(getattr(r, f)) for f in d if f != "type")  # tuple stays tuple
    first = report_from_dict(json.loads(json.dumps(report_to_dict(reports[0]))))
    assert isinstance(first, PositionReport) and first.vel_east_mps is not None
    assert math.copysign(1.0, first.vel_east_mps) == -1.0  # -0.0 keeps its sign
    batch = SharedBatch(T0 + 3.0, 17, tuple(reports))
    assert parse_line(batch_line(batch)) == batch


def test_the_writer_writes_a_header_and_a_line_per_batch_and_the_reader_gives_them_back(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog.shared.jsonl"
    assert sidecar_path(tmp_path / "x.tlog") == path
    batches = [SharedBatch(T0 + k, 3 * k, tuple(every_report()[k:k + 3])) for k in range(5)]
    counters = Counters()
    with SharedWriter(path, counters) as w:
        for b in batches:
            w.write_batch(b)
    lines = path.read_text().splitlines()
    assert json.loads(lines[0]) == {"gcs_shared": 1} and len(lines) == 6
    got = read_batches(path, counters)
    assert [(b.cycle_s, b.packets, b.reports) for b in got] == [(b.cycle_s, b.packets, b.reports) for b in batches]
    assert got[2].where == f"{path} line 4"
    assert counters.total() == 0


def test_the_writer_flushes_within_its_interval_and_rotates_without_loss(tmp_path: Path) -> None:
    now = [0.0]
    path = tmp_path / "r.tlog.shared.jsonl"
    batch = SharedBatch(T0, 0, (every_report()[0],))
    with SharedWriter(path, Counters(), monotonic=lambda: now[0]) as w:
        w.write_batch(batch)
        assert path.read_bytes() == b""  # in the process's buffer (the header too)
        now[0] = 0.6
        w.tick()
        assert len(path.read_text().splitlines()) == 2  # handed to the OS by the interval
        rotated = tmp_path / "r.tlog.shared.jsonl.1"
        path.rename(rotated)
        w.write_batch(batch)  # written to the moved file: nothing lost
        reopen_record(w)  # SIGHUP
        assert w.reopens == 1
        w.write_batch(dataclass_replace(batch, packets=5))
        reopen_record(w)  # not moved again: kept
        assert w.reopens == 1
    counters = Counters()
    first, second = read_batches(rotated, counters), read_batches(path, counters)
    assert [b.packets for b in first] == [0, 0] and [b.packets for b in second] == [5]
    assert path.read_text().splitlines()[0] == '{"gcs_shared": 1}'  # the new file starts with its header
    assert counters.total() == 0


def dataclass_replace(batch: SharedBatch, **kw: Any) -> SharedBatch:
    return dataclasses.replace(batch, **kw)


def test_bad_lines_are_counted_with_file_line_and_problem_and_skipped(tmp_path: Path,
                                                                       caplog: pytest.LogCaptureFixture) -> None:
    good = batch_line(SharedBatch(T0, 1, (every_report()[0],))).decode().strip()
    pos = report_to_dict(every_report()[0])
    lines = [
        ('{"gcs_shared": 1}', None),
        (good, None),
        ('{"cycle_s": 1700000001.0, "packets": 2, "reports": [', "not JSON"),
        ("[1, 2]", "not a JSON object"),
        ('{"gcs_shared": 2}', "header"),
        ("", "empty"),
        (json.dumps({"cycle_s": T0, "packets": 1, "reports": [{**pos, "type": "Nope"}]}), "report type 'Nope'"),
        (json.dumps({"cycle_s": T0, "packets": 1, "reports": [{k: v for k, v in pos.items() if k != "lat_deg"}]}),
         "no 'lat_deg'"),
        (json.dumps({"cycle_s": T0, "packets": 1, "reports": [{**pos, "lat_deg": True}]}), "'lat_deg' is bool"),
        (json.dumps({"cycle_s": T0, "packets": 1, "reports": [{**pos, "source": "telepathy"}]}), "not a Source"),
        (json.dumps({"cycle_s": T0, "packets": 1, "reports": [{**pos, "extra": 1}]}), "unknown field 'extra'"),
        (json.dumps({"cycle_s": T0, "packets": -1, "reports": [pos]}), "'packets' = -1"),
        (json.dumps({"cycle_s": "soon", "packets": 1, "reports": [pos]}), "'cycle_s' is str"),
        (json.dumps({"cycle_s": T0, "packets": 1, "reports": []}), "not a list of reports"),
        (json.dumps({"cycle_s": T0, "packets": 1}), "fields"),
        ("[" * 100_000, "not JSON"),
        (good.replace('"packets":1', '"packets":9'), None),
    ]
    path = tmp_path / "bad.tlog.shared.jsonl"
    cut = good[: len(good) // 2]  # the last line cut short (a killed process)
    path.write_bytes(("\n".join(text for text, _ in lines) + "\n" + cut).encode() + b"\xff")
    counters = Counters(log_first=100)
    with caplog.at_level(logging.WARNING):
        got = read_batches(path, counters)
    assert [b.packets for b in got] == [1, 9]
    want = [(k + 1, what) for k, (_, what) in enumerate(lines) if what is not None]
    want.append((len(lines) + 1, "cut short"))
    assert counters[BAD_LINE] == len(want)
    messages = [r.getMessage() for r in caplog.records if BAD_LINE in r.getMessage()]
    assert len(messages) == len(want)
    for (line, what), message in zip(want, messages, strict=True):
        assert f"shared input {path} line {line}: " in message and what in message, (line, what, message)


# -- the pipeline: each batch just before its cycle ----------------------------------------------

CONFIG = f"""
[station]
lat_deg = {LAT0}
lon_deg = {LON0}
alt_m = 488.0
"""


class Views(Consumer):
    def __init__(self) -> None:
        self.views: list[CycleView] = []

    def on_cycle(self, view: CycleView) -> None:
        self.views.append(view)

    def cycles(self) -> list[tuple[float, tuple[str, ...]]]:
        return [(v.time_s, tuple(sorted(v.snapshot.ids))) for v in self.views if v.snapshot is not None]


def test_each_batch_is_ingested_just_before_its_cycle_even_when_one_advance_runs_several() -> None:
    batches = [SharedBatch(T0 + k, 0, (shared_pos(f"sys:{k}@B", T0 + k - 0.5, 100.0 * k),)) for k in (2, 3, 4, 6)]
    feed = iter(batches)
    views = Views()
    with Pipeline(load_config(CONFIG), Counters(), [views], shared_input=lambda: next(feed, None)) as pipe:
        pipe.monitor.ingest(shared_pos("icao:000001", T0 + 0.5, -500.0, ve=1.0))
        pipe.step(T0 + 0.6, None)  # schedules the first cycle: T0 + 1
        pipe.step(T0 + 7.5, None)  # one advance: the cycles at T0+1 ... T0+7
        pipe.finish()
    base = "icao:000001"
    assert views.cycles()[:7] == [
        (T0 + 1, (base,)), (T0 + 2, tuple(sorted((base, "sys:2@B")))),
        (T0 + 3, tuple(sorted((base, "sys:2@B", "sys:3@B")))),
        (T0 + 4, tuple(sorted((base, "sys:2@B", "sys:3@B", "sys:4@B")))),
        (T0 + 5, tuple(sorted((base, "sys:2@B", "sys:3@B", "sys:4@B")))),
        (T0 + 6, tuple(sorted((base, "sys:2@B", "sys:3@B", "sys:4@B", "sys:6@B")))),
        (T0 + 7, tuple(sorted((base, "sys:2@B", "sys:3@B", "sys:4@B", "sys:6@B"))))]


def test_a_batch_too_late_for_its_cycle_or_after_the_end_is_counted() -> None:
    batches = [SharedBatch(T0 + 3, 0, (shared_pos("sys:3@B", T0 + 2.5, 0.0),), "f line 2"),
               SharedBatch(T0 + 1, 0, (shared_pos("sys:1@B", T0 + 0.5, 0.0),), "f line 3"),  # out of order
               SharedBatch(T0 + 50, 0, (shared_pos("sys:5@B", T0 + 49, 0.0),), "f line 4"),
               SharedBatch(T0 + 51, 0, (shared_pos("sys:6@B", T0 + 50, 0.0),), "f line 5")]
    feed = iter(batches)
    counters = Counters()
    views = Views()
    with Pipeline(load_config(CONFIG), counters, [views], shared_input=lambda: next(feed, None)) as pipe:
        pipe.monitor.ingest(shared_pos("icao:000001", T0 + 0.5, -500.0))
        pipe.step(T0 + 0.6, None)
        pipe.step(T0 + 4.5, None)
        pipe.finish()
    assert counters["shared_playback_late"] == 1 and counters["shared_playback_unplayed"] == 2
    cycles = dict(views.cycles())
    assert "sys:1@B" in cycles[T0 + 3] and "sys:1@B" not in cycles[T0 + 2]  # with the batch before it, at T0+3


# -- live and replay in one process: a pipeline draining, recorded, replayed --------------------

MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
ADSB_FLAGS = mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE


def packet(msg: Any, t: float) -> LinkPacket:
    buf = bytes(msg.pack(MAV))
    return LinkPacket(t, "test", mavlink.MAVLink(None).decode(bytearray(buf)), buf)


def gpi(t: float, x_m: float) -> LinkPacket:
    return packet(MAV.global_position_int_encode(int((t - T0) * 1000), round(LAT0 * 1e7), round((LON0 + east_deg(x_m))
                                                  * 1e7), 538_000, 50_000, 0, 1000, 0, 9000), t)


def adsb(t: float, y_m: float) -> LinkPacket:
    return packet(MAV.adsb_vehicle_encode(0xABC123, round((LAT0 + y_m / M_PER_DEG_LAT) * 1e7), round(LON0 * 1e7), 1,
                                          538_000, 0, 0, 0, b"", 1, 1, ADSB_FLAGS, 1200), t)


class Other(Consumer):
    """Another station's reports, as ZenohSubscriber.drain gives them (scripted on the drain's calls)."""

    def __init__(self, script: Any) -> None:
        self.script = script
        self.calls = 0

    def on_cycle(self, view: CycleView) -> None:
        return None

    def drain(self, now_s: float) -> list[Report]:
        self.calls += 1
        out: list[Report] = self.script(self.calls, now_s)
        return out


def us(t: float) -> float:
    return round(t * 1e6) / 1e6  # a tlog time


def live_like(tmp: Path, with_ticks: bool = True) -> tuple[Path, list[dict[str, Any]], list[Any]]:
    """A "live" pipeline: packets (sys:1 east at 10 m/s; icao:ABC123 by ADS-B) and clock ticks, and another
    station's reports at its drains (B's sys:1 west at 10 m/s, its plan, icao:ABC123 seen there too, some
    at exactly a cycle's time, around a packet stamped there); the packets recorded as replay's --record does."""
    record = tmp / "live.tlog"
    out = io.StringIO()
    views = Views()

    def script(call: int, now_s: float) -> list[Report]:
        t = math.floor(now_s * 5) / 5  # B's latest sample
        r: list[Report] = [shared_pos("sys:1@B", t, 400.0 - 10.0 * (t - T0), ve=-10.0)] if call % 3 else []
        if call == 7:
            r.append(IntentReport("sys:1@B", now_s, "B", "sys:1@1", T0 + 2.0, 6.0, (180.0,) * 20, (10.0,) * 20))
        if call % 4 == 0:  # icao:ABC123 seen by B as well: the newer report wins, at equal times the first
            r.append(shared_pos("icao:ABC123", us(now_s), 0.0, y_m=-40.0 - call))
        return r

    other = Other(script)
    with TlogWriter(record) as tlog, SharedWriter(sidecar_path(record), Counters()) as side, \
            Pipeline(load_config(CONFIG), Counters(), [JsonLinesSink(out), views, other], recorder=tlog.write,
                     shared_record=side.write_batch) as pipe:
        for step in range(120):  # 24 s of packets at ~5 Hz, some stamped at exactly a cycle's time
            t = T0 + 0.2 * step + (0.0 if step % 5 == 0 else 0.013 * (step % 7))
            t = us(t)
            pipe.step(t, gpi(t, -400.0 + 10.0 * (t - T0)))
            if step % 5 == 0:
                pipe.step(t, adsb(t, 30.0))  # a second packet at exactly the cycle's time
            if with_ticks and step % 3 == 1:
                pipe.step(us(t + 0.05), None)  # the loop's clock ticks between packets
        pipe.finish()
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    return record, events, [(t, ids) for t, ids in views.cycles()] + [
        [v.snapshot.pos_m.tolist() for v in views.views if v.snapshot is not None]]


def replayed(record: Path, shared: Path | None) -> tuple[list[dict[str, Any]], list[Any], Counters]:
    out = io.StringIO()
    views = Views()
    counters = Counters()
    replay(record, load_config(CONFIG), counters, [JsonLinesSink(out), views], shared=shared)
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    return events, [(t, ids) for t, ids in views.cycles()] + [
        [v.snapshot.pos_m.tolist() for v in views.views if v.snapshot is not None]], counters


def test_a_recorded_pipeline_with_shared_input_replays_to_the_same_cycles_and_events(tmp_path: Path) -> None:
    record, live, live_cycles = live_like(tmp_path)
    side = sidecar_path(record)
    batches = read_batches(side, Counters())
    assert len(batches) > 30 and any(isinstance(r, IntentReport) for b in batches for r in b.reports)
    assert any(b.cycle_s is not None and b.packets > 0 and b.cycle_s == us(b.cycle_s) for b in batches)
    assert {"sys:1", "sys:1@B"} <= {e["a"] for e in live if e["event"] == "conflict"} | {
        e["b"] for e in live if e["event"] == "conflict"}
    events, cycles, counters = replayed(record, side)
    strip = [e for e in live if e["event"] != "summary"]
    assert [e for e in events if e["event"] != "summary"] == strip
    assert cycles == live_cycles  # every cycle's tracks and positions, exactly
    assert set(counters.as_dict()) <= {"stale_report"}
    # without the shared input the replay differs (the test can fail)
    events, cycles, _ = replayed(record, None)
    assert [e for e in events if e["event"] != "summary"] != strip and cycles != live_cycles


def test_the_order_among_packets_stamped_at_a_cycle_matters_and_is_kept(tmp_path: Path) -> None:
    """B's report of icao:ABC123 at exactly the time of an ADS-B packet of it: the first ingested wins.
    A batch drained just after that packet, before the same cycle, must be ingested after it in replay."""
    record, _, live_cycles = live_like(tmp_path)
    side = sidecar_path(record)
    batches = read_batches(side, Counters())
    # drop the packets count: every batch is then ingested at the first point its cycle is due
    blunt = tmp_path / "blunt.jsonl"
    blunt.write_text('{"gcs_shared": 1}\n' + "".join(
        batch_line(dataclass_replace(b, packets=0)).decode() for b in batches))
    _, cycles, _ = replayed(record, blunt)
    assert cycles != live_cycles
    _, cycles, _ = replayed(record, side)
    assert cycles == live_cycles


class RotateAt(Consumer):
    """At its ``n``-th view, moves the record and its sidecar aside and signals a re-open (logrotate)."""

    def __init__(self, n: int, record: Path, rotated: Path, reopen: threading.Event) -> None:
        self.n, self.record, self.rotated, self.reopen = n, record, rotated, reopen

    def on_cycle(self, view: CycleView) -> None:
        self.n -= 1
        if self.n == 0:
            self.record.rename(self.rotated)
            sidecar_path(self.record).rename(sidecar_path(self.rotated))
            self.reopen.set()


def test_a_replay_re_records_the_played_batches_and_rotates_them_with_its_record(tmp_path: Path) -> None:
    record, _, _ = live_like(tmp_path)
    again, rotated = tmp_path / "again.tlog", tmp_path / "again.1.tlog"
    reopen = threading.Event()
    counters = Counters()
    replay(record, load_config(CONFIG), counters, [RotateAt(8, again, rotated, reopen)], record=again,
           reopen=reopen, shared=sidecar_path(record))
    assert not reopen.is_set() and set(counters.as_dict()) <= {"stale_report"}
    first, second = read_batches(sidecar_path(rotated), counters), read_batches(sidecar_path(again), counters)
    assert first and second and sidecar_path(again).read_text().startswith('{"gcs_shared": 1}\n')
    key = [(b.cycle_s, b.packets, b.reports) for b in read_batches(sidecar_path(record), counters)]
    assert [(b.cycle_s, b.packets, b.reports) for b in first + second] == key  # each once, at the same keys
    assert rotated.read_bytes() + again.read_bytes() == record.read_bytes()
    assert counters[BAD_LINE] == 0


# -- the command line ----------------------------------------------------------------------------

def test_replay_plays_back_the_sidecar_by_default_and_then_opens_no_subscriber(tmp_path: Path) -> None:
    log = tmp_path / "x.tlog"
    log.write_bytes(b"")
    parser = cli.build_parser()
    config = load_config(CONFIG + '[zenoh]\nenabled = true\nstation = "A"\nshare_tracks = true\n'
                         'connect = ["tcp/127.0.0.1:9"]\n')

    def chosen(*extra: str) -> Path | None:
        return cli._shared_input(parser.parse_args(["replay", str(log), *extra]))

    def subscribers(args: argparse.Namespace, shared: Path | None) -> int:
        cons = cli._consumers(args, config, Counters(), subscribe=shared is None)
        return sum(isinstance(c, ZenohSubscriber) for c in cons)

    assert chosen() is None  # no sidecar: none (the subscriber as before, with share_tracks)
    args = parser.parse_args(["replay", str(log), "--json"])
    assert subscribers(args, chosen()) == 1
    sidecar_path(log).write_text('{"gcs_shared": 1}\n')
    assert chosen() == sidecar_path(log) and subscribers(args, chosen()) == 0
    assert chosen("--no-shared") is None
    other = tmp_path / "other.jsonl"
    other.write_text('{"gcs_shared": 1}\n')
    assert chosen("--shared", str(other)) == other
    with pytest.raises(cli.GcsError, match="no shared input file"):
        chosen("--shared", str(tmp_path / "missing.jsonl"))
    with pytest.raises(SystemExit):
        parser.parse_args(["replay", str(log), "--shared", str(other), "--no-shared"])


# -- a sharing station live, as real processes ------------------------------------------------------

STATION_A = """
[station]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[fleet]
sysids = [1]
[resolver]
step_s = 6.0
steps = 20
speeds_mps = [5.0, 10.0, 15.0]
separation_m = 120.0
iterations = 40
[resolution]
command = false
[zenoh]
enabled = true
station = "A"
connect = ["{endpoint}"]
share_tracks = true
"""


class StationB:
    """This test as station B: its sys:1 flying west at 10 m/s from x = +600 m (a track sample each
    0.2 s, on this machine's clock as a station's would be), and its published plan for it, west."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohConfig(enabled=True, station="B", connect=(endpoint,)))
        self.stop = threading.Event()
        self.t0 = time.time()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.puts = 0

    def __enter__(self) -> StationB:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(10)
        self.session.close()

    def _put(self, key: str, obj: dict[str, Any]) -> None:
        self.session.put(key, json.dumps(obj), encoding=zenoh.Encoding(ENCODING))
        self.puts += 1

    def _run(self) -> None:
        k = 0
        while not self.stop.wait(0.2):
            t = time.time()
            x = 600.0 - 10.0 * (t - self.t0)
            self._put("gcs/B/tracks/sys:1", {
                "event": "track", "time": t, "track": "sys:1", "source": "global_position_int", "callsign": None,
                "lat_deg": LAT0, "lon_deg": LON0 + east_deg(x), "alt_m": 538.0, "alt_kind": "msl", "east_m": x,
                "north_m": 0.0, "vel_north_mps": 0.0, "vel_east_mps": -10.0, "vs_mps": 0.0, "age_s": 0.0})
            if k % 5 == 0:  # B's plan, put again each second (a subscriber may have started since)
                self._put("gcs/B/plans/sys:1", {
                    "event": "plan", "time": t, "plan_id": "sys:1@1", "reason": "conflict", "start": self.t0 + 1.0,
                    "cluster": ["sys:1"], "intruders": [], "trigger": [], "step_s": 6.0, "algorithm": "aco",
                    "seed": 1, "feasible": True, "total_delay_m": 0.0, "objective": 0.0, "min_separation_m": 150.0,
                    "iterations_run": 1, "stop_reason": "iterations",
                    "uavs": [{"id": "sys:1", "delay_m": 0.0, "arrived_step": None, "path_m": [[600.0, 0.0]],
                              "speed_mps": [10.0] * 30, "heading_deg": [180.0] * 30, "course_deg": [270.0] * 30}]})
            k += 1


def gcs(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "adapters.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=ROOT, env={**os.environ, "GCS_LOG_LEVEL": "INFO"})


def events_of(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def alerts(events: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] != "summary"]


@pytest.mark.slow
def test_a_sharing_station_recorded_live_replays_to_its_live_events(tmp_path: Path) -> None:
    """Station A (`gcs run --record`, on its own simulator, sys:1 flying east) takes station B's sys:1
    (flying west at it) and B's plan through the router: its conflicts and plans name sys:1@B.  `gcs
    replay` of the record (the sidecar played back, no subscriber) prints exactly the live events;
    without the sidecar (`--no-shared`) it does not."""
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = tmp_path / "A.gcs.toml"
    config.write_text(STATION_A.format(endpoint=endpoint))
    record = tmp_path / "A.tlog"
    with simproc.router_process(port), StationB(endpoint) as b, \
            sim_process(scenario(tmp_path, "west", -600.0), "--tcp", "0", "--duration-s", "200") as (_, ready, _):
        live = gcs("run", "--json", "--config", str(config), "--connect", f"tcp:127.0.0.1:{ready['tcp']}",
                   "--duration-s", "16", "--record", str(record))
        assert live.returncode == 0, live.stderr[-3000:]
        # replayed while B still publishes: a subscriber would take B's samples again; there must be none
        res = gcs("replay", str(record), "--config", str(config), "--json")
        assert b.puts > 50
    assert res.returncode == 0, res.stderr[-3000:]
    live_events = alerts(events_of(live.stdout))
    conflicts = [e for e in live_events if e["event"] == "conflict"]
    assert conflicts and all((e["a"], e["b"]) in {("sys:1", "sys:1@B"), ("icao:A1B2C3", "sys:1@B"),
                                                  ("icao:A1B2C3", "sys:1")} for e in conflicts), conflicts
    assert ("sys:1", "sys:1@B") in {(e["a"], e["b"]) for e in conflicts}
    plans = [e for e in live_events if e["event"] == "plan"]
    assert plans and all(p["cluster"] == ["sys:1"] and "sys:1@B" in p["intruders"] for p in plans), plans
    assert any(p.get("intents") == ["sys:1@B"] for p in plans), plans  # B's plan, an IntentReport, recorded
    batches = read_batches(sidecar_path(record), Counters())
    kinds = {type(r).__name__ for bt in batches for r in bt.reports}
    assert kinds == {"PositionReport", "IntentReport"}
    assert "playing back the shared input recorded in" in res.stderr
    replayed_events = events_of(res.stdout)
    assert replayed_events[-1]["counters"].get(BAD_LINE, 0) == 0
    assert not any(k.startswith("shared_playback") for k in replayed_events[-1]["counters"])
    deadline_cut = [p for p in plans if p["stop_reason"] == "deadline"]
    live_cmp, replay_cmp = live_events, alerts(replayed_events)
    if deadline_cut:  # a live solve cut short by its wall-clock deadline is not reproducible
        cut = live_events.index(deadline_cut[0])
        assert cut > 0 and any(e["event"] == "conflict" for e in live_events[:cut])
        live_cmp, replay_cmp = live_cmp[:cut], replay_cmp[:cut]
    assert replay_cmp == live_cmp
    # without the shared input: only what came on the MAVLink link (the test can fail)
    bare = gcs("replay", str(record), "--config", str(config), "--json", "--no-shared", "--set", "zenoh.enabled=false")
    assert bare.returncode == 0, bare.stderr[-3000:]
    bare_events = alerts(events_of(bare.stdout))
    assert bare_events != live_cmp and not any("@B" in json.dumps(e) for e in bare_events)



@pytest.mark.slow
def test_a_sharing_station_rotated_on_sighup_replays_from_the_two_pieces_joined(tmp_path: Path) -> None:
    """logrotate's way, mid-run: move the tlog and its sidecar, send HUP.  Each goes on in a new file
    (the sidecar with its header); the two pieces of each joined replay to exactly the live events."""
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = tmp_path / "A.gcs.toml"
    config.write_text(STATION_A.format(endpoint=endpoint))
    record, rotated = tmp_path / "A.tlog", tmp_path / "A.1.tlog"
    side, side_rotated = sidecar_path(record), sidecar_path(rotated)
    with simproc.router_process(port), StationB(endpoint), \
            sim_process(scenario(tmp_path, "west", -600.0), "--tcp", "0", "--duration-s", "200") as (_, ready, _):
        proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "run", "--json", "--config", str(config),
                                 "--connect", f"tcp:127.0.0.1:{ready['tcp']}", "--duration-s", "16", "--record",
                                 str(record)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            deadline = time.monotonic() + 30
            while not (side.exists() and len(side.read_bytes().splitlines()) >= 6):  # a few batches flushed
                assert time.monotonic() < deadline and proc.poll() is None, "no shared input recorded"
                time.sleep(0.1)
            record.rename(rotated)
            side.rename(side_rotated)
            proc.send_signal(signal.SIGHUP)
            out, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    assert err.count("re-opened") == 2, err[-3000:]  # the tlog and its sidecar
    counters = Counters()
    first, second = read_batches(side_rotated, counters), read_batches(side, counters)
    assert first and second and side.read_text().startswith('{"gcs_shared": 1}\n') and counters.total() == 0
    whole = tmp_path / "whole.tlog"
    whole.write_bytes(rotated.read_bytes() + record.read_bytes())
    sidecar_path(whole).write_bytes(side_rotated.read_bytes() + side.read_bytes())
    res = gcs("replay", str(whole), "--config", str(config), "--json")
    assert res.returncode == 0, res.stderr[-3000:]
    live_events = alerts(events_of(out))
    assert any(e["event"] == "conflict" and e["b"] == "sys:1@B" for e in live_events)
    replayed_events = events_of(res.stdout)
    assert not any(k.startswith("shared_") for k in replayed_events[-1]["counters"]), replayed_events[-1]
    cut = next((k for k, e in enumerate(live_events) if e["event"] == "plan" and e["stop_reason"] == "deadline"),
               len(live_events))  # a live solve cut short by its wall-clock deadline is not reproducible
    assert cut > 0
    assert alerts(replayed_events)[:cut] == live_events[:cut]
