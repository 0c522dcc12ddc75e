"""The closed loop with mixed autopilots: 2 ArduPilot-like and 2 PX4-like copters, the PX4 pair through MAVSDK.

The seed's Table 1 scaled to copters (the demo's scenario), with sys:2 and sys:4 PX4 vehicles
flying MISSION.  The simulator (a real process) serves every vehicle's telemetry on one TCP
link and each PX4 vehicle's MAVSDK link PX4-SITL style (``--mavsdk-udp-base``: the k-th PX4
vehicle sends to BASE + k).  ``gcs run`` (a real process) commands sys:1 and sys:3 with
pymavlink on the TCP link and sys:2 and sys:4 through real MAVSDK (``fleet.px4_connections``).

A fifth PX4 vehicle, sys:5, outside the fleet, flies its own mission far from the cluster, at a
constant velocity for the whole run (a vehicle that stopped mid-run would be an intruder off its
predicted course: that replans, and hits a race in the core; see the bug report of this test).
Its MAVSDK link is listed in ``px4_connections`` too (as a site config would list every PX4
SITL instance), so the uplink's gate hears it and must keep MAVSDK from ever talking to it.

The referee is the simulator's truth, judged by :mod:`sitl_fixtures.referee`: separations in
continuous time, arrivals, final modes, and every command-type message the simulator received
(with its link and source).  One run serves every test of this module.
"""

from __future__ import annotations

import re
import socket
import time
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
ARDUPILOT, PX4 = (1, 3), (2, 4)
FLEET = (1, 2, 3, 4)
OUTSIDER = 5  # a PX4 vehicle outside the fleet, on a MAVSDK port the uplink listens on
MAVSDK_SYSID = 245  # MAVSDK's own system id (ComponentType.GROUND_STATION)
GCS_SYSID = 255

OUTSIDER_VEHICLE = f"""
[[vehicle]]
sysid = {OUTSIDER}
autopilot = "px4"
mode = "MISSION"
start_m = [-500.0, 1000.0]
goal_m = [-500.0, 3000.0]
heading_seed_deg = 90.0
speed_mps = 2.0
alt_m = 60.0
"""


def as_px4(text: str, sysid: int) -> str:
    """The scenario ``text`` with vehicle ``sysid`` a PX4 vehicle flying MISSION instead of an ArduPilot one in AUTO.

    (The harness's ``with_keys`` adds keys; this one has to replace ``mode``: TOML refuses a key twice.)
    """
    out, n = re.subn(rf'(\[\[vehicle\]\]\nsysid = {sysid}\n)mode = "AUTO"\n',
                     r'\g<1>autopilot = "px4"\nmode = "MISSION"\n', text)
    assert n == 1, f"no AUTO vehicle {sysid} in the scenario"
    return out


def free_udp_ports(count: int) -> int:
    """A base port such that ``base .. base + count - 1`` are free UDP ports on loopback (probed, then closed)."""
    for _ in range(50):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        base = probe.getsockname()[1]
        held = [probe]
        try:
            for k in range(1, count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                held.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
    raise AssertionError(f"no {count} consecutive free UDP ports")


def mixed_run(tmp: Path) -> Run:
    scenario = tmp / "scenario.toml"
    text = TABLE1.read_text()
    for sysid in PX4:
        text = as_px4(text, sysid)
    scenario.write_text(text + OUTSIDER_VEHICLE)
    truth_path = tmp / "truth.jsonl"
    base = free_udp_ports(3)
    with simulator(scenario, truth_path, "--tcp", "0", "--mavsdk-udp-base", f"127.0.0.1:{base}") as ready:
        # READY's mavsdk=HOST:P0@L0,P1@L1,P2@L2: PX4 vehicle k (sys:2, sys:4, sys:5) sends to P_k
        ports = [int(pair.split("@")[0]) for pair in ready["mavsdk"].split(":", 1)[1].split(",")]
        assert ports == [base, base + 1, base + 2], ready
        urls = ",".join(f"udpin://127.0.0.1:{p}" for p in ports)
        proc = gcs_run([f"tcp:127.0.0.1:{ready['tcp']}"], TABLE1_CONFIG, "--set", f"fleet.px4_connections={urls}")
        events, err, code = finish(proc)
        time.sleep(1.0)  # let the simulator log the last hand-backs before it stops
    return judged(tmp, truth_path, events, err, code)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return mixed_run(tmp_path_factory.mktemp("mixed"))


def received(run: Run) -> list[dict[str, Any]]:
    """Every command-type message the simulator received that is not a telemetry request (any source, any link)."""
    return [e for e in run.truth.of_kind("received") if e.get("msg") not in TELEMETRY_MESSAGES
            and not (e.get("msg") == "COMMAND_LONG" and e.get("command") in TELEMETRY_COMMANDS)]


def tid(sysid: int) -> str:
    return f"sys:{sysid}"


def test_mixed_fleet_is_kept_apart_arrives_and_is_handed_back(run: Run) -> None:
    assert run.returncode == 0, run.stderr[-3000:]
    worst = referee.min_separation(run.truth, ids=[tid(s) for s in (*FLEET, OUTSIDER)])
    assert worst is not None and worst.distance_m >= D_HOR_M, worst
    arrived = referee.arrivals(run.truth)
    assert {tid(s) for s in FLEET} <= set(arrived), arrived
    modes = referee.final_modes(run.truth)
    assert {s: modes[tid(s)] for s in (*FLEET, OUTSIDER)} == {1: "AUTO", 2: "MISSION", 3: "AUTO", 4: "MISSION",
                                                            5: "MISSION"}, modes
    releases = {e["vehicle"]: e["mode"] for e in run.of("release")}
    assert releases == {"sys:1": "AUTO", "sys:2": "MISSION", "sys:3": "AUTO", "sys:4": "MISSION"}, releases
    assert run.of("plan") and all(p["feasible"] for p in run.of("plan"))
    assert not run.of("alarm"), run.of("alarm")


def test_each_autopilot_is_flown_in_its_own_guided_mode(run: Run) -> None:
    # Who changed which mode, from the truth: gcs took the ArduPilot pair to GUIDED and the PX4 pair to
    # OFFBOARD, and handed each back by command; no PX4 setpoint-loss failsafe ever fired.
    by_command: dict[str, list[str]] = {}
    for e in run.truth.of_kind("mode"):
        assert e.get("by") in ("scenario", "command"), e
        if e["by"] == "command":
            by_command.setdefault(e["id"], []).append(e["mode"])
    for s in ARDUPILOT:
        assert "GUIDED" in by_command[tid(s)] and by_command[tid(s)][-1] == "AUTO", by_command
    for s in PX4:
        assert "OFFBOARD" in by_command[tid(s)] and by_command[tid(s)][-1] == "MISSION", by_command
    assert tid(OUTSIDER) not in by_command, by_command
    takeovers = {e["vehicle"]: e["mode"] for e in run.of("command", action="takeover")}
    assert takeovers == {"sys:1": "GUIDED", "sys:2": "OFFBOARD", "sys:3": "GUIDED", "sys:4": "OFFBOARD"}, takeovers


def test_the_px4_pair_is_commanded_through_mavsdk_only_and_the_outsider_never(run: Run) -> None:
    cmds = received(run)
    for s in FLEET:
        mine = [c for c in cmds if c["target_system"] == s]
        assert any(c["msg"] == "SET_POSITION_TARGET_LOCAL_NED" for c in mine), s
        assert any(c["msg"] == "COMMAND_LONG" and c["command"] == 176 for c in mine), s  # DO_SET_MODE
        if s in PX4:  # MAVSDK, on the vehicle's own MAVSDK link; the ArduPilot uplink left it alone
            assert {(c["link"], c["src_system"]) for c in mine} == {("mavsdk", MAVSDK_SYSID)}, mine[:5]
        else:
            assert {(c["link"], c["src_system"]) for c in mine} == {("tcp", GCS_SYSID)}, mine[:5]
    strangers = [c for c in cmds if c["target_system"] not in FLEET]
    assert not strangers, strangers[:5]
    # Not even MAVSDK's discovery requests or heartbeats went to the outsider: its MAVSDK link heard nothing.
    to_outsider = [e for e in run.truth.of_kind("received") if e["target_system"] == OUTSIDER and e["link"] == "mavsdk"]
    assert not to_outsider, to_outsider[:5]
    # ... although the gate did hear it (so this test can fail): its frames were counted and dropped.
    summary = run.of("summary")[-1]
    assert summary["counters"].get("uplink_px4_foreign_frames", 0) > 0, summary["counters"]
    assert not summary["counters"].get("uplink_refused_sysid"), summary["counters"]


def test_px4_mode_change_acks_are_events(run: Run) -> None:
    acked = {e["vehicle"] for e in run.of("ack", command="MAV_CMD_DO_SET_MODE")}
    assert {tid(s) for s in ARDUPILOT} <= acked  # the ArduPilot ACKs come in on the telemetry link
    assert {tid(s) for s in PX4} <= acked, acked
