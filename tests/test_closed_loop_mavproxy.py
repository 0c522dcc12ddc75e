"""The closed loop behind MAVProxy: vehicle <-> ``mavproxy.py --master ... --out udp:127.0.0.1:P`` <-> gcs.

The simulator (a real process) serves the seed's Table 1 copters (the demo's scenario, four
ArduPilot-like vehicles flying AUTO) on one TCP port.  Its only client is a real MAVProxy
(``mavproxy`` on PyPI), headless (``--daemon --non-interactive``), which forwards everything
to ``udp:127.0.0.1:P``, where ``gcs run --connect udpin:127.0.0.1:P`` listens.  Telemetry
and commands therefore both pass through MAVProxy, which adds its own traffic: its stream
requests (REQUEST_DATA_STREAM, every 15 s of wall time, to every vehicle it has seen), its
parameter and mission downloads, its GET_HOME_POSITION requests, and the replies to all of
them, which it forwards to gcs.  MAVProxy and gcs share system id 255 (gcs is component 190,
MAVProxy 230).

A fifth ArduPilot vehicle, sys:5, outside the fleet, flies its own mission far from the
cluster, at a constant velocity for the whole run: gcs must never command it.  The referee is the simulator's truth, judged by
:mod:`sitl_fixtures.referee`.  One run serves every test of this module.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from sitl_fixtures import referee
from tests.closed_loop_harness import (
    TABLE1,
    TABLE1_CONFIG,
    TELEMETRY_COMMANDS,
    TELEMETRY_MESSAGES,
    Run,
    finish,
    gcs_run,
    judged,
    simulator,
)

pytestmark = pytest.mark.slow

D_HOR_M = 30.0  # detection.horizontal_separation_m of the demo config
FLEET = (1, 2, 3, 4)
OUTSIDER = 5
GCS_IDS = (255, 190)  # gcs's MAVLink source (adapters.links)
MAVPROXY_IDS = (255, 230)  # MAVProxy's defaults (--source-system, --source-component)
MAV_CMD_DO_SET_MODE = 176
GCS_SENDS = {"MAV_CMD_DO_SET_MODE", "MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_REQUEST_MESSAGE"}  # what gcs may ACK

OUTSIDER_VEHICLE = f"""
[[vehicle]]
sysid = {OUTSIDER}
mode = "AUTO"
start_m = [-500.0, 1000.0]
goal_m = [-500.0, 3000.0]
heading_seed_deg = 90.0
speed_mps = 2.0
alt_m = 60.0
"""


def mavproxy_exe() -> str:
    exe = Path(sys.executable).with_name("mavproxy.py")
    if not exe.exists():
        pytest.skip("mavproxy.py is not installed next to this interpreter (pip install MAVProxy)")
    return str(exe)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def mavproxy(master: str, out: str, state_dir: Path) -> Iterator[subprocess.Popen[bytes]]:
    """A headless MAVProxy from ``master`` to ``out``; stopped (its whole process group) on exit."""
    state_dir.mkdir(parents=True, exist_ok=True)
    log = (state_dir / "mavproxy.out").open("wb")
    proc = subprocess.Popen([sys.executable, mavproxy_exe(), f"--master={master}", f"--out={out}", "--daemon",
                             "--non-interactive", f"--state-basedir={state_dir}"],
                            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=state_dir,
                            start_new_session=True)
    try:
        yield proc
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        except ProcessLookupError:
            proc.wait()
        log.close()


def behind_mavproxy(tmp: Path) -> Run:
    scenario = tmp / "scenario.toml"
    scenario.write_text(TABLE1.read_text() + OUTSIDER_VEHICLE)
    truth_path = tmp / "truth.jsonl"
    port = free_udp_port()
    with simulator(scenario, truth_path, "--tcp", "0") as ready, \
            mavproxy(f"tcp:127.0.0.1:{ready['tcp']}", f"udp:127.0.0.1:{port}", tmp / "mavproxy"):
        proc = gcs_run([f"udpin:127.0.0.1:{port}"], TABLE1_CONFIG)
        events, err, code = finish(proc)
        time.sleep(1.0)  # let the simulator log the last hand-backs before it stops
    return judged(tmp, truth_path, events, err, code)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return behind_mavproxy(tmp_path_factory.mktemp("mavproxy"))


def sent_by(run: Run, ids: tuple[int, int], *, flight_only: bool = True) -> list[dict[str, Any]]:
    """Command-type messages the simulator received from source ``ids`` (without telemetry requests)."""
    return [e for e in run.truth.of_kind("received") if (e["src_system"], e["src_component"]) == ids
            and not (flight_only and (e["msg"] in TELEMETRY_MESSAGES or
                                      (e["msg"] == "COMMAND_LONG" and e["command"] in TELEMETRY_COMMANDS)))]


def tid(sysid: int) -> str:
    return f"sys:{sysid}"


def test_behind_mavproxy_the_fleet_is_kept_apart_arrives_and_is_handed_back(run: Run) -> None:
    assert run.returncode == 0, run.stderr[-3000:]
    worst = referee.min_separation(run.truth, ids=[tid(s) for s in (*FLEET, OUTSIDER)])
    assert worst is not None and worst.distance_m >= D_HOR_M, worst
    arrived = referee.arrivals(run.truth)
    assert {tid(s) for s in FLEET} <= set(arrived), arrived
    modes = referee.final_modes(run.truth)
    assert all(modes[tid(s)] == "AUTO" for s in (*FLEET, OUTSIDER)), modes
    assert {e["vehicle"]: e["mode"] for e in run.of("release")} == {tid(s): "AUTO" for s in FLEET}
    assert {e["vehicle"] for e in run.of("command", action="takeover")} == {tid(s) for s in FLEET}
    assert run.of("plan") and all(p["feasible"] for p in run.of("plan"))
    assert not run.of("alarm"), run.of("alarm")
    for s in FLEET:  # gcs's telemetry came through MAVProxy too: ACKs addressed to gcs were forwarded to it
        assert run.of("ack", vehicle=tid(s), command="MAV_CMD_DO_SET_MODE", result="ACCEPTED"), s


def test_commands_pass_through_mavproxy_to_the_fleet_only(run: Run) -> None:
    # The simulator's only link is its TCP port, and its only client MAVProxy: whatever gcs sent
    # and the vehicles received went through MAVProxy.
    assert {e["link"] for e in run.truth.of_kind("received")} == {"tcp"}
    ours = sent_by(run, GCS_IDS)
    for s in FLEET:
        mine = [c for c in ours if c["target_system"] == s]
        assert any(c["msg"] == "COMMAND_LONG" and c["command"] == MAV_CMD_DO_SET_MODE for c in mine), s
        assert any(c["msg"] == "SET_POSITION_TARGET_LOCAL_NED" for c in mine), s
    strangers = [c for c in ours if c["target_system"] not in FLEET]
    assert not strangers, strangers[:5]
    assert not [c for c in sent_by(run, GCS_IDS, flight_only=False) if c["target_system"] == 0], "a broadcast"


def test_mavproxy_adds_its_own_requests_but_flies_nothing(run: Run) -> None:
    # MAVProxy's stream requests reached the vehicles while gcs was watching them (so the run above
    # was judged with them in play) ...
    theirs = sent_by(run, MAVPROXY_IDS, flight_only=False)
    assert {c["target_system"] for c in theirs if c["msg"] == "REQUEST_DATA_STREAM"} >= set(FLEET), theirs[:5]
    # ... and none of MAVProxy's own messages changed a mode or flew a setpoint: gcs did all of that.
    assert not [c for c in theirs if c["msg"].startswith("SET_") or c.get("command") == MAV_CMD_DO_SET_MODE]
    assert not [e for e in run.truth.of_kind("mode") if e.get("by") not in ("scenario", "command")]


def test_gcs_reports_only_the_acks_of_its_own_commands(run: Run) -> None:
    asked = [c for c in sent_by(run, MAVPROXY_IDS, flight_only=False) if c["msg"] == "COMMAND_LONG"]
    if not asked:
        pytest.skip("MAVProxy sent no COMMAND_LONG in this run: nothing to tell apart")
    foreign = [e for e in run.of("ack") if e["command"] not in GCS_SENDS]
    assert not foreign, foreign[:5]
