"""The simulator's PX4 personality over the wire: the simulator as a real process, pymavlink on loopback.

What MAVSDK relies on (docs/px4.md, "What MAVSDK 4.1.0 sends and needs") is checked message by
message here, without MAVSDK; tests/test_px4_uplink.py flies it with the real MAVSDK.  Assertions
are on what was received and on the simulator's truth, never on wall-clock timing.
"""

from __future__ import annotations

import contextlib
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from adapters.mav import mavlink, mavutil
from adapters.modes import px4_custom_mode
from gcs.errors import ScenarioError
from sitl_fixtures import referee
from sitl_fixtures.scenario import load_scenario
from tests.simproc import sim_process

REPO = Path(__file__).resolve().parents[1]
MAVSDK_IDS = (245, 190)
WAIT_S = 10.0
VELOCITY_MASK = 0x9C7  # what MAVSDK's set_velocity_ned sends: velocity and yaw used
MISSION, HOLD, OFFBOARD, POSCTL = px4_custom_mode(4, 4), px4_custom_mode(4, 3), px4_custom_mode(6), px4_custom_mode(3)

MIXED = """
[scenario]
name = "px4-sim-test"
duration_s = 900.0
[station]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[[vehicle]]
sysid = 1
autopilot = "px4"
mode = "MISSION"
mission_m = [[500.0, 0.0], [1000.0, 0.0]]
start_m = [0.0, 0.0]
speed_mps = 5.0
alt_m = 538.0
[[vehicle]]
sysid = 2
mode = "AUTO"
start_m = [0.0, 300.0]
goal_m = [-3000.0, 300.0]
speed_mps = 5.0
alt_m = 548.0
"""


@contextlib.contextmanager
def simulator(tmp_path: Path, text: str, *args: str) -> Iterator[tuple[dict[str, str], Path]]:
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(text)
    truth = tmp_path / "truth.jsonl"
    with sim_process(scenario, "--truth-out", str(truth), "--time-scale", "4", *args) as (_, ready, _):
        yield ready, truth


def wait_for(conn: mavutil.mavfile, pred: Callable[[mavlink.MAVLink_message], bool],
             timeout_s: float = WAIT_S) -> mavlink.MAVLink_message:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.1)
        if msg is not None and pred(msg):
            return msg
    raise AssertionError("expected message did not arrive")


def heartbeat_of(sysid: int, custom: int | None = None) -> Callable[[mavlink.MAVLink_message], bool]:
    return lambda m: (m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid
                      and (custom is None or m.custom_mode == custom))


def command(conn: mavutil.mavfile, cmd: int, *params: float) -> mavlink.MAVLink_message:
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait_for(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 1 and m.command == cmd)


def setpoints(conn: mavutil.mavfile, seconds: float, vn: float = 0.0, ve: float = 2.0) -> None:
    """Stream velocity setpoints, as MAVSDK does, for ``seconds`` of wall time."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        conn.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_MASK,
                                                    0, 0, 0, vn, ve, 0, 0, 0, 0, 1.5708, 0)
        time.sleep(0.02)


@pytest.mark.slow
def test_px4_identity_offboard_rules_failsafe_and_mission_resume(tmp_path: Path) -> None:
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    mavsdk = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=MAVSDK_IDS[0],
                                        source_component=MAVSDK_IDS[1])
    try:
        gcs_port, mavsdk_port = gcs.port.getsockname()[1], mavsdk.port.getsockname()[1]
        with simulator(tmp_path, MIXED, "--udpout", f"127.0.0.1:{gcs_port}",
                       "--mavsdk-udp-base", f"127.0.0.1:{mavsdk_port}") as (tokens, truth_path):
            assert tokens["mavsdk"].startswith(f"127.0.0.1:{mavsdk_port}@")  # one PX4 vehicle: one MAVSDK link
            hb = wait_for(mavsdk, heartbeat_of(1))
            assert (hb.get_srcComponent(), hb.autopilot, hb.type, hb.custom_mode) == (
                1, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, MISSION)
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert wait_for(gcs, heartbeat_of(1, MISSION))  # its telemetry also goes out on the GCS link
            assert wait_for(gcs, heartbeat_of(2)).autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

            # what MAVSDK asks at connect: AUTOPILOT_VERSION, then an ACK addressed to MAVSDK's ids
            mavsdk.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
            version = wait_for(mavsdk, lambda m: m.get_type() == "AUTOPILOT_VERSION")
            assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            ack = wait_for(mavsdk, lambda m: m.get_type() == "COMMAND_ACK" and m.command == 512)
            assert (ack.result, ack.target_system, ack.target_component) == (0, *MAVSDK_IDS)

            # OFFBOARD without a setpoint stream: refused, as PX4's commander does
            ack = command(mavsdk, mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)
            assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            assert command(mavsdk, mavlink.MAV_CMD_DO_SET_MODE, 0, 6, 0).result == mavlink.MAV_RESULT_DENIED
            setpoints(mavsdk, 0.6)  # > 1 s of sim time at --time-scale 4
            mavsdk.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
            setpoints(mavsdk, 0.3)
            ack = wait_for(mavsdk, lambda m: m.get_type() == "COMMAND_ACK" and m.command == 176)
            assert (ack.result, ack.target_system, ack.target_component) == (0, *MAVSDK_IDS)
            setpoints(mavsdk, 1.5)
            assert wait_for(mavsdk, heartbeat_of(1, OFFBOARD))
            # the setpoints stop: COM_OF_LOSS_T later PX4's failsafe holds (COM_OBL_RC_ACT = 5)
            assert wait_for(mavsdk, heartbeat_of(1, HOLD))
            # MISSION resumes the mission (as MAVSDK's Mission.start_mission sends it)
            assert command(mavsdk, mavlink.MAV_CMD_DO_SET_MODE, 129, 4, 4).result == mavlink.MAV_RESULT_ACCEPTED
            assert wait_for(mavsdk, heartbeat_of(1, MISSION))

            # PX4's mission numbering (no home at seq 0) and its parameters
            mavsdk.mav.mission_request_list_send(1, 1)
            count = wait_for(mavsdk, lambda m: m.get_type() == "MISSION_COUNT")
            assert count.count == 3  # DO_CHANGE_SPEED, the two waypoints: no home item
            mavsdk.mav.mission_request_int_send(1, 1, 0)
            first = wait_for(mavsdk, lambda m: m.get_type() == "MISSION_ITEM_INT")
            assert (first.seq, first.command) == (0, mavlink.MAV_CMD_DO_CHANGE_SPEED)
            mavsdk.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 42, 0, 0, 0, 0, 0, 0)
            current = wait_for(mavsdk, lambda m: m.get_type() == "MISSION_CURRENT")
            assert current.seq == 1  # still on its way to the first waypoint, PX4-numbered
            mavsdk.mav.param_request_read_send(1, 1, b"MPC_XY_VEL_MAX", -1)
            p = wait_for(mavsdk, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_XY_VEL_MAX")
            assert p.param_value == pytest.approx(12.0)
            mavsdk.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
            p = wait_for(mavsdk, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT")
            assert struct.unpack("<i", struct.pack("<f", p.param_value))[0] == 5  # INT32, bytewise as PX4
            others = [m for m in (mavsdk.recv_match(blocking=True, timeout=0.05) for _ in range(40))
                      if m is not None and m.get_srcSystem() != 1]
            assert others == []  # the ArduPilot vehicle has no MAVSDK link
    finally:
        gcs.close()
        mavsdk.close()
    truth = referee.load_truth(truth_path)
    modes = [(e["mode"], e["by"]) for e in truth.of_kind("mode") if e["id"] == "sys:1"]
    assert modes == [("MISSION", "scenario"), ("OFFBOARD", "command"), ("HOLD", "failsafe"), ("MISSION", "command")]
    offboard = [e for e in referee.received(truth, command=176, target_system=1)]
    assert [e["accepted"] for e in offboard] == [False, False, True, True]
    assert all(e["link"] == "mavsdk" and e["src_system"] == MAVSDK_IDS[0] for e in offboard)


def test_px4_scenario_keys(tmp_path: Path) -> None:
    ok = tmp_path / "ok.toml"
    ok.write_text(MIXED)
    s = load_scenario(ok)
    assert [(v.autopilot, v.mode) for v in s.vehicles] == [("px4", "MISSION"), ("ardupilot", "AUTO")]
    bad = tmp_path / "bad.toml"
    bad.write_text(MIXED.replace('mode = "MISSION"', 'mode = "AUTO"'))
    with pytest.raises(ScenarioError, match="mode"):
        load_scenario(bad)
    pilot = tmp_path / "pilot.toml"
    pilot.write_text(MIXED.replace('alt_m = 538.0', 'alt_m = 538.0\npilot_takeover_s = 10.0'))
    assert load_scenario(pilot).vehicles[0].pilot_mode == "POSCTL"
