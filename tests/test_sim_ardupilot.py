"""The ArduCopter personality over the wire: the simulator as a real process, pymavlink on real loopback sockets.

The simulator runs fast (``--time-scale``) and writes its truth (``--truth-out``); assertions are on
what was received and on the truth's sim times, never on wall-clock timing.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from adapters.mav import mavlink, mavutil
from gcs.geodesy import LocalFrame
from sitl_fixtures import referee
from sitl_fixtures.scenario import load_scenario
from tests.simproc import sim_process

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
GCS_SYSID, GCS_COMPID = 245, 190
WAIT_S = 10.0  # generous upper bound for anything to arrive (a failure, not a measurement)
GUIDED, AUTO, LOITER, STABILIZE = 4, 3, 5, 0
VELOCITY_MASK = 0b110111000111  # SET_POSITION_TARGET_*: position, acceleration, yaw, yaw rate ignored

FLEET = """
[scenario]
name = "ardupilot-test"
duration_s = 600.0
[station]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[[vehicle]]
sysid = 1
mode = "AUTO"
start_m = [0.0, 0.0]
goal_m = [0.0, 3000.0]
speed_mps = 5.0
alt_m = 538.0
[[vehicle]]
sysid = 2
mode = "GUIDED"
start_m = [200.0, 0.0]
velocity_mps = [3.0, 0.0]
alt_m = 548.0
[[vehicle]]
sysid = 3
on_ground = true
start_m = [-200.0, 0.0]
velocity_mps = [0.0, 0.0]
alt_m = 538.0
"""


class Sim:
    def __init__(self, proc: subprocess.Popen[str], ready: str, truth: Path) -> None:
        self.proc = proc
        self.tokens = dict(tok.split("=", 1) for tok in ready.split()[1:])
        self.truth_path = truth

    def port(self, name: str) -> int:
        return int(self.tokens[name])

    def stop(self) -> referee.RunTruth:
        """SIGTERM, wait, read the truth back."""
        if self.proc.poll() is None:
            self.proc.terminate()
        assert self.proc.wait(timeout=WAIT_S) == 0
        return referee.load_truth(self.truth_path)


@contextlib.contextmanager
def simulator(tmp_path: Path, scenario_text: str, *args: str) -> Iterator[Sim]:
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(scenario_text)
    truth = tmp_path / "truth.jsonl"
    with sim_process(scenario, "--truth-out", str(truth), *args) as (proc, _, line):
        yield Sim(proc, line, truth)


def connect(url: str) -> mavutil.mavfile:
    return mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=GCS_COMPID)


def wait_for(conn: mavutil.mavfile, pred: Callable[[mavlink.MAVLink_message], bool],
             timeout_s: float = WAIT_S) -> mavlink.MAVLink_message:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is not None and pred(msg):
            return msg
    raise AssertionError("expected message did not arrive")


def drain(conn: mavutil.mavfile, seconds: float) -> list[mavlink.MAVLink_message]:
    out, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.05)
        if msg is not None:
            out.append(msg)
    return out


def of_type(kind: str, sysid: int | None = None) -> Callable[[mavlink.MAVLink_message], bool]:
    return lambda m: m.get_type() == kind and (sysid is None or m.get_srcSystem() == sysid)


def command(conn: mavutil.mavfile, sysid: int, cmd: int, *params: float) -> mavlink.MAVLink_message:
    """COMMAND_LONG and its COMMAND_ACK, resent as a gcs does until answered."""
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    for _ in range(10):
        conn.mav.command_long_send(sysid, 1, cmd, 0, *p)
        with contextlib.suppress(AssertionError):
            return wait_for(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid
                            and m.command == cmd, 1.0)
    raise AssertionError(f"no COMMAND_ACK for {cmd} from {sysid}")


def set_mode(conn: mavutil.mavfile, sysid: int, mode: int) -> mavlink.MAVLink_message:
    return command(conn, sysid, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)


def stream(conn: mavutil.mavfile, sysid: int, msgid: int, hz: float) -> None:
    ack = command(conn, sysid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / hz)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


def velocity(conn: mavutil.mavfile, sysid: int, vn: float, ve: float, vd: float = 0.0) -> None:
    conn.mav.set_position_target_global_int_send(0, sysid, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                 VELOCITY_MASK, 0, 0, 0.0, vn, ve, vd, 0, 0, 0, 0, 0)


def read(sim: Sim) -> tuple[referee.RunTruth, list[dict[str, float]]]:
    """Stop the simulator; its truth, read back by the referee and as raw lines."""
    truth = sim.stop()
    lines = [json.loads(line) for line in sim.truth_path.read_text().splitlines() if line.strip()]
    return truth, lines


def samples(lines: list[dict[str, float]], track_id: str) -> list[dict[str, float]]:
    return [d for d in lines if d.get("kind") == "state" and d.get("id") == track_id]


# ---- tests -------------------------------------------------------------------------------------

def test_mode_changes_are_acked_to_the_sender_and_reported(tmp_path: Path) -> None:
    with simulator(tmp_path, FLEET, "--tcp", "0", "--time-scale", "5") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        assert wait_for(conn, of_type("HEARTBEAT", 1)).custom_mode == AUTO
        ack = set_mode(conn, 1, GUIDED)
        assert (ack.result, ack.target_system, ack.target_component) == (mavlink.MAV_RESULT_ACCEPTED, GCS_SYSID,
                                                                         GCS_COMPID)
        assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
        hb = wait_for(conn, lambda m: of_type("HEARTBEAT", 1)(m) and m.custom_mode == GUIDED)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mavlink.MAV_STATE_ACTIVE and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert set_mode(conn, 2, AUTO).result == mavlink.MAV_RESULT_FAILED  # no mission: refused
        assert command(conn, 2, mavlink.MAV_CMD_DO_SET_MODE, 0, LOITER).result == mavlink.MAV_RESULT_DENIED
        conn.mav.set_mode_send(2, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER)  # the SET_MODE message
        ack = wait_for(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAVLINK_MSG_ID_SET_MODE)
        assert (ack.result, ack.target_system, ack.get_srcSystem()) == (mavlink.MAV_RESULT_ACCEPTED, GCS_SYSID, 2)
        assert wait_for(conn, lambda m: of_type("HEARTBEAT", 2)(m) and m.custom_mode == LOITER)
        conn.mav.command_long_send(7, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)  # nobody's
        assert set_mode(conn, 1, GUIDED).result == mavlink.MAV_RESULT_ACCEPTED  # (already: still accepted)
        conn.close()
        truth, _ = read(sim)
    modes = [(e["id"], e["mode"], e["by"]) for e in truth.of_kind("mode")]
    assert modes == [("sys:1", "AUTO", "scenario"), ("sys:2", "GUIDED", "scenario"), ("sys:3", "GUIDED", "scenario"),
                     ("sys:1", "GUIDED", "command"), ("sys:2", "LOITER", "command")]
    to_seven = referee.received(truth, target_system=7)
    assert to_seven and not any(e["accepted"] for e in to_seven)  # recorded, though nobody simulated is sys 7
    set_modes = referee.received(truth, command=mavlink.MAV_CMD_DO_SET_MODE, target_system=1)
    assert set_modes and all(e["src_system"] == GCS_SYSID and e["accepted"] for e in set_modes)


def test_velocity_setpoints_acceleration_limit_wpnav_cap_and_guid_timeout(tmp_path: Path) -> None:
    with simulator(tmp_path, FLEET, "--tcp", "0", "--time-scale", "5") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        stream(conn, 1, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, 4)
        in_auto = wait_for(conn, of_type("POSITION_TARGET_GLOBAL_INT", 1))
        frame = LocalFrame(47.397742, 8.545594, 488.0)
        east, north, _ = frame.to_enu(in_auto.lat_int / 1e7, in_auto.lon_int / 1e7, in_auto.alt)
        assert abs(east) < 0.02 and abs(north - 3000.0) < 0.02 and abs(in_auto.alt - 538.0) < 1e-3  # its waypoint
        assert set_mode(conn, 1, GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 2.0  # ~10 s of sim time: 15 m/s east asked, at ~10 Hz
        while time.monotonic() < deadline:
            velocity(conn, 1, 0.0, 15.0)
            time.sleep(0.02)
        after = [m for m in drain(conn, 2.5) if m.get_type() == "POSITION_TARGET_GLOBAL_INT"]
        conn.close()
        truth, lines = read(sim)
    guided_at = next(e["t_s"] for e in truth.of_kind("mode") if e["id"] == "sys:1" and e["mode"] == "GUIDED")
    assert not [m for m in after if m.get_srcSystem() == 1 and m.time_boot_ms / 1000.0 > guided_at]  # none now
    setpoints = [e for e in referee.received(truth, msg="SET_POSITION_TARGET_GLOBAL_INT") if e["target_system"] == 1]
    assert setpoints and all(e["accepted"] for e in setpoints)
    last_setpoint = setpoints[-1]["t_s"]
    track = [d for d in samples(lines, "sys:1") if d["t_s"] >= guided_at]
    speeds = [math.hypot(d["ve"], d["vn"]) for d in track]
    for a, b in itertools.pairwise(track):  # never more than WPNAV_ACCEL x dt a tick (vector)
        assert math.hypot(b["ve"] - a["ve"], b["vn"] - a["vn"]) <= 2.5 * 0.05 + 2e-3
    assert max(speeds) == pytest.approx(10.0, abs=2e-3)  # capped at WPNAV_SPEED
    cruising = [d for d in track if setpoints[0]["t_s"] + 5.0 < d["t_s"] <= last_setpoint + 3.0]
    assert cruising and all(d["ve"] == pytest.approx(10.0, abs=0.01) for d in cruising)
    stopped = [d for d in track if d["t_s"] > last_setpoint + 3.0 + 10.0 / 2.5 + 0.1]
    assert stopped and all(math.hypot(d["ve"], d["vn"]) == 0.0 for d in stopped)  # braked after GUID_TIMEOUT
    braking = [d for d in track if last_setpoint + 3.0 + 0.1 < d["t_s"] < last_setpoint + 3.5]
    assert braking and all(d["ve"] < 10.0 for d in braking)


def test_mission_upload_is_refused_at_boot_then_accepted_downloaded_and_flown(tmp_path: Path) -> None:
    frame = LocalFrame(47.397742, 8.545594, 488.0)
    points = [(200.0, 0.0), (200.0, 40.0), (260.0, 40.0)]  # seq 0 is home: the first is replaced
    items = []
    for seq, (e, n) in enumerate(points):
        lat, lon = frame.geodetic_at_altitude(e, n, 548.0)
        items.append((seq, round(float(lat) * 1e7), round(float(lon) * 1e7)))
    with simulator(tmp_path, FLEET, "--tcp", "0", "--time-scale", "5", "--mission-ready-s", "15") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        results = []
        for _ in range(100):  # a client retries NO_SPACE, as against a real SITL just booted
            conn.mav.mission_count_send(2, 1, len(items), 0)
            reply = wait_for(conn, lambda m: m.get_srcSystem() == 2 and m.get_type() in (
                "MISSION_ACK", "MISSION_REQUEST_INT"))
            results.append(reply.get_type() if reply.get_type() == "MISSION_REQUEST_INT" else reply.type)
            if reply.get_type() == "MISSION_REQUEST_INT":
                break
            time.sleep(0.2)
        assert results[0] == mavlink.MAV_MISSION_NO_SPACE and results[-1] == "MISSION_REQUEST_INT"
        while True:
            assert (reply.target_system, reply.target_component) == (GCS_SYSID, GCS_COMPID)
            seq, lat, lon = items[reply.seq]
            conn.mav.mission_item_int_send(2, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                           mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, lat, lon, 60.0, 0)
            reply = wait_for(conn, lambda m: m.get_srcSystem() == 2 and m.get_type() in (
                "MISSION_ACK", "MISSION_REQUEST_INT"))
            if reply.get_type() == "MISSION_ACK":
                break
        assert (reply.type, reply.target_system) == (mavlink.MAV_MISSION_ACCEPTED, GCS_SYSID)
        conn.mav.mission_request_list_send(2, 1, 0)
        count = wait_for(conn, of_type("MISSION_COUNT", 2))
        assert (count.count, count.target_system) == (3, GCS_SYSID)
        got = []
        for seq in range(count.count):
            conn.mav.mission_request_int_send(2, 1, seq, 0)
            got.append(wait_for(conn, lambda m, s=seq: of_type("MISSION_ITEM_INT", 2)(m) and m.seq == s))
        conn.mav.mission_ack_send(2, 1, mavlink.MAV_MISSION_ACCEPTED, 0)
        home = got[0]
        home_e, home_n, _ = frame.to_enu(home.x / 1e7, home.y / 1e7, home.z)
        assert abs(home_e - 200.0) < 0.02 and abs(home_n) < 0.02 and home.z == 488.0  # home: where it started
        assert [(m.x, m.y, m.z) for m in got[1:]] == [(lat, lon, 60.0) for _, lat, lon in items[1:]]
        stream(conn, 2, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, 5)
        assert wait_for(conn, of_type("MISSION_CURRENT", 2)).mission_state == mavlink.MISSION_STATE_NOT_STARTED
        assert set_mode(conn, 2, AUTO).result == mavlink.MAV_RESULT_ACCEPTED
        assert wait_for(conn, lambda m: of_type("MISSION_CURRENT", 2)(m) and m.seq == 1 and m.total == 2
                        and m.mission_state == mavlink.MISSION_STATE_ACTIVE)
        reached = [wait_for(conn, of_type("MISSION_ITEM_REACHED", 2), 20.0).seq for _ in range(2)]
        assert reached == [1, 2]
        assert wait_for(conn, lambda m: of_type("MISSION_CURRENT", 2)(m)
                        and m.mission_state == mavlink.MISSION_STATE_COMPLETE)
        conn.close()
        truth, lines = read(sim)
    counts = referee.received(truth, msg="MISSION_COUNT")
    assert counts[0]["accepted"] is False and counts[-1]["accepted"] is True and counts[0]["t_s"] < 15.0
    assert [e["seq"] for e in truth.of_kind("waypoint") if e["id"] == "sys:2"] == [1, 2]
    end = samples(lines, "sys:2")[-1]
    assert (end["e"], end["n"], end["alt"]) == pytest.approx((260.0, 40.0, 548.0), abs=0.02)
    assert referee.arrivals(truth)["sys:2"] > counts[-1]["t_s"]


def test_params_read_and_set_change_the_cap(tmp_path: Path) -> None:
    with simulator(tmp_path, FLEET, "--udpin", "0", "--time-scale", "5") as sim:
        conn = connect(f"udpout:127.0.0.1:{sim.port('udpin')}")
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        conn.mav.param_request_read_send(2, 1, b"WPNAV_SPEED", -1)
        value = wait_for(conn, of_type("PARAM_VALUE", 2))
        assert (value.param_id, value.param_value, value.param_type) == ("WPNAV_SPEED", 1000.0,
                                                                        mavlink.MAV_PARAM_TYPE_REAL32)
        conn.mav.param_request_read_send(2, 1, b"", 0)
        assert wait_for(conn, of_type("PARAM_VALUE", 2)).param_id == "SYSID_THISMAV"
        conn.mav.param_set_send(2, 1, b"WPNAV_SPEED", 400.0, mavlink.MAV_PARAM_TYPE_REAL32)
        value = wait_for(conn, of_type("PARAM_VALUE", 2))
        assert (value.param_id, value.param_value) == ("WPNAV_SPEED", 400.0)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            velocity(conn, 2, 8.0, 0.0)
            time.sleep(0.03)
        conn.mav.param_request_list_send(2, 1)
        listed = [m for m in drain(conn, 1.0) if of_type("PARAM_VALUE", 2)(m)]
        conn.close()
        _truth, lines = read(sim)
    assert {"WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_RADIUS", "GUID_TIMEOUT", "SYSID_THISMAV"} <= {m.param_id for m in listed}
    assert max(math.hypot(d["ve"], d["vn"]) for d in samples(lines, "sys:2")[-60:]) == pytest.approx(4.0, abs=2e-3)


def test_ignore_commands_acks_and_reports_but_flies_on(tmp_path: Path) -> None:
    scenario = FLEET.replace('sysid = 1\nmode = "AUTO"', 'sysid = 1\nmode = "AUTO"\nignore_commands = true')
    with simulator(tmp_path, scenario, "--tcp", "0", "--time-scale", "5") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        assert set_mode(conn, 1, GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        assert wait_for(conn, lambda m: of_type("HEARTBEAT", 1)(m) and m.custom_mode == GUIDED)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            velocity(conn, 1, 0.0, 8.0)
            time.sleep(0.03)
        conn.close()
        truth, lines = read(sim)
    assert all(not e["accepted"] for e in referee.received(truth, msg="SET_POSITION_TARGET_GLOBAL_INT"))
    assert all((d["ve"], d["vn"]) == (0.0, 5.0) for d in samples(lines, "sys:1"))  # its mission, unchanged
    assert referee.final_modes(truth)["sys:1"] == "GUIDED"


def test_pilot_takeover_switches_to_a_manual_mode(tmp_path: Path) -> None:
    scenario = FLEET.replace('sysid = 1\nmode = "AUTO"',
                             'sysid = 1\nmode = "AUTO"\npilot_takeover_s = 4.0\npilot_velocity_mps = [-2.0, 0.0]')
    with simulator(tmp_path, scenario, "--tcp", "0", "--time-scale", "5") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        hb = wait_for(conn, lambda m: of_type("HEARTBEAT", 1)(m) and m.custom_mode == STABILIZE)
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        drain(conn, 1.0)
        conn.close()
        truth, lines = read(sim)
    assert [(e["mode"], e["by"], e["t_s"]) for e in truth.of_kind("mode") if e["id"] == "sys:1"] == [
        ("AUTO", "scenario", 0.0), ("STABILIZE", "pilot", 4.0)]
    assert (samples(lines, "sys:1")[-1]["ve"], samples(lines, "sys:1")[-1]["vn"]) == (-2.0, 0.0)


def _connect_refused(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.connect(("127.0.0.1", port))
        except ConnectionRefusedError:
            return True
    return False


def test_link_down_on_its_own_tcp_port_and_on_a_shared_link(tmp_path: Path) -> None:
    scenario = (FLEET.replace('sysid = 1\nmode = "AUTO"', 'sysid = 1\nmode = "AUTO"\nlink_down_s = [10.0, 20.0]')
                .replace('sysid = 2\nmode = "GUIDED"', 'sysid = 2\nmode = "GUIDED"\nlink_down_s = [10.0]'))
    shared = connect("udpin:127.0.0.1:0")
    udp_port = shared.port.getsockname()[1]
    with simulator(tmp_path, scenario, "--tcp-base", "0", "--udpout", f"127.0.0.1:{udp_port}",
                   "--time-scale", "5") as sim:
        port1 = int(sim.tokens["tcp-base"].split(",")[0])
        own = connect(f"tcp:127.0.0.1:{port1}")
        stream(own, 1, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5)
        stream(shared, 1, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5)
        stream(shared, 2, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5)
        # the server drops its client at t0 ...
        deadline = time.monotonic() + WAIT_S
        dropped = False
        while time.monotonic() < deadline and not dropped:
            try:
                data = own.port.recv(4096)
            except BlockingIOError:
                time.sleep(0.01)
                continue
            dropped = data == b""
        assert dropped
        own.close()
        assert _connect_refused(port1)  # ... and refuses connections until t1
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and _connect_refused(port1):
            time.sleep(0.05)
        again = connect(f"tcp:127.0.0.1:{port1}")
        assert wait_for(again, of_type("HEARTBEAT", 1))  # back (the rates restart with the new client's)
        again.close()
        seen = [m for m in drain(shared, 0.5) if of_type("GLOBAL_POSITION_INT")(m)]
        shared.close()
        truth, _ = read(sim)
    links = [(e["id"], e["up"], e["t_s"]) for e in truth.of_kind("link")]
    assert links == [("sys:1", False, 10.0), ("sys:2", False, 10.0), ("sys:1", True, 20.0)]
    stamps = {sysid: [m.time_boot_ms / 1000.0 for m in seen if m.get_srcSystem() == sysid] for sysid in (1, 2)}
    assert all(t < 10.0 for t in stamps[2]) and stamps[2]  # sys 2 went silent at t0, for good
    assert not [t for t in stamps[1] if 10.0 <= t < 20.0] and max(stamps[1]) >= 20.0  # sys 1 came back at t1


def test_arming_takeoff_and_landed_state(tmp_path: Path) -> None:
    with simulator(tmp_path, FLEET, "--tcp", "0", "--time-scale", "5") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        hb = wait_for(conn, of_type("HEARTBEAT", 3))
        assert hb.system_status == mavlink.MAV_STATE_STANDBY and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        stream(conn, 3, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10)
        assert wait_for(conn, of_type("EXTENDED_SYS_STATE", 3)).landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        assert command(conn, 3, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
        ack = command(conn, 3, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 15.0)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert wait_for(conn, lambda m: of_type("EXTENDED_SYS_STATE", 3)(m)
                        and m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF)
        assert wait_for(conn, lambda m: of_type("EXTENDED_SYS_STATE", 3)(m)
                        and m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, 20.0)
        hb = wait_for(conn, of_type("HEARTBEAT", 3))
        assert hb.system_status == mavlink.MAV_STATE_ACTIVE and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        conn.close()
        truth, lines = read(sim)
    assert [e["armed"] for e in truth.of_kind("armed") if e["id"] == "sys:3"] == [True]
    climb = samples(lines, "sys:3")
    assert max(d["vu"] for d in climb) == pytest.approx(2.5) and climb[-1]["alt"] == pytest.approx(503.0, abs=1e-3)


def test_truth_agrees_with_global_position_int_to_wire_resolution(tmp_path: Path) -> None:
    with simulator(tmp_path, FLEET, "--tcp", "0", "--time-scale", "5") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        conn.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 1)  # MAVProxy's way
        stream(conn, 2, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
        wait_for(conn, of_type("GLOBAL_POSITION_INT", 1))
        assert set_mode(conn, 1, LOITER).result == mavlink.MAV_RESULT_ACCEPTED  # braking: a new velocity every tick
        assert set_mode(conn, 2, LOITER).result == mavlink.MAV_RESULT_ACCEPTED
        msgs = [m for m in drain(conn, 1.5) if m.get_type() == "GLOBAL_POSITION_INT"]
        conn.close()
        _truth, lines = read(sim)
    s = load_scenario(tmp_path / "scenario.toml")
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    assert {m.get_srcSystem() for m in msgs} == {1, 2} and len(msgs) > 20
    for m in msgs:
        track = samples(lines, f"sys:{m.get_srcSystem()}")
        t = m.time_boot_ms / 1000.0
        k = max(i for i, d in enumerate(track) if d["t_s"] <= t + 1e-9)
        d = track[k]  # the tick in force: its velocity, and its position moved on linearly
        e_true, n_true = d["e"] + d["ve"] * (t - d["t_s"]), d["n"] + d["vn"] * (t - d["t_s"])
        east, north, _ = frame.to_enu(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0)
        assert abs(east - e_true) < 0.02 and abs(north - n_true) < 0.02
        assert abs(m.alt / 1000.0 - (d["alt"] + d["vu"] * (t - d["t_s"]))) < 0.003
        ve, vn, _ = frame.velocity_to_frame(m.lat / 1e7, m.lon / 1e7, m.vx / 100, m.vy / 100, -m.vz / 100)
        assert abs(ve - d["ve"]) < 0.011 and abs(vn - d["vn"]) < 0.011
    braking = [m for m in msgs if m.get_srcSystem() == 1 and 0 < abs(m.vy) + abs(m.vx) < 500]
    assert braking  # some were sent while it slowed down


def test_udpout_base_one_socket_per_vehicle_and_the_mavsdk_handshake(tmp_path: Path) -> None:
    """PX4-SITL-style wiring (vehicle i to PORT + i from its own socket) and what MAVSDK asks at connect."""
    conns = [connect("udpin:127.0.0.1:0") for _ in range(3)]
    ports = [c.port.getsockname()[1] for c in conns]
    if ports != list(range(ports[0], ports[0] + 3)):  # need three consecutive ports: bind them explicitly
        for c in conns:
            c.close()
        base = _free_udp_base(3)
        conns = [connect(f"udpin:127.0.0.1:{base + i}") for i in range(3)]
        ports = [base + i for i in range(3)]
    with simulator(tmp_path, FLEET, "--udpout-base", f"127.0.0.1:{ports[0]}", "--time-scale", "5") as sim:
        assert sim.tokens["udpout-base"].startswith(f"127.0.0.1:{ports[0]}@")
        for sysid, conn in zip((1, 2, 3), conns, strict=True):
            assert {m.get_srcSystem() for m in drain(conn, 1.2) if m.get_type() == "HEARTBEAT"} == {sysid}
            conn.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            got = {}
            while len(got) < 2:  # the message itself, and the ACK addressed to the asker
                m = wait_for(conn, lambda m: m.get_type() in ("AUTOPILOT_VERSION", "COMMAND_ACK"))
                got[m.get_type()] = m
            ack = got["COMMAND_ACK"]
            assert (ack.result, ack.target_system, ack.target_component) == (mavlink.MAV_RESULT_ACCEPTED, GCS_SYSID,
                                                                             GCS_COMPID)
            assert got["AUTOPILOT_VERSION"].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            ack = command(conn, sysid, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        for conn in conns:
            conn.close()


def _free_udp_base(n: int) -> int:
    for base in range(24000, 60000, 97):
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise AssertionError("no free port range")
