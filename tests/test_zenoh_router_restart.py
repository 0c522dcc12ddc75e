"""The router killed mid-run and restarted on the same port: the daemon never stalls, alerts resume.

``gcs replay --speed 10 --json`` of a log whose events never pause (a pair of vehicles on a
collision course every 2 s of log time: tracks appear, conflict, time out) publishes through
``gcs router``, each in its own process.  The test kills the router (SIGKILL), waits for the
daemon's stdout to go on printing events while there is no router (a daemon blocked on Zenoh
would print nothing more, and the wait would fail), restarts the router on the same port and
checks: the daemon's events are exactly those of the same replay without Zenoh, every cycle
included; the publisher counted what it could not publish (no router, state samples dropped);
and a subscriber that was there all along receives, from its first event after the restart,
every event the daemon printed, in order, to the summary.  No timing in the assertions.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from adapters.mav import mavlink
from adapters.output import JsonLinesSink
from adapters.recording import TlogWriter
from adapters.runner import replay
from adapters.zenoh_session import open_session
from gcs.config import ZenohConfig, load_config
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from tests import simproc
from tests.test_zenoh import Collector

ROOT = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000.0
CONFIG = """[station]
lat_deg = 30.0
lon_deg = 120.0
alt_m = 10.0

[detection]
horizontal_separation_m = 1000.0
vertical_separation_m = 100.0
lookahead_s = 120.0
max_horizontal_speed_mps = 80.0
cycle_s = 1.0
confirm_cycles = 2
track_timeout_s = 3.0
"""


def encounter_log(path: Path, pairs: int = 100, every_s: float = 2.0) -> None:
    """Pair j: sysids 2j+1 and 2j+2, 2 km apart head-on at 50 m/s each, reporting at 1 Hz for 4 s
    from ``T0 + j * every_s``, then silent (lost after the track timeout); pairs 6 km apart."""
    frame = LocalFrame(30.0, 120.0, 10.0)
    records: list[tuple[float, bytes]] = []
    for j in range(pairs):
        north_m = 6000.0 * (j % 6) - 15000.0
        for side, (east0_m, ve_mps) in enumerate(((-1000.0, 50.0), (1000.0, -50.0))):
            mav = mavlink.MAVLink(None, srcSystem=2 * j + 1 + side, srcComponent=1)
            for k in range(4):
                t_s = T0 + j * every_s + k + 0.1 * side
                lat, lon = frame.geodetic_at_altitude(east0_m + ve_mps * (t_s - T0 - j * every_s), north_m, 500.0)
                msg = mav.global_position_int_encode(int((t_s - T0) * 1000), round(float(lat) * 1e7),
                                                     round(float(lon) * 1e7), 500_000, 490_000, 0,
                                                     int(ve_mps * 100), 0, 0xFFFF)
                records.append((t_s, bytes(msg.pack(mav))))
    writer = TlogWriter(path).start()
    try:
        for t_s, packet in sorted(records):
            writer.write(t_s, packet)
    finally:
        writer.stop()


class Lines:
    """A process's stdout lines, read on a thread."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self.lock = threading.Lock()
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _read(self, f: io.TextIOBase) -> None:
        for line in f:
            with self.lock:
                self.lines.append(line)

    def __len__(self) -> int:
        with self.lock:
            return len(self.lines)

    def join(self) -> list[dict[str, Any]]:
        self._thread.join(30)
        return [json.loads(line) for line in self.lines]


def wait_for(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.mark.slow
def test_router_killed_mid_run_the_daemon_never_stalls_and_alerts_resume(tmp_path: Path) -> None:
    log, cfg = tmp_path / "encounters.tlog", tmp_path / "gcs.toml"
    encounter_log(log)
    cfg.write_text(CONFIG)
    reference = io.StringIO()
    replay(log, load_config(CONFIG), Counters(), [JsonLinesSink(reference)])
    want = [json.loads(line) for line in reference.getvalue().splitlines()]
    assert sum(e["event"] == "conflict" for e in want) >= 150 and want[-1]["cycles"] >= 200

    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    coll = Collector()
    router = simproc.start_router(port)
    daemon: subprocess.Popen[str] | None = None
    try:
        session = open_session(ZenohConfig(connect=(endpoint,)))
        try:
            sub = session.declare_subscriber("gcs/rr/events", coll)
            try:
                time.sleep(0.3)
                daemon = subprocess.Popen(
                    [sys.executable, "-m", "adapters.cli", "replay", str(log), "--config", str(cfg), "--speed", "10",
                     "--json", "--set", "zenoh.enabled=true", "--set", f'zenoh.connect=["{endpoint}"]',
                     "--set", "zenoh.station=rr", "--set", "zenoh.state_queue=20"],
                    cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                out = Lines(daemon)
                wait_for(lambda: len(coll.samples) >= 5, 30, "the first events on Zenoh")
                router.send_signal(signal.SIGKILL)
                router.wait()
                printed_at_kill = len(out)
                # the daemon goes on while no router is there: 30 more events on its stdout
                wait_for(lambda: len(out) >= printed_at_kill + 30, 30, "events on stdout with the router down")
                assert daemon.poll() is None, "the replay ended before the router came back"
                with coll.lock:
                    received_before = len(coll.samples)
                printed_at_restart = len(out)
                router = simproc.start_router(port)
                assert daemon.wait(120) == 0, daemon.stderr.read() if daemon.stderr else ""
                got = out.join()
                wait_for(lambda: any(json.loads(p)["event"] == "summary" for _, _, p, _ in coll.samples), 30,
                         "the summary on Zenoh after the restart")
            finally:
                sub.undeclare()
        finally:
            session.close()
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        router.terminate()
        router.wait(10)

    # Never stalled: the same events, cycle for cycle, as without Zenoh (the summary adds its counters).
    summary = got[-1]
    assert summary["event"] == "summary" and got[:-1] == want[:-1]
    assert {k: v for k, v in summary.items() if k != "counters"} == {k: v for k, v in want[-1].items()
                                                                      if k != "counters"}
    assert printed_at_restart - printed_at_kill >= 30  # printed with no router anywhere
    # What could not be published was counted, not waited for.
    assert summary["counters"]["zenoh_no_router"] >= 1
    assert summary["counters"]["zenoh_state_dropped"] >= 1
    # Alerts resume: from its first event after the restart, the subscriber has every one, in order.
    received = [json.loads(p) for _, _, p, _ in coll.samples]
    after = received[received_before:]
    assert after and after[-1] == summary
    first = got.index(after[0])
    assert after == got[first:]
    assert any(e["event"] == "conflict" for e in after)
    assert in_order(received, got)  # and before: never twice, never out of order (a put in flight may be lost)


def in_order(sub: list[dict[str, Any]], seq: list[dict[str, Any]]) -> bool:
    """Whether ``sub`` is a subsequence of ``seq``."""
    it = iter(seq)
    return all(any(x == y for y in it) for x in sub)
