"""The daemon live: the fixture simulator as its own process, `gcs run` as another, real loopback sockets.

Nothing here is faked: the simulator speaks MAVLink like ArduPilot SITL (it streams nothing until
gcs asks with SET_MESSAGE_INTERVAL), gcs connects over TCP or UDP, and we read its JSON lines.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from adapters.mav import mavlink
from adapters.tlog import TlogReader
from gcs.counters import Counters
from sitl_fixtures.scenario import load_scenario
from sitl_fixtures.truth import scenario_truth
from tests.simproc import sim_process

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
HEADON = ROOT / "sitl_fixtures" / "scenarios" / "headon.toml"


@contextmanager
def simulator(*transport: str) -> Iterator[dict[str, str]]:
    with sim_process(HEADON, *transport, "--duration-s", "120") as (_, ready, _):
        yield ready


def gcs_run(*args: str, duration_s: float = 8.0) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "adapters.cli", "run", "--json", "--duration-s",
                             str(duration_s), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)


def finish(proc: subprocess.Popen[str]) -> tuple[list[dict[str, Any]], str]:
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    return [json.loads(line) for line in out.splitlines()], err


def check_headon(events: list[dict[str, Any]], start_unix_s: float) -> None:
    """The head-on pair is alerted and confirmed with the true entry time; the distant target is not."""
    tracks = {e["track"] for e in events if e["event"] == "track_new"}
    assert tracks == {"sys:1", "sys:2", "icao:A1B2C3"}
    conflicts = [e for e in events if e["event"] == "conflict"]
    assert conflicts and {(e["a"], e["b"]) for e in conflicts} == {("sys:1", "sys:2")}
    assert any(e["confirmed"] for e in conflicts)
    truth = scenario_truth(load_scenario(HEADON), 100.0, 30.0, start_unix_s=start_unix_s)
    (true,) = json.loads(truth.to_json())["conflicts"]
    first = conflicts[0]
    # Physics, not speed: the prediction from live reports lands on the true entry time (a loaded
    # machine delays receipt by milliseconds, which moves the positions, not the prediction).
    assert abs(first["time"] + first["t_in_s"] - true["t_in_unix_s"]) < 0.3
    assert events[-1]["event"] == "summary" and events[-1]["reports"] > 0


def test_tcp_live_run_records_a_replayable_log(tmp_path: Path) -> None:
    rec = tmp_path / "live.tlog"
    with simulator("--tcp", "0") as ready:
        events, err = finish(gcs_run("--connect", f"tcp:127.0.0.1:{ready['tcp']}", "--record", str(rec)))
    check_headon(events, float(ready["start_unix_s"]))
    assert "SET_MESSAGE_INTERVAL" in err or "asking vehicle" in err
    # The recording holds what was received and what gcs sent (its heartbeats and stream requests).
    res = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", str(rec), "--json"], capture_output=True,
                         text=True, cwd=ROOT, timeout=60)
    assert res.returncode == 0, res.stderr
    replayed = [json.loads(line) for line in res.stdout.splitlines()]
    assert {(e["a"], e["b"]) for e in replayed if e["event"] == "conflict"} == {("sys:1", "sys:2")}
    with TlogReader(rec, Counters()) as reader:
        kinds = {(r.sysid, r.msgid) for r in reader}
    assert (255, mavlink.MAVLINK_MSG_ID_HEARTBEAT) in kinds  # gcs's own heartbeat, sent and recorded
    assert (255, mavlink.MAVLINK_MSG_ID_COMMAND_LONG) in kinds  # the stream request
    assert (1, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) in kinds


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_udp_live_run_survives_garbage_and_bad_crc_on_the_link() -> None:
    port = free_udp_port()
    proc = gcs_run("--connect", f"udpin:127.0.0.1:{port}")
    with simulator("--udpout", f"127.0.0.1:{port}") as ready:
        # Meanwhile a broken radio sprays the same port: random bytes, and a valid packet with its CRC broken.
        mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        good = bytearray(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav))
        bad = bytearray(good)
        bad[-1] ^= 0xFF
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(20):
                s.sendto(bytes(range(i, i + 40)), ("127.0.0.1", port))
                s.sendto(bytes(bad), ("127.0.0.1", port))
                time.sleep(0.05)
        events, err = finish(proc)
    check_headon(events, float(ready["start_unix_s"]))
    counters = events[-1]["counters"]
    assert counters.get("bad_crc", 0) + counters.get("link_garbage", 0) > 0, counters
    assert re.search(r"bad_crc|garbage", err)


def test_live_fleet_conflict_is_planned() -> None:
    """With both vehicles in the fleet, the confirmed head-on yields a conflict-free plan (live deadline)."""
    with simulator("--tcp", "0") as ready:
        events, err = finish(gcs_run("--connect", f"tcp:127.0.0.1:{ready['tcp']}", "--set", "fleet.sysids=1,2"))
    check_headon(events, float(ready["start_unix_s"]))
    plans = [e for e in events if e["event"] == "plan"]
    assert plans, err
    p = plans[0]
    assert p["cluster"] == ["sys:1", "sys:2"] and p["feasible"] and p["min_separation_m"] > 120.0
    assert "icao:A1B2C3" not in p["intruders"]  # 8 km away and 500 m above: no constraint
    confirmed = next(e for e in events if e["event"] == "conflict" and e["confirmed"])
    assert p["time"] == confirmed["time"]


def test_two_links_at_once_one_dead() -> None:
    """A TCP link to nothing (refused, retried with backoff) does not hold up a live one."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]  # bound but not listening: connections are refused
        with simulator("--tcp", "0") as ready:
            events, err = finish(gcs_run("--connect", f"tcp:127.0.0.1:{dead}",
                                         "--connect", f"tcp:127.0.0.1:{ready['tcp']}"))
    check_headon(events, float(ready["start_unix_s"]))
    assert str(dead) in err
