"""The live simulator's physics (sitl_fixtures.vehicle) and the ArduCopter personality, without sockets.

The simulator runs on a hand-driven clock here (its ``monotonic`` is injected), so every test is
exact and instant; the wire itself is tested with the real process in test_sim_ardupilot.py.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Iterator
from pathlib import Path

import pytest

from adapters.mav import mavlink
from sitl_fixtures.ardupilot import ArduCopter
from sitl_fixtures.autopilot import World
from sitl_fixtures.mission import MissionItem, MissionServer
from sitl_fixtures.motion import Leg, Motion, State
from sitl_fixtures.scenario import Scenario, parse_scenario
from sitl_fixtures.sim import Simulator, SimVehicle
from sitl_fixtures.vehicle import (
    TICK_S,
    TICKS_PER_S,
    Limits,
    Track,
    Velocity,
    cap_horizontal,
    step,
    stop_speed_mps,
    toward,
)
from sitl_fixtures.wire import station_frame

GCS = (245, 190)
HEAD = """
[scenario]
name = "unit"
duration_s = 600.0
[station]
lat_deg = 47.4
lon_deg = 8.5
alt_m = 400.0
"""


def vehicle(body: str) -> str:
    return HEAD + "[[vehicle]]\n" + body.strip() + "\n"


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Bench:
    """A simulator on a hand clock; ``msg()`` builds decoded messages from a GCS at (245, 190)."""

    def __init__(self, scenario: Scenario, tmp: Path | None = None) -> None:
        self.clock = Clock()
        self.truth_path = None if tmp is None else tmp / "truth.jsonl"
        self.sim = Simulator(scenario, monotonic=self.clock, truth_out=self.truth_path)
        self.sent: list[mavlink.MAVLink_message] = []
        self._mav = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])

    def v(self, i: int = 0) -> SimVehicle:
        return self.sim.vehicles[i]

    def ap(self, i: int = 0) -> ArduCopter:
        ap = self.sim.vehicles[i].autopilot
        assert isinstance(ap, ArduCopter)
        return ap

    def run_to(self, t_s: float) -> None:
        self.clock.t = t_s
        self.sim.advance(t_s)

    def states(self, t0: float, t1: float, i: int = 0) -> Iterator[State]:
        """Run tick by tick, yielding the state at each tick."""
        k = round(t0 * TICKS_PER_S)
        while k / TICKS_PER_S <= t1 + 1e-9:
            self.run_to(k / TICKS_PER_S)
            yield self.v(i).state_at(k / TICKS_PER_S)
            k += 1

    def decoded(self, msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
        return self._mav.decode(bytearray(msg.pack(self._mav)))

    def send(self, msg: mavlink.MAVLink_message, i: int = 0) -> bool | None:
        t = self.clock.t
        v = self.v(i)
        out = v.autopilot.handle(self.decoded(msg), t, v.state_at(t), self.sent.append, self.sent.append)
        self.sim._events(v)
        return out

    def command(self, command: int, *params: float, i: int = 0) -> int:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(mavlink.MAVLink_command_long_message(self.v(i).sysid, 1, command, 0, *p), i)
        ack = self.sent[-1]
        assert ack.get_type() == "COMMAND_ACK" and ack.command == command
        assert (ack.target_system, ack.target_component) == GCS
        return int(ack.result)

    def set_mode(self, mode: int, i: int = 0) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, i=i)

    def velocity(self, vn: float, ve: float, vd: float = 0.0, i: int = 0) -> bool | None:
        mask = 0b110111000111  # position, acceleration, yaw, yaw rate ignored
        return self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, self.v(i).sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0), i)


def bench(body: str, tmp: Path | None = None) -> Bench:
    return Bench(parse_scenario(vehicle(body)), tmp)


def speed(s: State) -> float:
    return math.hypot(s.ve_mps, s.vn_mps)


# ---- pure physics -------------------------------------------------------------------------

@pytest.mark.parametrize(("distance_m", "cruise_mps", "accel_mps2"),
                         [(100.0, 10.0, 2.5), (30.0, 5.0, 2.5), (77.3, 12.0, 1.0), (0.004, 0.1, 2.5), (500.0, 7.5, 0.7),
                          (5.0, 5.0, 2.5)])
def test_braking_stops_exactly_on_the_point_without_passing_it(distance_m: float, cruise_mps: float,
                                                               accel_mps2: float) -> None:
    lim = Limits(speed_mps=cruise_mps, accel_mps2=accel_mps2)
    leg = Leg(0.0, 0.0, 0.0, 100.0, cruise_mps, 0.0, 0.0)
    track = Track(leg)
    last_v, t = cruise_mps, 0.0
    for k in range(100_000):
        t = k / TICKS_PER_S
        s = track.state_at(t)
        assert s.east_m <= distance_m + 1e-7  # never passes it
        ve, vn, vu = step(s, toward(s, (distance_m, 0.0, 100.0), cruise_mps, lim), lim)
        assert last_v - ve <= accel_mps2 * TICK_S + 1e-12 and vn == 0.0 and vu == 0.0
        track.advance(t, (ve, vn, vu))
        last_v = ve
        if ve == 0.0 and s.east_m > 0.0:
            break
    assert track.state_at(t + 5.0).east_m == pytest.approx(distance_m, abs=1e-7)


def test_stop_speed_is_sqrt_2ad_in_discrete_time() -> None:
    a, dt = 2.5, TICK_S
    for m in (1, 2, 10, 80):  # from m·a·dt, braking a·dt a tick covers a·dt²·m(m+1)/2
        v = m * a * dt
        assert stop_speed_mps(a * dt * dt * m * (m + 1) / 2.0, a) == pytest.approx(v, rel=1e-12)
    assert stop_speed_mps(0.0, a) == 0.0 and stop_speed_mps(-1.0, a) == 0.0
    assert stop_speed_mps(1e-4, a) == pytest.approx(1e-4 / dt)  # the last tick lands on the point
    assert stop_speed_mps(100.0, a) < math.sqrt(2 * a * 100.0)


def test_step_is_a_vector_acceleration_limit() -> None:
    rng = random.Random(5)
    lim = Limits(accel_mps2=2.5, accel_z_mps2=1.0)
    for _ in range(500):
        s = State(0.0, 0.0, 0.0, 0.0, rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-2, 2))
        want = Velocity(rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-2, 2))
        ve, vn, vu = step(s, want, lim)
        assert math.hypot(ve - s.ve_mps, vn - s.vn_mps) <= 2.5 * TICK_S + 1e-12
        assert abs(vu - s.vu_mps) <= 1.0 * TICK_S + 1e-12
        # the change points at the wish: a turn is never sharper than asked
        dwant = (want.ve_mps - s.ve_mps, want.vn_mps - s.vn_mps)
        assert (ve - s.ve_mps) * dwant[1] - (vn - s.vn_mps) * dwant[0] == pytest.approx(0.0, abs=1e-9)
    s = State(0.0, 0.0, 0.0, 0.0, 3.0, 4.0, 0.0)
    assert step(s, Velocity(3.0, 4.0 + 1e-12), lim) == (3.0, 4.0, 0.0)  # a rounding-level change keeps the leg


def test_cap_horizontal_keeps_direction_and_vertical() -> None:
    assert cap_horizontal(Velocity(30.0, 40.0, 1.0), 10.0) == Velocity(6.0, 8.0, 1.0)
    assert cap_horizontal(Velocity(3.0, 4.0, 1.0), 10.0) == Velocity(3.0, 4.0, 1.0)


def test_toward_flies_the_3d_line_and_arrives_together() -> None:
    lim = Limits(speed_mps=10.0, speed_up_mps=2.5)
    track = Track(Leg(0.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.0))
    target = (300.0, 400.0, 160.0)  # 500 m away, 60 m up: 10 m/s needs 1.2 m/s of climb
    for k in range(3000):
        t = k / TICKS_PER_S
        s = track.state_at(t)
        if k > 200:  # once up to speed: on a straight line to the target, climbing at the rate it needs
            along = (s.east_m * 300.0 + s.north_m * 400.0) / 500.0
            assert abs(s.east_m * 400.0 - s.north_m * 300.0) / 500.0 < 1e-6
            if along < 400.0:
                remaining = 500.0 - along
                assert speed(s) == pytest.approx(10.0)
                assert s.vu_mps == pytest.approx(10.0 * (target[2] - s.alt_m) / remaining, rel=1e-6)
                assert s.alt_m == pytest.approx(100.0 + 60.0 * along / 500.0, abs=2.0)
        track.advance(t, step(s, toward(s, target, 10.0, lim), lim))
    end = track.state_at(3000 * TICK_S)
    assert (end.east_m, end.north_m, end.alt_m) == pytest.approx(target, abs=1e-6)
    steep = toward(State(0, 0, 0, 100, 0, 0, 0), (10.0, 0.0, 200.0), 10.0, lim, stop=False)
    assert steep.vu_mps == pytest.approx(2.5) and steep.ve_mps == pytest.approx(0.25)  # the climb limits it
    up = toward(State(0, 5.0, 5.0, 100, 0, 0, 0), (5.0, 5.0, 120.0), 10.0, lim)
    assert (up.ve_mps, up.vn_mps, up.vu_mps) == (0.0, 0.0, 2.5)  # straight up


def test_track_keeps_one_exact_leg_while_the_velocity_holds() -> None:
    track = Track(Leg(0.0, 1.0, 2.0, 3.0, 10.0, -5.0, 0.5))
    for k in range(1, 1000):
        assert not track.advance(k * TICK_S, (10.0, -5.0, 0.5))
    s = track.state_at(49.95)
    assert (s.east_m, s.north_m, s.alt_m) == (1.0 + 10.0 * 49.95, 2.0 - 5.0 * 49.95, 3.0 + 0.5 * 49.95)
    assert track.advance(50.0, (0.0, 0.0, 0.0))
    assert track.state_at(60.0).east_m == track.state_at(50.0).east_m == pytest.approx(501.0)


# ---- the analytic line, kept -------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["GUIDED", "AUTO"])
def test_cruise_flies_the_analytic_line_until_it_brakes_then_stops_on_the_goal(mode: str) -> None:
    b = bench(f"""
sysid = 1
mode = "{mode}"
start_m = [-300.0, 100.0]
goal_m = [500.0, -500.0]
speed_mps = 8.0
alt_m = 450.0
climb_mps = 0.5
""")
    analytic = Motion(b.sim.scenario.vehicles[0].motion.legs())
    arrive_s = 1000.0 / 8.0
    brake_s = 8.0 / 2.5 + 1.0  # v / a, and a tick's slack
    for s in b.states(0.0, arrive_s + 10.0):
        a = analytic.state_at(s.t_s)
        if s.t_s < arrive_s - brake_s:
            assert (s.east_m, s.north_m, s.alt_m) == pytest.approx((a.east_m, a.north_m, a.alt_m), abs=1e-7)
            assert (s.ve_mps, s.vn_mps, s.vu_mps) == pytest.approx((a.ve_mps, a.vn_mps, a.vu_mps), abs=1e-9)
    end = b.v().state_at(arrive_s + 10.0)
    assert (end.east_m, end.north_m, end.alt_m) == pytest.approx((500.0, -500.0, 450.0 + 0.5 * arrive_s), abs=1e-6)
    assert speed(end) == 0.0
    if mode == "AUTO":
        assert b.ap().mission_state == "complete" and b.ap().position_target() is None  # AUTO loiter
    else:
        assert b.ap().position_target() == pytest.approx((500.0, -500.0, 450.0 + 0.5 * arrive_s))


# ---- GUIDED ---------------------------------------------------------------------------------

def test_guided_velocity_accelerates_within_limits_is_capped_and_brakes_after_guid_timeout() -> None:
    b = bench("""
sysid = 1
mode = "AUTO"
start_m = [0.0, 0.0]
goal_m = [0.0, 2000.0]
speed_mps = 5.0
alt_m = 450.0
""")
    b.run_to(10.0)
    assert b.velocity(0.0, 20.0) is False  # not in GUIDED: ignored
    assert b.set_mode(4) == mavlink.MAV_RESULT_ACCEPTED and b.ap().mode == "GUIDED"
    assert b.ap().position_target() is None  # entered braking, no position target
    last = b.v().state_at(10.0)
    for k in range(1, 20 * 20):  # 20 s of setpoints at 20 Hz: 20 m/s east asked, 10 m/s (WPNAV_SPEED) flown
        t = (200 + k) / TICKS_PER_S
        b.run_to(t)
        assert b.velocity(0.0, 20.0) is True
        s = b.v().state_at(t)
        assert math.hypot(s.ve_mps - last.ve_mps, s.vn_mps - last.vn_mps) <= 2.5 * TICK_S + 1e-9
        last = s
    assert (last.ve_mps, last.vn_mps) == pytest.approx((10.0, 0.0), abs=1e-3)  # (its own east, not the station's)
    assert b.ap().position_target() is None  # never under velocity control
    t_last = b.clock.t
    held = list(b.states(t_last + TICK_S, t_last + 2.95))
    assert all(s.ve_mps == pytest.approx(10.0) for s in held)  # GUID_TIMEOUT is 3 s ...
    after = list(b.states(t_last + 3.0 + TICK_S, t_last + 12.0))
    assert after[0].ve_mps < 10.0 and after[-1].ve_mps == 0.0  # ... then it brakes to zero
    assert all(a.ve_mps - b_.ve_mps <= 2.5 * TICK_S + 1e-9 for a, b_ in itertools.pairwise(after))
    assert after[-1].east_m == b.v().state_at(t_last + 30.0).east_m  # and holds


def test_guided_position_target_local_and_global(tmp_path: Path) -> None:
    b = bench("""
sysid = 3
start_m = [100.0, 100.0]
velocity_mps = [0.0, 0.0]
alt_m = 450.0
""")
    mask = 0b110111111000  # position only
    assert b.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 3, 1, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mask, 50.0, -20.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert b.ap().position_target() == (80.0, 150.0, 460.0)  # north 50, east -20, up 10 from where it is
    b.run_to(60.0)
    s = b.v().state_at(60.0)
    assert (s.east_m, s.north_m, s.alt_m) == pytest.approx((80.0, 150.0, 460.0), abs=1e-6)
    frame = station_frame(b.sim.scenario.station)
    lat, lon = frame.geodetic_at_altitude(-200.0, 300.0, 430.0)
    assert b.send(mavlink.MAVLink_set_position_target_global_int_message(
        0, 3, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask, round(float(lat) * 1e7), round(float(lon) * 1e7),
        30.0, 0, 0, 0, 0, 0, 0, 0, 0))
    e, n, alt = b.ap().position_target() or (0.0, 0.0, 0.0)
    assert (e, n, alt) == pytest.approx((-200.0, 300.0, 430.0), abs=0.01)  # 30 m above home (the station)
    b.run_to(200.0)
    s = b.v().state_at(200.0)
    assert (s.east_m, s.north_m, s.alt_m) == pytest.approx((e, n, alt), abs=1e-6)
    # a frame it does not take: it stops
    assert not b.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 3, 1, mavlink.MAV_FRAME_BODY_NED, mask, 50.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert b.ap().position_target() is None


def test_takeoff_from_the_ground_and_arming_rules() -> None:
    b = bench("""
sysid = 5
on_ground = true
start_m = [0.0, 0.0]
velocity_mps = [0.0, 0.0]
alt_m = 450.0
""")
    ap = b.ap()
    assert (ap.armed, ap.landed, ap.landed_state()) == (False, True, mavlink.MAV_LANDED_STATE_ON_GROUND)
    hb = ap.heartbeat()
    assert hb.system_status == mavlink.MAV_STATE_STANDBY and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20.0) == mavlink.MAV_RESULT_FAILED  # disarmed
    assert b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert ap.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20.0) == mavlink.MAV_RESULT_ACCEPTED
    b.run_to(1.0)
    assert ap.landed_state() == mavlink.MAV_LANDED_STATE_TAKEOFF
    climb = list(b.states(1.0, 30.0))
    assert max(s.vu_mps for s in climb) == pytest.approx(2.5)  # WPNAV_SPEED_UP
    assert climb[-1].alt_m == pytest.approx(420.0, abs=1e-6) and ap.landed_state() == mavlink.MAV_LANDED_STATE_IN_AIR
    assert ap.position_target() == pytest.approx((0.0, 0.0, 420.0))  # holds the takeoff point
    assert ap.heartbeat().system_status == mavlink.MAV_STATE_ACTIVE
    assert b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_FAILED  # not in the air
    assert b.set_mode(9) == mavlink.MAV_RESULT_ACCEPTED  # LAND
    land = list(b.states(30.0, 90.0))
    assert min(s.vu_mps for s in land) == pytest.approx(-0.5)  # LAND_SPEED
    assert land[-1].alt_m == pytest.approx(400.0, abs=1e-6) and not ap.armed and ap.landed
    # AUTO refuses arming; a vehicle armed on the ground and left idle disarms after DISARM_DELAY
    assert b.set_mode(4) == mavlink.MAV_RESULT_ACCEPTED
    assert b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    b.run_to(b.clock.t + 11.0)
    assert not ap.armed


def test_auto_on_the_ground_needs_its_takeoff_item() -> None:
    b = bench("""
sysid = 6
mode = "AUTO"
on_ground = true
start_m = [0.0, 0.0]
goal_m = [200.0, 0.0]
speed_mps = 5.0
alt_m = 430.0
""")
    ap = b.ap()
    assert [i.command for i in ap.items] == [mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF,
                                             mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_NAV_WAYPOINT]
    assert b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED  # not in AUTO
    assert b.set_mode(4) == b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert b.set_mode(3) == mavlink.MAV_RESULT_ACCEPTED  # armed, landed, first item a takeoff: accepted
    b.run_to(120.0)
    s = b.v().state_at(120.0)
    assert (s.east_m, s.north_m, s.alt_m) == pytest.approx((200.0, 0.0, 430.0), abs=1e-6)
    assert ap.mission_state == "complete"
    waypoints = [e.fields["seq"] for e in ap.events if e.kind == "waypoint"]
    assert waypoints == [] or waypoints == [1, 3]  # (drained into the truth; see test_sim_truth)


# ---- AUTO -------------------------------------------------------------------------------------

def test_mission_passes_waypoints_within_the_radius_and_resumes_at_the_current_one(tmp_path: Path) -> None:
    b = bench("""
sysid = 2
mode = "AUTO"
start_m = [0.0, 0.0]
mission_m = [[200.0, 0.0], [200.0, 200.0], [0.0, 200.0]]
speed_mps = 6.0
alt_m = 450.0
""", tmp_path)
    ap = b.ap()
    assert ap.cur == 2 and ap.mission_speed_mps == 6.0  # seq 1 is the DO_CHANGE_SPEED
    b.run_to(50.0)
    assert ap.cur == 3  # passed the first corner
    # a GCS takes over: GUIDED, then back to AUTO: resumes the current waypoint (seq 3), from where it is
    assert b.set_mode(4) == mavlink.MAV_RESULT_ACCEPTED and ap.mission_state == "stopped"
    b.run_to(60.0)
    assert b.set_mode(3) == mavlink.MAV_RESULT_ACCEPTED and ap.cur == 3 and ap.mission_state == "running"
    assert ap.position_target() == pytest.approx((200.0, 200.0, 450.0))
    b.run_to(200.0)
    end = b.v().state_at(200.0)
    assert (end.east_m, end.north_m) == pytest.approx((0.0, 200.0), abs=1e-6) and ap.mission_state == "complete"
    b.sim.close()
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    reached = [line for line in lines if '"kind":"waypoint"' in line]
    assert [int(line.split('"seq":')[1].rstrip("}")) for line in reached] == [2, 3, 4]
    assert sum('"kind":"mission_complete"' in line for line in lines) == 1
    # a completed mission restarts from its first item when AUTO is entered again (ArduPilot's resume)


def test_mission_speed_is_capped_by_wpnav_speed_and_param_set_takes_effect() -> None:
    b = bench("""
sysid = 4
mode = "AUTO"
start_m = [0.0, 0.0]
goal_m = [0.0, 3000.0]
speed_mps = 12.0
wpnav_speed_mps = 8.0
alt_m = 450.0
""")
    b.run_to(20.0)
    assert b.v().state_at(20.0).vn_mps == pytest.approx(8.0)  # min(mission 12, WPNAV_SPEED 8)
    b.send(mavlink.MAVLink_param_set_message(4, 1, b"WPNAV_SPEED", 300.0, mavlink.MAV_PARAM_TYPE_REAL32))
    value = b.sent[-1]
    assert (value.get_type(), value.param_id, value.param_value, value.param_index) == (
        "PARAM_VALUE", "WPNAV_SPEED", 300.0, 65535)
    b.run_to(30.0)
    assert b.v().state_at(30.0).vn_mps == pytest.approx(3.0)
    b.send(mavlink.MAVLink_param_request_read_message(4, 1, b"WPNAV_ACCEL", -1))
    assert (b.sent[-1].param_value, b.sent[-1].param_index, b.sent[-1].param_type) == (
        250.0, 65535, mavlink.MAV_PARAM_TYPE_REAL32)
    b.send(mavlink.MAVLink_param_request_read_message(4, 1, b"", 0))
    assert (b.sent[-1].param_id, b.sent[-1].param_value, b.sent[-1].param_type, b.sent[-1].param_index) == (
        "SYSID_THISMAV", 4.0, mavlink.MAV_PARAM_TYPE_INT16, 0)
    n = len(b.sent)
    assert b.send(mavlink.MAVLink_param_set_message(4, 1, b"NO_SUCH_PARAM", 1.0, 9)) is False and len(b.sent) == n
    b.send(mavlink.MAVLink_param_request_list_message(4, 1))
    listed = b.sent[n:]
    assert [m.param_index for m in listed] == list(range(len(listed))) and {m.param_count for m in listed} == {
        len(listed)}
    assert {"WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_RADIUS", "GUID_TIMEOUT", "SYSID_THISMAV"} <= {
        m.param_id for m in listed}


def test_mode_changes_acks_and_refusals() -> None:
    b = bench("""
sysid = 7
start_m = [0.0, 0.0]
velocity_mps = [3.0, 0.0]
alt_m = 450.0
""")
    ap = b.ap()
    assert b.set_mode(3) == mavlink.MAV_RESULT_FAILED and ap.mode == "GUIDED"  # AUTO without a mission
    assert b.set_mode(42) == mavlink.MAV_RESULT_FAILED  # no such mode
    assert b.command(mavlink.MAV_CMD_DO_SET_MODE, 0, 5) == mavlink.MAV_RESULT_DENIED  # no CUSTOM_MODE flag
    assert b.set_mode(5) == mavlink.MAV_RESULT_ACCEPTED and ap.heartbeat().custom_mode == 5  # LOITER
    b.send(mavlink.MAVLink_set_mode_message(7, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0))  # SET_MODE message
    ack = b.sent[-1]
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (11, 0, *GCS)
    assert ap.mode == "STABILIZE" and not ap.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    modes = [(e.fields["mode"], e.fields["by"]) for e in ap.events if e.kind == "mode"]
    assert modes in ([], [("GUIDED", "scenario"), ("LOITER", "command"), ("STABILIZE", "command")])


def test_ignore_commands_reports_the_mode_but_flies_on() -> None:
    b = bench("""
sysid = 8
mode = "AUTO"
ignore_commands = true
start_m = [0.0, 0.0]
goal_m = [0.0, 1000.0]
speed_mps = 5.0
alt_m = 450.0
""")
    b.run_to(10.0)
    assert b.set_mode(4) == mavlink.MAV_RESULT_ACCEPTED and b.ap().mode == "GUIDED"
    assert b.ap().heartbeat().custom_mode == 4
    assert b.velocity(0.0, 5.0) is False  # ignored
    b.run_to(40.0)
    s = b.v().state_at(40.0)
    assert (s.ve_mps, s.vn_mps, s.north_m) == pytest.approx((0.0, 5.0, 200.0))  # still its mission


def test_pilot_takeover_switches_mode_and_flies_the_pilots_velocity() -> None:
    b = bench("""
sysid = 9
mode = "AUTO"
start_m = [0.0, 0.0]
goal_m = [0.0, 1000.0]
speed_mps = 5.0
alt_m = 450.0
pilot_takeover_s = 20.0
pilot_velocity_mps = [4.0, 0.0]
""")
    b.run_to(19.95)
    assert b.ap().mode == "AUTO"
    b.run_to(40.0)
    assert b.ap().mode == "STABILIZE"
    s = b.v().state_at(40.0)
    assert (s.ve_mps, s.vn_mps) == pytest.approx((4.0, 0.0))


def test_mission_server_upload_download_and_errors() -> None:
    items: list[MissionItem] = [MissionItem(16)]
    installed: list[int] = []

    def install(new: list[MissionItem], t: float) -> None:
        items[:] = new
        installed.append(len(new))

    server = MissionServer(lambda: items, lambda item: item, install, lambda: 1, busy_until_s=2.0)
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    other = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    out: list[mavlink.MAVLink_message] = []

    def dec(msg: mavlink.MAVLink_message, m: mavlink.MAVLink = mav) -> mavlink.MAVLink_message:
        return m.decode(bytearray(msg.pack(m)))

    def item(seq: int, m: mavlink.MAVLink = mav) -> mavlink.MAVLink_message:
        return dec(mavlink.MAVLink_mission_item_int_message(1, 1, seq, 6, 16, 0, 1, 0, 0, 0, 0, 474000000 + seq,
                                                            85000000, 30.0), m)

    assert server.handle(dec(mavlink.MAVLink_mission_count_message(1, 1, 3)), 1.0, out.append) is False
    assert (out[-1].get_type(), out[-1].type, out[-1].target_system) == ("MISSION_ACK", 4, 245)  # NO_SPACE
    assert server.handle(dec(mavlink.MAVLink_mission_count_message(1, 1, 3)), 2.5, out.append)
    assert (out[-1].get_type(), out[-1].seq, out[-1].target_system, out[-1].target_component) == (
        "MISSION_REQUEST_INT", 0, 245, 190)
    assert server.handle(dec(mavlink.MAVLink_mission_count_message(1, 1, 3), other), 2.6, out.append) is False
    assert out[-1].type == mavlink.MAV_MISSION_DENIED and out[-1].target_system == 200  # someone else: denied
    server.handle(item(0), 2.7, out.append)
    server.handle(item(2), 2.8, out.append)
    assert out[-1].type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    server.tick(3.0)
    assert out[-1].get_type() == "MISSION_ACK"
    server.tick(3.9)  # 1 s without the item: the request again
    assert (out[-1].get_type(), out[-1].seq) == ("MISSION_REQUEST_INT", 1)
    server.handle(item(1), 4.0, out.append)
    server.handle(item(2), 4.1, out.append)
    assert (out[-1].get_type(), out[-1].type) == ("MISSION_ACK", 0) and installed == [3]
    # download
    server.handle(dec(mavlink.MAVLink_mission_request_list_message(1, 1)), 5.0, out.append)
    assert (out[-1].get_type(), out[-1].count, out[-1].target_system) == ("MISSION_COUNT", 3, 245)
    server.handle(dec(mavlink.MAVLink_mission_request_int_message(1, 1, 2)), 5.1, out.append)
    assert (out[-1].get_type(), out[-1].seq, out[-1].x, out[-1].z) == ("MISSION_ITEM_INT", 2, 474000002, 30.0)
    server.handle(dec(mavlink.MAVLink_mission_request_message(1, 1, 1)), 5.2, out.append)
    assert out[-1].get_type() == "MISSION_ITEM" and out[-1].x == pytest.approx(47.4000001) and out[-1].current == 1
    server.handle(dec(mavlink.MAVLink_mission_request_int_message(1, 1, 9)), 5.3, out.append)
    assert out[-1].type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    # a stalled upload is cancelled after 8 s
    server.handle(dec(mavlink.MAVLink_mission_count_message(1, 1, 2)), 10.0, out.append)
    server.tick(18.5)
    assert (out[-1].get_type(), out[-1].type) == ("MISSION_ACK", mavlink.MAV_MISSION_OPERATION_CANCELLED)
    assert server.handle(dec(mavlink.MAVLink_mission_count_message(1, 1, 1, 1)), 20.0, out.append) is False
    assert out[-1].type == mavlink.MAV_MISSION_UNSUPPORTED  # fence / rally


def test_world_defaults_raise_wpnav_speed_for_fast_scenarios() -> None:
    s = parse_scenario(vehicle("""
sysid = 1
start_m = [0.0, 0.0]
goal_m = [1000.0, 0.0]
speed_mps = 15.0
alt_m = 450.0
"""))
    ap = ArduCopter(s.vehicles[0], World(station_frame(s.station), s.station, s.duration_s, TICK_S))
    assert ap.params["WPNAV_SPEED"] == 1500.0 and ap.limits().speed_mps == 15.0
