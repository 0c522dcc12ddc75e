"""Px4Uplink through real MAVSDK against the simulator's PX4 personality, a real process on loopback.

The simulator runs 3 PX4-like vehicles flying missions (``--time-scale``), each serving its MAVSDK
link PX4-SITL style (``--mavsdk-udp-base``: the k-th sends to BASE + k); the uplink listens on those
ports with fleet = {1, 2}, so system 3 is reachable but not ours.  The referee is the simulator's
truth (``--truth-out``: every tick's state and mode, every mode change with who made it, every
command received).  Waits are bounded loops (a failure, not a measurement); no assertion is on timing.
"""

from __future__ import annotations

import contextlib
import random
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from adapters.clock import ScaledClock
from adapters.uplink_px4 import Phase, Px4Uplink
from gcs.errors import LinkError
from gcs.events import AckEvent, AlarmEvent
from gcs.orders import Autopilot, OrderKind, Orders, Setpoint, VehicleOrder
from sitl_fixtures import referee

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SCALE = 3.0
WAIT_S = 40.0  # generous bound for anything to happen (wall seconds)
MAVSDK_SYSID = 245

SCENARIO = """
[scenario]
name = "px4-uplink-test"
duration_s = 900.0
[station]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[[vehicle]]
sysid = 1
autopilot = "px4"
mode = "MISSION"
start_m = [0.0, 0.0]
goal_m = [3000.0, 0.0]
speed_mps = 5.0
alt_m = 538.0
[[vehicle]]
sysid = 2
autopilot = "px4"
mode = "MISSION"
start_m = [0.0, 300.0]
goal_m = [-3000.0, 300.0]
speed_mps = 5.0
alt_m = 548.0
[[vehicle]]
sysid = 3
autopilot = "px4"
mode = "MISSION"
start_m = [0.0, -300.0]
goal_m = [0.0, -3000.0]
speed_mps = 5.0
alt_m = 558.0
"""


class Rig:
    """The uplink, its clock and events, and the simulator process."""

    def __init__(self, uplink: Px4Uplink, clock: ScaledClock, events: list[Any], sim: subprocess.Popen[str],
                 truth_path: Path) -> None:
        self.uplink, self.clock, self.events, self.sim, self.truth_path = uplink, clock, events, sim, truth_path

    def order(self, sysid: int, kind: OrderKind, setpoints: tuple[Setpoint, ...] = (),
              restore_mode: str = "MISSION") -> VehicleOrder:
        return VehicleOrder(sysid, 1, Autopilot.PX4, kind, "plan-1", restore_mode, "OFFBOARD", setpoints)

    def fly(self, vel_north_mps: float, vel_east_mps: float, course_deg: float, for_s: float = 600.0
            ) -> tuple[Setpoint, ...]:
        t = self.clock.now_s()
        return (Setpoint(t, t + for_s, vel_north_mps, vel_east_mps, course_deg,
                         (vel_north_mps ** 2 + vel_east_mps ** 2) ** 0.5, 0),)

    def wait(self, what: str, pred: Callable[[], bool]) -> None:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if pred():
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}: {[self.uplink.status(s) for s in (1, 2)]}")

    def phase(self, sysid: int) -> Phase | None:
        st = self.uplink.status(sysid)
        return None if st is None else st.phase

    def sleep_sim(self, seconds: float) -> None:
        """Let ``seconds`` of clock (= sim) time pass."""
        end = self.clock.now_s() + seconds
        while self.clock.now_s() < end:
            time.sleep(0.05)

    def truth(self) -> referee.RunTruth:
        if self.sim.poll() is None:
            self.sim.terminate()
        assert self.sim.wait(timeout=WAIT_S) == 0
        return referee.load_truth(self.truth_path)


@contextlib.contextmanager
def rig(tmp_path: Path, scenario_text: str = SCENARIO, **uplink_kwargs: Any) -> Iterator[Rig]:
    scenario = tmp_path / "px4.toml"
    scenario.write_text(scenario_text)
    truth = tmp_path / "truth.jsonl"
    clock = ScaledClock(SCALE)
    events: list[Any] = []
    uplink: Px4Uplink | None = None
    for _ in range(20):  # three consecutive free ports, bound by the uplink itself
        base = random.randrange(20000, 60000)
        candidate = Px4Uplink([1, 2], [f"udpin://127.0.0.1:{base + k}" for k in range(3)], clock,
                              on_event=events.append, **uplink_kwargs)
        try:
            candidate.start()
        except LinkError:
            continue
        uplink = candidate
        break
    assert uplink is not None, "no three consecutive free UDP ports"
    sim: subprocess.Popen[str] | None = None
    try:
        sim = subprocess.Popen([sys.executable, "-m", "sitl_fixtures.sim", str(scenario), "--mavsdk-udp-base",
                                f"127.0.0.1:{base}", "--time-scale", str(SCALE), "--truth-out", str(truth)],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = sim.stdout.readline() if sim.stdout else ""
        assert line.startswith("READY "), f"simulator did not start: {line!r}"
        assert f"mavsdk=127.0.0.1:{base}@" in line
        yield Rig(uplink, clock, events, sim, truth)
    finally:
        uplink.stop()
        if sim is not None:
            if sim.poll() is None:
                sim.terminate()
            sim.communicate(timeout=WAIT_S)


def mode_changes(truth: referee.RunTruth, track: str) -> list[tuple[str, str]]:
    return [(e["mode"], e["by"]) for e in truth.of_kind("mode") if e["id"] == track]


def offboard_velocity(truth: referee.RunTruth, track: str) -> tuple[float, float]:
    """(north, east) m/s of ``track`` over its last tick in OFFBOARD (positions are exact and linear per tick)."""
    s = truth.tracks[track]
    idx = [i for i, m in enumerate(s.modes) if m == "OFFBOARD" and i > 0 and s.modes[i - 1] == "OFFBOARD"]
    assert idx, f"{track} never flew OFFBOARD"
    i = idx[-1]
    dt = float(s.t_s[i] - s.t_s[i - 1])
    return float(s.n_m[i] - s.n_m[i - 1]) / dt, float(s.e_m[i] - s.e_m[i - 1]) / dt


def final_velocity(truth: referee.RunTruth, track: str) -> tuple[float, float]:
    s = truth.tracks[track]
    dt = float(s.t_s[-1] - s.t_s[-2])
    return float(s.n_m[-1] - s.n_m[-2]) / dt, float(s.e_m[-1] - s.e_m[-2]) / dt


def acks(events: list[Any], vehicle: str) -> list[str]:
    return [e.result for e in events if isinstance(e, AckEvent) and e.vehicle == vehicle]


def test_takeover_flies_the_velocity_release_resumes_the_mission_let_go_sends_nothing(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        up = r.uplink
        up.apply(Orders(r.clock.now_s(), {
            1: r.order(1, OrderKind.COMMAND, r.fly(3.0, 0.0, 0.0)),  # north at 3 m/s (it flew east)
            2: r.order(2, OrderKind.COMMAND, r.fly(0.0, 2.0, 90.0)),  # east at 2 m/s (it flew west)
            3: r.order(3, OrderKind.COMMAND, r.fly(1.0, 1.0, 45.0)),  # not in the fleet: refused
        }))
        r.wait("both in OFFBOARD", lambda: r.phase(1) is Phase.ACTIVE and r.phase(2) is Phase.ACTIVE)
        r.sleep_sim(12.0)  # long enough to reach the commanded velocities (3 m/s² limit)
        assert r.phase(1) is Phase.ACTIVE and r.phase(2) is Phase.ACTIVE
        up.apply(Orders(r.clock.now_s(), {1: r.order(1, OrderKind.RELEASE), 2: r.order(2, OrderKind.LET_GO)}))
        r.wait("the hand-back and the let-go", lambda: r.phase(1) is Phase.IDLE and r.phase(2) is Phase.IDLE)
        sent_to_2 = up.sent_to(2)
        r.sleep_sim(6.0)  # long enough for PX4's COM_OF_LOSS_T failsafe on vehicle 2
        assert up.sent_to(2) == sent_to_2  # LET_GO: nothing more addressed to it left the uplink
        assert up.sent_to(3) == 0
        status1 = up.status(1)
        assert status1 is not None and status1.releases == 1
        assert up.counters["uplink_refused_sysid"] >= 1
        truth = r.truth()

    # vehicle 1: taken over, flew north at 3 m/s, handed back straight into its mission (no HOLD between)
    assert mode_changes(truth, "sys:1") == [("MISSION", "scenario"), ("OFFBOARD", "command"), ("MISSION", "command")]
    vn, ve = offboard_velocity(truth, "sys:1")
    assert abs(vn - 3.0) < 0.05 and abs(ve) < 0.05
    assert truth.tracks["sys:1"].modes[-1] == "MISSION" and final_velocity(truth, "sys:1")[1] > 4.0  # east again
    # vehicle 2: flew east at 2 m/s; after LET_GO no command came: PX4's own failsafe put it in HOLD
    assert mode_changes(truth, "sys:2") == [("MISSION", "scenario"), ("OFFBOARD", "command"), ("HOLD", "failsafe")]
    vn, ve = offboard_velocity(truth, "sys:2")
    assert abs(ve - 2.0) < 0.05 and abs(vn) < 0.05
    to_2 = referee.received(truth, target_system=2)
    assert len(to_2) <= sent_to_2
    assert [e["command"] for e in to_2 if e["msg"] == "COMMAND_LONG" and e["command"] == 176] == [176]
    # vehicle 3 is not in the fleet: nothing at all reached it, not even MAVSDK's own requests
    assert referee.received(truth, target_system=3) == []
    assert mode_changes(truth, "sys:3") == [("MISSION", "scenario")]
    # every command came from MAVSDK's ids and was acknowledged as accepted
    assert all(e["src_system"] == MAVSDK_SYSID for e in referee.received(truth))
    assert acks(r.events, "sys:1") == ["ACCEPTED", "ACCEPTED"]


def test_refused_takeover_is_retried_and_stop_releases_every_vehicle(tmp_path: Path) -> None:
    """With no pre-stream PX4 refuses OFFBOARD (the setpoint stream is younger than 1 s): the uplink backs
    off and asks again.  stop() then hands both back, each in its own restore mode (RTL: a DO_SET_MODE through
    MavlinkDirect; HOLD: Offboard.stop)."""
    with rig(tmp_path, prestream_s=0.0) as r:
        up = r.uplink
        up.apply(Orders(r.clock.now_s(), {1: r.order(1, OrderKind.COMMAND, r.fly(0.0, -2.0, 270.0), "RTL"),
                                          2: r.order(2, OrderKind.COMMAND, r.fly(-2.0, 0.0, 180.0), "HOLD")}))
        r.wait("both in OFFBOARD", lambda: r.phase(1) is Phase.ACTIVE and r.phase(2) is Phase.ACTIVE)
        r.sleep_sim(3.0)
        up.stop()  # what SIGTERM does: hand back, then close MAVSDK
        assert r.phase(1) is Phase.IDLE and r.phase(2) is Phase.IDLE
        truth = r.truth()

    for vehicle in ("sys:1", "sys:2"):
        results = acks(r.events, vehicle)
        assert results[0] != "ACCEPTED" and "ACCEPTED" in results  # refused first, accepted on a retry
    assert mode_changes(truth, "sys:1")[-2:] == [("OFFBOARD", "command"), ("RTL", "command")]  # MavlinkDirect
    assert mode_changes(truth, "sys:2")[-2:] == [("OFFBOARD", "command"), ("HOLD", "command")]
    refused = [e for e in referee.received(truth, command=176, target_system=1) if not e["accepted"]]
    assert refused  # the simulator's record: a DO_SET_MODE it did not accept
    assert referee.received(truth, target_system=3) == []


def test_a_pilot_taking_over_is_dropped_not_fought(tmp_path: Path) -> None:
    """Vehicle 2's pilot switches to POSCTL mid-command: the uplink stops streaming, raises an alarm, and
    never asks for OFFBOARD again, although the order still says COMMAND."""
    text = SCENARIO.replace('alt_m = 548.0\n', 'alt_m = 548.0\npilot_takeover_s = 45.0\npilot_mode = "POSCTL"\n')
    with rig(tmp_path, text) as r:
        up = r.uplink
        up.apply(Orders(r.clock.now_s(), {2: r.order(2, OrderKind.COMMAND, r.fly(0.0, 2.0, 90.0))}))
        r.wait("OFFBOARD", lambda: r.phase(2) is Phase.ACTIVE)
        r.wait("the pilot's POSCTL noticed", lambda: r.phase(2) is Phase.DROPPED)
        sent = up.sent_to(2)
        r.sleep_sim(6.0)
        assert up.sent_to(2) == sent and r.phase(2) is Phase.DROPPED
        truth = r.truth()
    assert mode_changes(truth, "sys:2") == [("MISSION", "scenario"), ("OFFBOARD", "command"), ("POSCTL", "pilot")]
    alarms = [e for e in r.events if isinstance(e, AlarmEvent)]
    assert [(a.vehicle, a.reason) for a in alarms] == [("sys:2", "pilot_took_over")]

