"""The simulator as a real separate process, on loopback UDP and TCP, spoken to with pymavlink."""

from __future__ import annotations

import contextlib
import itertools
import math
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from adapters.decode import Translator
from adapters.mav import mavlink, mavutil
from gcs.config import InputConfig
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import TargetReport
from sitl_fixtures.motion import Motion
from sitl_fixtures.scenario import load_scenario
from sitl_fixtures.wire import ARDUPILOT_TARGET_MASK
from tests.simproc import sim_process

REPO = Path(__file__).resolve().parents[1]
HEADON = REPO / "sitl_fixtures" / "scenarios" / "headon.toml"
GCS_SYSID, GCS_COMPID = 245, 190
WAIT_S = 10.0  # generous upper bound for anything to arrive (a failure, not a measurement)

# Three vehicles (one climbing, one hovering) and two targets, one of them with invalid fields.
LIVE_SCENARIO = """
[scenario]
name = "live-test"
duration_s = 600.0
[station]
lat_deg = 47.4
lon_deg = 8.5
alt_m = 400.0
[[vehicle]]
sysid = 7
start_m = [-500.0, 200.0]
velocity_mps = [10.0, 0.0]
alt_m = 450.0
mode = "GUIDED"
[[vehicle]]
sysid = 8
start_m = [300.0, -400.0]
velocity_mps = [0.0, -5.0]
alt_m = 500.0
climb_mps = 2.0
mode = "AUTO"
[[vehicle]]
sysid = 9
start_m = [0.0, 0.0]
velocity_mps = [0.0, 0.0]
alt_m = 410.0
[[traffic]]
icao = "A1B2C3"
callsign = "N123AB"
start_m = [-3000.0, 8000.0]
velocity_mps = [50.0, 0.0]
alt_m = 1000.0
climb_mps = 1.5
squawk = 4512
emitter_type = 1
[[traffic]]
icao = "00BEEF"
start_m = [2000.0, -2000.0]
velocity_mps = [-30.0, 30.0]
alt_m = 1500.0
altitude_type = "pressure"
invalid_flags = ["heading", "velocity"]
"""


# A GUIDED vehicle flying to its goal (climbing), the same in AUTO, and a GUIDED one on a velocity.
GOALS_SCENARIO = """
[scenario]
name = "goals-test"
duration_s = 600.0
[station]
lat_deg = -33.9
lon_deg = 151.2
alt_m = 20.0
[[vehicle]]
sysid = 1
start_m = [-800.0, 300.0]
goal_m = [1200.0, -700.0]
speed_mps = 8.0
alt_m = 100.0
climb_mps = 1.0
mode = "GUIDED"
[[vehicle]]
sysid = 2
start_m = [0.0, 0.0]
goal_m = [500.0, 500.0]
speed_mps = 5.0
alt_m = 150.0
mode = "AUTO"
[[vehicle]]
sysid = 3
start_m = [100.0, 100.0]
velocity_mps = [3.0, 4.0]
alt_m = 200.0
mode = "GUIDED"
"""
TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT


# ---- running the simulator ------------------------------------------------------------

class Sim:
    def __init__(self, proc: subprocess.Popen[str], ready: str) -> None:
        self.proc = proc
        self.tokens = dict(tok.split("=", 1) for tok in ready.split()[1:])

    def port(self, name: str) -> int:
        return int(self.tokens[name])


@contextlib.contextmanager
def simulator(scenario: Path, *args: str) -> Iterator[Sim]:
    with sim_process(scenario, *args) as (proc, _, line):
        yield Sim(proc, line)


@pytest.fixture
def live_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "live.toml"
    path.write_text(LIVE_SCENARIO)
    return path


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


def collect(conn: mavutil.mavfile, pred: Callable[[mavlink.MAVLink_message], bool], count: int,
            timeout_s: float = WAIT_S) -> list[mavlink.MAVLink_message]:
    return [wait_for(conn, pred, timeout_s) for _ in range(count)]


def drain(conn: mavutil.mavfile, seconds: float) -> list[mavlink.MAVLink_message]:
    out, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.1)
        if msg is not None:
            out.append(msg)
    return out


def of_type(kind: str, sysid: int | None = None) -> Callable[[mavlink.MAVLink_message], bool]:
    return lambda m: m.get_type() == kind and (sysid is None or m.get_srcSystem() == sysid)


def request(conn: mavutil.mavfile, sysid: int, msgid: int, interval_us: float,
            command: int = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) -> mavlink.MAVLink_message:
    """Send a command and wait for its ACK, resending as a gcs does (a garbled frame can swallow one)."""
    for _ in range(10):
        conn.mav.command_long_send(sysid, 1, command, 0, msgid, interval_us, 0, 0, 0, 0, 0)
        with contextlib.suppress(AssertionError):
            return wait_for(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid, 1.0)
    raise AssertionError(f"no COMMAND_ACK from {sysid}")


# ---- tests ----------------------------------------------------------------------------

def test_streams_nothing_useful_until_asked_then_at_the_asked_rate(live_scenario: Path) -> None:
    with simulator(live_scenario, "--tcp", "0", "--time-scale", "4") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        before = drain(conn, 1.5)
        kinds = {m.get_type() for m in before}
        assert "HEARTBEAT" in kinds and "GLOBAL_POSITION_INT" not in kinds
        hb = wait_for(conn, of_type("HEARTBEAT", 8))
        assert (hb.type, hb.autopilot, hb.system_status) == (
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_STATE_ACTIVE)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == 3  # AUTO
        assert hb.get_srcComponent() == 1
        assert wait_for(conn, of_type("HEARTBEAT", 7)).custom_mode == 4  # GUIDED

        ack = request(conn, 7, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 250_000)
        assert (ack.command, ack.result) == (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)
        assert (ack.target_system, ack.target_component, ack.get_srcComponent()) == (GCS_SYSID, GCS_COMPID, 1)
        stamps = [m.time_boot_ms for m in collect(conn, of_type("GLOBAL_POSITION_INT", 7), 8)]
        assert [b - a for a, b in itertools.pairwise(stamps)] == [250] * 7
        # only the vehicle that was asked streams
        assert not [m for m in drain(conn, 0.5) if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() != 7]
        conn.close()


def test_interval_default_stop_and_unsupported(live_scenario: Path) -> None:
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    with simulator(live_scenario, "--tcp", "0", "--time-scale", "4") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        assert request(conn, 8, gpi, 0).result == mavlink.MAV_RESULT_ACCEPTED  # 0: the default rate, 4 Hz
        stamps = [m.time_boot_ms for m in collect(conn, of_type("GLOBAL_POSITION_INT", 8), 5)]
        assert [b - a for a, b in itertools.pairwise(stamps)] == [250] * 4
        assert request(conn, 8, gpi, -1).result == mavlink.MAV_RESULT_ACCEPTED  # -1: stop
        drain(conn, 0.3)  # what was already in flight
        assert not [m for m in drain(conn, 1.0) if m.get_type() == "GLOBAL_POSITION_INT"]
        assert request(conn, 8, gpi, -5).result == mavlink.MAV_RESULT_DENIED
        assert request(conn, 8, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000).result == mavlink.MAV_RESULT_UNSUPPORTED
        ack = request(conn, 8, 0, 0, command=mavlink.MAV_CMD_DO_DIGICAM_CONTROL)
        assert (ack.command, ack.result) == (mavlink.MAV_CMD_DO_DIGICAM_CONTROL, mavlink.MAV_RESULT_UNSUPPORTED)
        ack = request(conn, 8, 0, 0, command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM)  # disarm in the air: refused
        assert (ack.command, ack.result) == (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_FAILED)
        conn.close()


def test_global_position_int_matches_the_scenario_through_geodesy(live_scenario: Path) -> None:
    s = load_scenario(live_scenario)
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    motions = {v.sysid: Motion(v.motion.legs()) for v in s.vehicles}
    with simulator(live_scenario, "--tcp", "0", "--time-scale", "4") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        for sysid in motions:
            request(conn, sysid, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000)
        msgs = collect(conn, of_type("GLOBAL_POSITION_INT"), 30)
        conn.close()
    assert {m.get_srcSystem() for m in msgs} == set(motions)
    for m in msgs:
        st = motions[m.get_srcSystem()].state_at(m.time_boot_ms / 1000.0)
        east, north, _ = frame.to_enu(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0)
        assert abs(east - st.east_m) < 0.02 and abs(north - st.north_m) < 0.02
        assert abs(m.alt - st.alt_m * 1000) <= 3 and m.relative_alt - m.alt == -400_000  # mm
        ve, vn, _ = frame.velocity_to_frame(m.lat / 1e7, m.lon / 1e7, m.vx / 100, m.vy / 100, -m.vz / 100)
        assert abs(ve - st.ve_mps) < 0.02 and abs(vn - st.vn_mps) < 0.02
    by_sys = {m.get_srcSystem(): m for m in msgs}
    east_bound, climber, parked = by_sys[7], by_sys[8], by_sys[9]
    assert (east_bound.vx, east_bound.vy, east_bound.vz) == (0, 1000, 0) and abs(east_bound.hdg - 9000) <= 1
    assert (climber.vx, climber.vz) == (-500, -200) and abs(climber.hdg - 18000) <= 1  # NED: climbing is vz < 0
    assert (parked.vx, parked.vy, parked.hdg) == (0, 0, 65535)  # still: heading unknown


def test_position_target_only_while_flying_to_a_point(tmp_path: Path) -> None:
    """As ArduCopter: GUIDED with a position target and AUTO flying a waypoint report it (frame GLOBAL,
    the target's own altitude); GUIDED under velocity control reports none."""
    path = tmp_path / "goals.toml"
    path.write_text(GOALS_SCENARIO)
    s = load_scenario(path)
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    with simulator(path, "--tcp", "0", "--time-scale", "4") as sim:
        conn = connect(f"tcp:127.0.0.1:{sim.port('tcp')}")
        wait_for(conn, of_type("HEARTBEAT", 3))
        assert not [m for m in drain(conn, 1.0) if m.get_type() == "POSITION_TARGET_GLOBAL_INT"]  # not until asked
        for sysid in (1, 2, 3):  # every vehicle accepts the request ...
            assert request(conn, sysid, TARGET, 250_000 if sysid == 1 else 0).result == mavlink.MAV_RESULT_ACCEPTED
        msgs = collect(conn, of_type("POSITION_TARGET_GLOBAL_INT"), 10)
        msgs += [m for m in drain(conn, 1.5) if m.get_type() == "POSITION_TARGET_GLOBAL_INT"]
        conn.close()
    assert {m.get_srcSystem() for m in msgs} == {1, 2}  # ... but the one on a velocity has no target
    stamps = [m.time_boot_ms for m in msgs if m.get_srcSystem() == 1]
    assert [b - a for a, b in itertools.pairwise(stamps)] == [250] * (len(stamps) - 1)
    translate = Translator(InputConfig(), Counters()).translate
    # the goal at the altitude it is reached at: sys 1 climbs 1 m/s for 2236 m at 8 m/s
    goals = {1: (1200.0, -700.0, 100.0 + math.hypot(2000.0, 1000.0) / 8.0), 2: (500.0, 500.0, 150.0)}
    for m in msgs:
        assert (m.coordinate_frame, m.type_mask) == (mavlink.MAV_FRAME_GLOBAL, ARDUPILOT_TARGET_MASK)
        report = translate(m, 0.0)
        sysid = m.get_srcSystem()
        assert isinstance(report, TargetReport) and report.track_id == f"sys:{sysid}" and report.alt_m == m.alt
        east, north, _ = frame.to_enu(report.lat_deg, report.lon_deg, m.alt)
        ge, gn, galt = goals[sysid]
        assert abs(east - ge) < 0.02 and abs(north - gn) < 0.02 and abs(m.alt - galt) < 1e-3


def _on_track(frame: LocalFrame, m: mavlink.MAVLink_message, motion: Motion) -> tuple[float, float]:
    """(distance off the straight track, altitude error given the along-track position) of an ADS-B report."""
    leg = motion.legs[0]
    east, north, _ = frame.to_enu(m.lat / 1e7, m.lon / 1e7, m.altitude / 1000.0)
    speed = math.hypot(leg.ve_mps, leg.vn_mps)
    ux, uy = leg.ve_mps / speed, leg.vn_mps / speed
    dx, dy = east - leg.east_m, north - leg.north_m
    t = (dx * ux + dy * uy) / speed
    return float(abs(dx * uy - dy * ux)), float(abs(m.altitude / 1000.0 - (leg.alt_m + leg.vu_mps * t)))


def test_adsb_vehicle_fields(live_scenario: Path) -> None:
    s = load_scenario(live_scenario)
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    good = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_HEADING
            | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN
            | mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID | mavlink.ADSB_FLAGS_VALID_SQUAWK)
    with simulator(live_scenario, "--udpin", "0", "--time-scale", "4") as sim:
        conn = connect(f"udpout:127.0.0.1:{sim.port('udpin')}")
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        msgs = collect(conn, of_type("ADSB_VEHICLE"), 8)
        conn.close()
    assert {m.get_srcSystem() for m in msgs} == {7}  # relayed by the first vehicle
    by_icao = {m.ICAO_address: m for m in msgs}
    a, b = by_icao[0xA1B2C3], by_icao[0x00BEEF]
    assert (a.callsign, a.altitude_type, a.hor_velocity, a.ver_velocity, a.squawk, a.emitter_type) == (
        "N123AB", mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC, 5000, 150, 4512, 1)
    assert a.flags & good == good
    assert b.altitude_type == mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH
    assert not b.flags & (mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY)
    assert b.flags & mavlink.ADSB_FLAGS_VALID_COORDS
    motions = {t.icao: Motion(t.motion.legs()) for t in s.traffic}
    for m in msgs:
        off_m, alt_err_m = _on_track(frame, m, motions[m.ICAO_address])
        assert off_m < 0.02 and alt_err_m < 0.01
    for m in (m for m in msgs if m.ICAO_address == 0xA1B2C3):  # heading = course, clockwise from north
        course, speed = math.radians(m.heading / 100.0), m.hor_velocity / 100.0
        ve, vn, _ = frame.velocity_to_frame(m.lat / 1e7, m.lon / 1e7, speed * math.cos(course),
                                            speed * math.sin(course), m.ver_velocity / 100.0)
        assert abs(ve - 50.0) < 0.02 and abs(vn) < 0.02


def test_adsb_on_request_and_udpout(live_scenario: Path) -> None:
    conn = connect("udpin:127.0.0.1:0")
    port = conn.port.getsockname()[1]
    with simulator(live_scenario, "--udpout", f"127.0.0.1:{port}", "--adsb-on-request", "--time-scale", "4"):
        wait_for(conn, of_type("HEARTBEAT", 7))
        assert not [m for m in drain(conn, 1.5) if m.get_type() == "ADSB_VEHICLE"]
        ack = request(conn, 7, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, 1_000_000)
        assert (ack.result, ack.target_system) == (mavlink.MAV_RESULT_ACCEPTED, GCS_SYSID)
        assert {m.ICAO_address for m in collect(conn, of_type("ADSB_VEHICLE"), 6)} == {0xA1B2C3, 0x00BEEF}
    conn.close()


def _free_base_port() -> int:
    """A port P with P, P+10, P+20 free (checked by binding them)."""
    for base in range(23000, 60000, 137):
        socks = []
        try:
            for i in range(3):
                sock = socket.socket()
                socks.append(sock)
                sock.bind(("127.0.0.1", base + 10 * i))
            return base
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise AssertionError("no free port range")


def test_tcp_base_gives_one_port_per_vehicle(live_scenario: Path) -> None:
    base = _free_base_port()
    with simulator(live_scenario, "--tcp-base", str(base), "--time-scale", "4") as sim:
        ports = [int(p) for p in sim.tokens["tcp-base"].split(",")]
        assert ports == [base, base + 10, base + 20]
        for port, sysid in zip(ports, (7, 8, 9), strict=True):
            conn = connect(f"tcp:127.0.0.1:{port}")
            request(conn, sysid, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200_000)
            msgs = drain(conn, 1.5)
            conn.close()
            assert {m.get_srcSystem() for m in msgs} == {sysid}
            assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= {m.get_type() for m in msgs}
            assert ("ADSB_VEHICLE" in {m.get_type() for m in msgs}) == (sysid == 7)


@pytest.mark.slow
def test_tcp_serves_one_client_at_a_time_and_survives_a_disconnect(live_scenario: Path) -> None:
    with simulator(live_scenario, "--tcp", "0", "--time-scale", "4") as sim:
        url = f"tcp:127.0.0.1:{sim.port('tcp')}"
        first = connect(url)
        request(first, 7, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200_000)
        second = connect(url)  # waits in the backlog while the first is served
        assert not drain(second, 1.0)
        first.port.sendall(random.Random(1).randbytes(300))  # garbage on the link costs nothing
        request(first, 8, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200_000)
        first.close()
        # the second is served now; the link's rates survive the reconnection (as ArduPilot's)
        assert wait_for(second, of_type("GLOBAL_POSITION_INT", 7))
        assert wait_for(second, of_type("GLOBAL_POSITION_INT", 8))
        second.close()
        third = connect(url)
        assert request(third, 9, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500_000).target_system == GCS_SYSID
        third.close()
        assert sim.proc.poll() is None


def test_sigterm_and_sigint_exit_cleanly_and_duration_ends_the_run() -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        with simulator(HEADON, "--tcp", "0") as sim:
            sim.proc.send_signal(sig)
            assert sim.proc.wait(timeout=WAIT_S) == 0
    with simulator(HEADON, "--udpin", "0", "--duration-s", "2", "--time-scale", "10") as sim:
        assert sim.proc.wait(timeout=WAIT_S) == 0
        assert (sim.tokens["vehicles"], sim.tokens["traffic"]) == ("1,2", "1")


def test_bad_scenario_and_busy_port_are_clear_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(HEADON.read_text().replace("speed_mps = 10.0", "speed_kts = 10.0", 1))
    run = subprocess.run([sys.executable, "-m", "sitl_fixtures.sim", str(bad), "--tcp", "0"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "vehicle[0].speed_kts" in run.stderr and "bad.toml" in run.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        run = subprocess.run([sys.executable, "-m", "sitl_fixtures.sim", str(HEADON), "--tcp",
                              str(taken.getsockname()[1])], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "listening on tcp" in run.stderr
