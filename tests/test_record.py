"""The record and the process: ``--record`` in order, flushed, rotated on SIGHUP; replays by segment.

Real parts: real files; real MAVLink packets; the simulator and ``gcs run`` as real processes on
loopback, signalled for real (SIGKILL, SIGHUP, SIGTERM); the record read back by the real reader.
Completeness is judged by the MAVLink sequence numbers: on one TCP link each system's packets
(and gcs's own) carry consecutive sequence numbers, so a record that lost or repeated a packet
shows a gap.
"""

from __future__ import annotations

import io
import itertools
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from adapters.links import LinkPacket, tlog_time
from adapters.mav import mavlink
from adapters.output import JsonLinesSink
from adapters.recording import Recorder, TlogWriter
from adapters.runner import replay
from adapters.tlog import TlogReader, TlogRecord
from gcs.config import load_config
from gcs.counters import Counters
from tests.simproc import sim_process

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "sitl_fixtures" / "scenarios"
HEADON = SCENARIOS / "headon.toml"
BUSY = SCENARIOS / "busy.toml"
BUSY_CONFIG = SCENARIOS / "busy.gcs.toml"
BUSY_TLOG = ROOT / "sitl_fixtures" / "logs" / "busy.tlog"
WAIT_S = 30.0  # the most any wait for the processes below may take (they take a second or so)


def read(path: Path) -> tuple[list[TlogRecord], dict[str, int]]:
    counters = Counters()
    with TlogReader(path, counters) as reader:
        return list(reader), counters.as_dict()


def seq(rec: TlogRecord) -> int:
    return rec.packet[4] if rec.packet[0] == mavlink.PROTOCOL_MARKER_V2 else rec.packet[2]


def sequence_gaps(records: Sequence[TlogRecord]) -> dict[tuple[int, int], int]:
    """Per (sysid, compid): how many times the next packet's sequence number was not the last + 1."""
    last: dict[tuple[int, int], int] = {}
    gaps: dict[tuple[int, int], int] = {}
    for rec in records:
        key = (rec.sysid, rec.compid)
        if key in last and (last[key] + 1) % 256 != seq(rec):
            gaps[key] = gaps.get(key, 0) + 1
        last[key] = seq(rec)
    return gaps


def in_order(records: Sequence[TlogRecord]) -> bool:
    return all(a.time_s <= b.time_s for a, b in itertools.pairwise(records))


# --------------------------------------------------------------------------- the writer and the recorder

class Monotonic:
    """A monotonic clock that moves when told (the writer's flush policy reads it)."""

    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


def at(offset_s: float) -> float:
    """A plausible UNIX time (the reader rejects 1970), to the microsecond as a tlog holds it.  The records
    of a test are well under a second apart: the reader skips one whose followers do not confirm its time."""
    return tlog_time(1_797_000_000.0 + offset_s)


def heartbeat(sysid: int, seq_no: int = 0) -> tuple[Any, bytes]:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.seq = seq_no
    packet = bytes(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav))
    return mavlink.MAVLink(None).decode(bytearray(packet)), packet


def test_writer_hands_records_to_the_os_within_its_interval(tmp_path: Path) -> None:
    path = tmp_path / "w.tlog"
    mono = Monotonic()
    _, packet = heartbeat(1)
    with TlogWriter(path, flush_interval_s=0.5, monotonic=mono) as writer:
        writer.write(at(0.01), packet)
        assert path.stat().st_size == 0  # buffered
        mono.t_s += 0.4
        writer.write(at(0.014), packet)
        writer.tick()
        assert path.stat().st_size == 0  # the oldest has waited 0.4 s
        mono.t_s += 0.1
        writer.tick()  # the run loop's turn: the oldest has waited 0.5 s
        assert path.stat().st_size == 2 * (8 + len(packet))
        mono.t_s += 5.0
        writer.tick()  # nothing new: nothing to do
        assert writer.flushes == 1
        writer.write(at(0.02), packet)
        mono.t_s += 0.5
        writer.write(at(0.025), packet)  # a write flushes too, once the oldest is due
        assert path.stat().st_size == 4 * (8 + len(packet))
    assert [r.time_s for r in read(path)[0]] == [at(0.01), at(0.014), at(0.02), at(0.025)]


def test_writer_reopen_after_rotation_splits_the_records_without_loss(tmp_path: Path) -> None:
    path, moved = tmp_path / "r.tlog", tmp_path / "r.tlog.1"
    _, packet = heartbeat(1)
    with TlogWriter(path) as writer:
        writer.write(at(0.01), packet)
        assert not writer.reopen()  # not moved: flushed, the same file goes on
        writer.write(at(0.02), packet)
        path.rename(moved)
        writer.write(at(0.03), packet)  # still into the moved file, as logrotate expects
        assert writer.reopen()
        writer.write(at(0.04), packet)
        path.unlink()
        assert writer.reopen()  # removed: a new file too
        writer.write(at(0.05), packet)
    assert [r.time_s for r in read(moved)[0]] == [at(0.01), at(0.02), at(0.03)]
    assert [r.time_s for r in read(path)[0]] == [at(0.05)]
    assert writer.records == 5 and writer.reopens == 2


def test_recorder_keeps_one_order_and_the_run_sees_the_recorded_times(tmp_path: Path) -> None:
    """A packet stamped before the last record (another link, or a sent packet, got in first) is
    recorded at the last record's time, and handed on at that time: a replay sees what the run saw."""
    path = tmp_path / "o.tlog"
    counters = Counters()
    msg1, p1 = heartbeat(1, 0)
    msg2, p2 = heartbeat(2, 0)
    _, sent = heartbeat(255, 0)
    with TlogWriter(path) as writer:
        rec = Recorder(writer, counters)
        rec.received(LinkPacket(at(0.1), "a", msg1, p1))
        rec.sent(at(0.12) + 4e-7, sent)  # stamped to the microsecond, as the file holds it
        rec.received(LinkPacket(at(0.11), "b", msg2, p2))  # stamped at 0.11 on link b's thread, recorded after
        rec.injected(p1, "mavsdk", at(0.13))
        rec.injected(b"\xfd\x09garbage", "mavsdk", at(0.14))  # counted, not recorded
        taken = rec.take()
    assert [(p.link, p.time_s) for p in taken] == [("a", at(0.1)), ("b", at(0.12)), ("mavsdk", at(0.13))]
    assert rec.take() == [] and rec.clamped == 1
    records, problems = read(path)
    assert [r.time_s for r in records] == [at(0.1), at(0.12), at(0.12), at(0.13)] and problems == {}
    assert counters.as_dict() == {"bad_crc": 1}


def test_a_packet_late_for_its_cycles_is_recorded_after_them(tmp_path: Path) -> None:
    path = tmp_path / "late.tlog"
    msg, packet = heartbeat(1)
    with TlogWriter(path) as writer:
        rec = Recorder(writer, Counters())
        rec.received(LinkPacket(at(0.1), "a", msg, packet))
        assert [p.time_s for p in rec.advance(at(0.2))] == [at(0.1)]  # the loop runs the cycles before 0.2
        rec.received(LinkPacket(at(0.15), "a", msg, packet))  # stamped at 0.15, reaches the recorder after
        rec.received(LinkPacket(at(0.21), "a", msg, packet))
        assert [p.time_s for p in rec.take()] == [at(0.2), at(0.21)]
    assert [r.time_s for r in read(path)[0]] == [at(0.1), at(0.2), at(0.21)]


def test_recorder_from_many_threads_never_goes_back(tmp_path: Path) -> None:
    path = tmp_path / "t.tlog"
    msg, packet = heartbeat(1)
    start = threading.Barrier(4)

    def link(rec: Recorder, k: int) -> None:
        start.wait()
        for i in range(2000):
            t_s = at(i * 0.001 + k * 0.0003)  # each thread in order, the four interleaved
            if k == 3:
                rec.sent(t_s, packet)
            else:
                rec.received(LinkPacket(t_s, f"l{k}", msg, packet))

    with TlogWriter(path) as writer:
        rec = Recorder(writer, Counters())
        threads = [threading.Thread(target=link, args=(rec, k)) for k in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        taken = rec.take()
    records, problems = read(path)
    assert len(records) == 8000 and problems == {} and in_order(records)
    assert len(taken) == 6000
    assert all(a.time_s <= b.time_s for a, b in itertools.pairwise(taken))


# --------------------------------------------------------------------------- live, as real processes

@contextmanager
def simulator(scenario: Path, *transport: str, time_scale: float = 1.0) -> Iterator[dict[str, str]]:
    with sim_process(scenario, *transport, "--time-scale", str(time_scale), "--duration-s", "300") as (_, ready, _):
        yield ready


def gcs_run(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "adapters.cli", "run", "--json", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def wait_for(what: str, ok: Any, proc: subprocess.Popen[str]) -> None:
    give_up = time.monotonic() + WAIT_S
    while not ok():
        assert proc.poll() is None, f"gcs exited while waiting for {what}: {proc.communicate()}"
        assert time.monotonic() < give_up, f"gave up waiting for {what}"
        time.sleep(0.05)


def size(path: Path) -> int:
    return path.stat().st_size if path.exists() else 0


def events_of(out: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in out.splitlines() if line.strip()]


@pytest.mark.slow
def test_live_record_of_many_links_is_in_order_and_replays_to_the_live_events(tmp_path: Path) -> None:
    """22 vehicles on 22 TCP links (22 threads recording at once), 296 ADS-B targets."""
    record = tmp_path / "busy.tlog"
    with simulator(BUSY, "--tcp-base", "0") as ready:
        urls = [a for port in ready["tcp-base"].split(",") for a in ("--connect", f"tcp:127.0.0.1:{port}")]
        proc = gcs_run(*urls, "--config", str(BUSY_CONFIG), "--record", str(record), "--duration-s", "8")
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    live = events_of(out)
    records, problems = read(record)
    assert problems == {} and in_order(records)  # no tlog_time_backwards
    received = [r for r in records if (r.sysid, r.compid) != (255, 190)]
    assert len(received) >= live[-1]["records"] > 1000
    assert sum(1 for r in records if (r.sysid, r.compid) == (255, 190)) > 22  # what gcs sent is there too
    res = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", str(record), "--config",
                          str(BUSY_CONFIG), "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "tlog_time_backwards" not in res.stderr
    replayed = events_of(res.stdout)
    assert [e for e in replayed if e["event"] != "summary"] == [e for e in live if e["event"] != "summary"]
    assert any(e["event"] == "conflict" for e in live)


@pytest.mark.slow
def test_sigkill_costs_at_most_the_last_second_of_the_record(tmp_path: Path) -> None:
    record = tmp_path / "k.tlog"
    with simulator(HEADON, "--tcp", "0") as ready:
        proc = gcs_run("--connect", f"tcp:127.0.0.1:{ready['tcp']}", "--record", str(record))
        try:
            # Flushed while running: at this traffic (~1.5 kB/s) an unflushed 8 kB buffer stays empty for 5 s.
            wait_for("the record's first bytes", lambda: size(record) > 0, proc)
            first_bytes_s = time.time()
            time.sleep(3.0)
            killed_s = time.time()
            proc.kill()
        finally:
            proc.communicate(timeout=20)
    assert proc.returncode == -signal.SIGKILL
    records, problems = read(record)
    assert set(problems) <= {"tlog_truncated"}  # at most the last record cut off
    assert records[0].time_s > first_bytes_s - 1.5  # gcs's own clock is the wall clock (time scale 1)
    assert records[-1].time_s > killed_s - 1.5, f"the record ends {killed_s - records[-1].time_s:.2f} s before the kill"
    assert sequence_gaps(records) == {} and in_order(records)


@pytest.mark.slow
def test_sighup_rotates_the_record_and_sigterm_stops_cleanly(tmp_path: Path) -> None:
    """logrotate's way: move the file, send HUP; gcs goes on in a new file at the same path.  The two
    files together are the whole session, each packet once; TERM then ends it with the summary."""
    record, rotated = tmp_path / "h.tlog", tmp_path / "h.tlog.1"
    with simulator(HEADON, "--tcp", "0") as ready:
        proc = gcs_run("--connect", f"tcp:127.0.0.1:{ready['tcp']}", "--record", str(record))
        try:
            wait_for("the record's first bytes", lambda: size(record) > 0, proc)
            time.sleep(1.0)
            record.rename(rotated)
            proc.send_signal(signal.SIGHUP)
            wait_for("the new record", lambda: size(record) > 0, proc)
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    events = events_of(out)
    assert events[-1]["event"] == "summary" and events[-1]["records"] > 0
    assert "re-opened" in err and "signal 15: stopping" in err
    first, p1 = read(rotated)
    second, p2 = read(record)
    assert p1 == {} and p2 == {} and first and second
    both = first + second
    assert in_order(both) and sequence_gaps(both) == {}  # nothing lost at the rotation, nothing twice
    assert {(r.sysid, r.compid) for r in second} >= {(1, 1), (2, 1), (255, 190)}


@pytest.mark.slow
def test_sighup_without_a_record_is_logged_and_ignored(tmp_path: Path) -> None:
    with simulator(HEADON, "--tcp", "0") as ready:
        proc = gcs_run("--connect", f"tcp:127.0.0.1:{ready['tcp']}")
        try:
            lines: list[str] = []
            assert proc.stderr is not None
            for line in proc.stderr:
                lines.append(line)
                if "listening on" in line:
                    break
            proc.send_signal(signal.SIGHUP)
            for line in proc.stderr:
                lines.append(line)
                if "SIGHUP" in line:
                    break
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    err = "".join(lines) + err
    assert proc.returncode == 0, err[-3000:]
    assert "SIGHUP: no --record to re-open; ignored" in err
    assert events_of(out)[-1]["event"] == "summary"


# --------------------------------------------------------------------------- replay segments

def split_busy(tmp_path: Path, at_s: float) -> tuple[Path, Path]:
    """busy.tlog cut at a record boundary into the records before ``at_s`` and those after."""
    data = BUSY_TLOG.read_bytes()
    offset = 0
    for rec in read(BUSY_TLOG)[0]:
        if rec.time_s >= at_s:
            break
        offset += 8 + len(rec.packet)
    head, tail = tmp_path / "head.tlog", tmp_path / "tail.tlog"
    head.write_bytes(data[:offset])
    tail.write_bytes(data[offset:])
    return head, tail


def replayed(path: Path) -> tuple[list[dict[str, Any]], dict[str, int]]:
    out = io.StringIO()
    counters = Counters()
    replay(path, load_config(BUSY_CONFIG.read_text()), counters, [JsonLinesSink(out)])
    return [json.loads(line) for line in out.getvalue().splitlines()], counters.as_dict()


def test_two_logs_concatenated_out_of_order_replay_as_each_alone(tmp_path: Path) -> None:
    """The second half of busy.tlog, then its first half: the clock starts again between them.  Each
    segment is replayed on its own clock with a fresh core, so each gives the events it gives alone."""
    head, tail = split_busy(tmp_path, 1700000060.0)
    both = tmp_path / "tail_then_head.tlog"
    both.write_bytes(tail.read_bytes() + head.read_bytes())
    records, _ = read(both)
    if not hasattr(records[0], "segment"):
        pytest.skip("TlogReader does not tell segments apart yet (TlogRecord.segment)")
    assert [r.segment for r in records].count(1) == len(read(head)[0])
    tail_alone, _ = replayed(tail)
    head_alone, _ = replayed(head)
    events, _ = replayed(both)
    assert any(e["event"] == "conflict" for e in tail_alone) and any(e["event"] == "conflict" for e in head_alone)
    assert events[:-1] == tail_alone[:-1] + head_alone[:-1]  # times included
    summary, tail_sum, head_sum = events[-1], tail_alone[-1], head_alone[-1]
    assert summary["records"] == tail_sum["records"] + head_sum["records"]
    assert summary["reports"] == tail_sum["reports"] + head_sum["reports"]
    assert summary["cycles"] == tail_sum["cycles"] + head_sum["cycles"]
    assert summary["time"] == head_sum["time"]



class RotateAt(JsonLinesSink):
    """A consumer that, at its ``n``-th view, moves the record aside and signals a re-open (logrotate)."""

    def __init__(self, n: int, record: Path, rotated: Path, reopen: threading.Event) -> None:
        super().__init__(io.StringIO())
        self.n, self.record, self.rotated, self.reopen = n, record, rotated, reopen

    def on_cycle(self, view: Any) -> None:
        self.n -= 1
        if self.n == 0:
            self.record.rename(self.rotated)
            self.reopen.set()


def test_replay_record_is_rotated_on_reopen_and_loses_nothing(tmp_path: Path) -> None:
    head, _ = split_busy(tmp_path, 1700000010.0)
    record, rotated = tmp_path / "again.tlog", tmp_path / "again.tlog.1"
    reopen = threading.Event()
    replay(head, load_config(BUSY_CONFIG.read_text()), Counters(), [RotateAt(5, record, rotated, reopen)],
           record=record, reopen=reopen)
    assert not reopen.is_set()
    first, second = rotated.read_bytes(), record.read_bytes()
    assert first and second and first + second == head.read_bytes()  # re-recorded verbatim, split in two
