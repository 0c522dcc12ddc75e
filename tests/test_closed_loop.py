"""The closed loop's decisions, in the pure core: takeover, conformance, release, letting go.

A hand-made world: two fleet copters head-on (sys:1, sys:2), a snapshot built directly,
the registry fed with the reports the translator would give.  No I/O.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from gcs.closed_loop import ClosedLoop, _min_distance
from gcs.config import load_config
from gcs.lifecycle import ActiveConflict, Prediction
from gcs.model import HeartbeatReport, ParamReport
from gcs.orders import Autopilot, OrderKind
from gcs.resolution import ResolutionHandler
from gcs.tracks import TrackSnapshot
from gcs.vehicles import VehicleRegistry, is_vehicle_heartbeat

T0 = 1_700_000_000.0
CONFIG = load_config("""
[detection]
horizontal_separation_m = 30.0
lookahead_s = 40.0
[fleet]
sysids = [1, 2]
[resolver]
step_s = 6.0
steps = 20
speeds_mps = [2.5, 5.0, 7.5]
separation_m = 36.0
iterations = 60
[resolution]
lead_s = 2.0
conformance_m = 8.0
conformance_cycles = 2
""")


def heartbeat(sysid: int, t: float, mode: str, armed: bool = True, autopilot: int = 3) -> HeartbeatReport:
    return HeartbeatReport(f"sys:{sysid}", t, sysid, 1, 2, autopilot, 217 if armed else 89, 0, 4, mode=mode,
                           armed=armed)


def snapshot(t: float, pos: dict[str, tuple[float, float]], vel: dict[str, tuple[float, float]]) -> TrackSnapshot:
    ids = tuple(pos)
    p = np.array([pos[i] for i in ids], dtype=float)
    v = np.array([vel[i] for i in ids], dtype=float)
    n = len(ids)
    arrays = [p, np.full(n, 100.0), v, np.zeros(n), np.zeros(n)]
    for a in arrays:
        a.flags.writeable = False
    return TrackSnapshot(t, ids, arrays[0], arrays[1], arrays[2], arrays[3], arrays[4], ())


def conflict(t: float) -> ActiveConflict:
    pred = Prediction(5.0, 20.0, 12.0, 0.0)
    return ActiveConflict("sys:1", "sys:2", t - 2, 3, True, pred, t, t + 5.0, 0.0)


GOALS = {"sys:1": (150.0, 0.0), "sys:2": (-150.0, 0.0)}


def taken_over(loop: ClosedLoop, reg: VehicleRegistry) -> float:
    """Both taken over for the head-on conflict at T0; 20 s later, both heard in GUIDED.  Returns that time."""
    c = conflict(T0)
    loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    t = T0 + 20.0
    for s in (1, 2):
        reg.ingest(heartbeat(s, t, "GUIDED"))
    return t


def spy_problems(loop: ClosedLoop) -> list[Any]:
    """The problems the loop's resolver is given from now on (the real resolver solves them)."""
    problems: list[Any] = []
    resolver = loop.planner.resolver

    class Spy:
        def solve(self, problem: Any, **kw: Any) -> Any:
            problems.append(problem)
            return resolver.solve(problem, **kw)

    loop.planner.resolver = Spy()  # type: ignore[assignment]
    return problems


@pytest.fixture
def world() -> tuple[ClosedLoop, VehicleRegistry]:
    reg = VehicleRegistry()
    for s in (1, 2):
        reg.ingest(heartbeat(s, T0, "AUTO"))
        reg.ingest(ParamReport(f"sys:{s}", T0, "WPNAV_SPEED", 600.0))
    return ClosedLoop(CONFIG, reg, ResolutionHandler(CONFIG)), reg


def head_on(t: float) -> TrackSnapshot:
    return snapshot(t, {"sys:1": (-60.0, 0.0), "sys:2": (60.0, 0.0)}, {"sys:1": (5.0, 0.0), "sys:2": (-5.0, 0.0)})


def test_vehicle_rule_and_limits(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    _, reg = world
    assert is_vehicle_heartbeat(2, 3, 1) and not is_vehicle_heartbeat(6, 8, 190) and not is_vehicle_heartbeat(2, 3, 154)
    v = reg.get("sys:1")
    assert v is not None and v.limits.max_speed_mps == pytest.approx(6.0) and v.autopilot is Autopilot.ARDUPILOT
    assert not reg.ingest(heartbeat(1, T0 - 1, "LOITER"))  # older than the one held


def test_confirmed_conflict_takes_over_with_speed_limits_and_a_lead(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    loop, reg = world
    c = conflict(T0)
    events, orders = loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    kinds = [e.to_dict()["event"] for e in events]
    assert kinds.count("plan") == 1 and kinds.count("command") == 2
    plan = next(e.to_dict() for e in events if e.to_dict()["event"] == "plan")
    assert plan["reason"] == "conflict" and plan["start"] == pytest.approx(T0 + 2.0)
    assert plan["feasible"]
    for u in plan["uavs"]:
        assert max(u["speed_mps"]) <= 6.0 + 1e-9  # WPNAV_SPEED 600 cm/s: never the 7.5 m/s option
    assert set(orders.vehicles) == {1, 2}
    for o in orders.vehicles.values():
        assert o.kind is OrderKind.COMMAND and o.restore_mode == "AUTO" and o.guided_mode == "GUIDED"
        assert o.setpoints[0].step == -1 and o.setpoints[0].t_end_s == pytest.approx(T0 + 2.0)  # the bridge
    v = reg.get("sys:1")
    assert v is not None and v.goal_held


def test_never_commands_outside_the_fleet_or_a_pilots_vehicle(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    loop, reg = world
    reg.ingest(heartbeat(2, T0 + 0.5, "STABILIZE"))  # the pilot has sys:2
    c = conflict(T0 + 1)
    events, orders = loop.on_cycle(T0 + 1, [c], [c], head_on(T0 + 1), GOALS)
    assert set(orders.vehicles) == {1}
    alarms = [e.to_dict() for e in events if e.to_dict()["event"] == "alarm"]
    assert alarms and alarms[0]["vehicle"] == "sys:2" and alarms[0]["reason"] == "not_commandable"
    plan = next(e.to_dict() for e in events if e.to_dict()["event"] == "plan")
    assert plan["cluster"] == ["sys:1"] and "sys:2" in plan["intruders"]


def test_pilot_taking_over_mid_plan_is_let_go_and_planned_around(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    loop, reg = world
    c = conflict(T0)
    loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    for s in (1, 2):
        reg.ingest(heartbeat(s, T0 + 1, "GUIDED"))
    loop.on_cycle(T0 + 1, [], [c], head_on(T0 + 1), GOALS)
    reg.ingest(heartbeat(2, T0 + 2, "STABILIZE"))
    events, orders = loop.on_cycle(T0 + 2, [], [c], head_on(T0 + 2), GOALS)
    d = [e.to_dict() for e in events]
    assert any(e["event"] == "alarm" and e["reason"] == "pilot_took_over" and e["vehicle"] == "sys:2" for e in d)
    assert orders.vehicles[2].kind is OrderKind.LET_GO  # never sent a mode change: the pilot has it
    replans = [e for e in d if e["event"] == "plan"]
    assert replans and replans[0]["reason"] == "non_cooperative" and replans[0]["cluster"] == ["sys:1"]
    assert "sys:2" in replans[0]["intruders"]


def test_a_vehicle_that_does_not_follow_is_planned_around_then_dropped(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    """Off its plan: the others are replanned around it and it is told to keep its velocity; when it
    does not do that either (it circles, whatever it is told), it is handed back and never commanded again."""
    loop, reg = world
    c = conflict(T0)
    loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    reasons: list[str | None] = []
    plans = []
    t = T0
    pos, heading = np.array([-60.0, 0.0]), 0.0
    for _ in range(25):
        t += 1.0
        heading += np.radians(20.0)
        vel = 8.0 * np.array([np.cos(heading), np.sin(heading)])
        pos = pos + vel
        for s_ in (1, 2):
            reg.ingest(heartbeat(s_, t, "GUIDED"))
        snap = snapshot(t, {"sys:1": (float(pos[0]), float(pos[1])), "sys:2": (60.0 - 5 * (t - T0), 0.0)},
                        {"sys:1": (float(vel[0]), float(vel[1])), "sys:2": (-5.0, 0.0)})
        events, orders = loop.on_cycle(t, [], [c], snap, GOALS)
        for e in events:
            d = e.to_dict()
            if d["event"] in ("plan", "alarm"):
                reasons.append(d.get("reason"))
            if d["event"] == "plan":
                plans.append(d)
        if 1 in orders.vehicles and orders.vehicles[1].kind is OrderKind.RELEASE:
            break
    assert reasons[:2] == ["off_plan", "conformance"]  # an alarm for the operator, and the replan
    assert plans[0]["cluster"] == ["sys:2"] and "sys:1" in plans[0]["intruders"]  # planned around it
    assert "non_conforming" in reasons
    assert orders.vehicles[1].kind is OrderKind.RELEASE  # it took GUIDED but not the setpoints: handed back
    reg.ingest(heartbeat(1, t + 1, "AUTO"))
    _, orders = loop.on_cycle(t + 1, [], [c], snap, GOALS)
    assert orders.vehicles[1].kind is OrderKind.LET_GO  # and never commanded again
    assert loop.why_not_commandable("sys:1", t + 1) == "non-cooperative (non_conforming)"


def test_release_when_the_straight_line_to_the_goal_is_clear(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    loop, reg = world
    c = conflict(T0)
    loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    t = T0 + 20.0  # well past each other, following their plans is not checked here
    for s in (1, 2):
        reg.ingest(heartbeat(s, t, "GUIDED"))
    loop.commanded["sys:1"].conformance_replans = 0
    snap = snapshot(t, {"sys:1": (100.0, 5.0), "sys:2": (-100.0, -5.0)}, {"sys:1": (5.0, 0.0), "sys:2": (-5.0, 0.0)})
    for plan in loop.plans.values():  # as if both flew their plans exactly: no conformance trouble
        plan.paths = {m: np.tile(snap.pos_m[snap.index(m)], (plan.steps + 1, 1)) for m in plan.members}
    events, orders = loop.on_cycle(t, [], [], snap, GOALS)
    released = [e.to_dict() for e in events if e.to_dict()["event"] == "release"]
    assert {r["vehicle"] for r in released} == {"sys:1", "sys:2"} and all(r["reason"] == "clear" for r in released)
    assert all(o.kind is OrderKind.RELEASE and o.restore_mode == "AUTO" for o in orders.vehicles.values())
    for s in (1, 2):
        reg.ingest(heartbeat(s, t + 1, "AUTO"))
    _, orders = loop.on_cycle(t + 1, [], [], snap, GOALS)
    assert not orders.vehicles and not loop.commanded
    v = reg.get("sys:1")
    assert v is not None and not v.goal_held


def test_two_released_together_are_each_judged_against_the_others_straight_path(
        world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    # Hovering on their plans they are 85 m apart, and each one's straight line to its goal passes 60 m from
    # where the other hovers; but flown together the two straight lines meet at the origin at t + 12 s.
    loop, reg = world
    t = taken_over(loop, reg)
    snap = snapshot(t, {"sys:1": (-60.0, 0.0), "sys:2": (0.0, -60.0)}, {"sys:1": (0.0, 0.0), "sys:2": (0.0, 0.0)})
    for plan in loop.plans.values():
        plan.paths = {m: np.tile(snap.pos_m[snap.index(m)], (plan.steps + 1, 1)) for m in plan.members}
    goals = {"sys:1": (60.0, 0.0), "sys:2": (0.0, 60.0)}
    events, orders = loop.on_cycle(t, [], [], snap, goals)
    released = [e.to_dict()["vehicle"] for e in events if e.to_dict()["event"] == "release"]
    assert released == ["sys:1"]  # sys:2 would meet it: it stays on its plan
    assert orders.vehicles[1].kind is OrderKind.RELEASE and orders.vehicles[2].kind is OrderKind.COMMAND


def test_shutdown_releases_everything(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    loop, _ = world
    c = conflict(T0)
    loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    events, orders = loop.shutdown(T0 + 1)
    assert {e.to_dict()["reason"] for e in events} == {"shutdown"}
    assert all(o.kind is OrderKind.RELEASE for o in orders.vehicles.values()) and len(orders.vehicles) == 2


def test_min_distance_is_exact_between_samples() -> None:
    own = np.array([[-10.0, 0.0], [10.0, 0.0]])  # crosses the origin at mid-interval
    other = np.array([[[0.0, -10.0], [0.0, 10.0]]])
    assert _min_distance(own, other) == pytest.approx(0.0, abs=1e-12)
    other = np.array([[[0.0, -7.0], [0.0, 13.0]]])  # closest at t = 0.6: 3 * sqrt(2) / ... exact value
    t = np.linspace(0, 1, 100001)
    d = np.hypot(-10 + 20 * t - 0.0, 0.0 - (-7 + 20 * t)).min()
    assert _min_distance(own, other) == pytest.approx(d, abs=1e-6)


def test_a_replan_starts_from_the_plan_in_flight(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    """The pilot takes sys:2: sys:1 is replanned, and the resolver is handed sys:1's plan in flight (from the
    step nearest the new plan's start) as the route to start from."""
    loop, reg = world
    problems = spy_problems(loop)
    c = conflict(T0)
    events, _ = loop.on_cycle(T0, [c], [c], head_on(T0), GOALS)
    first = next(e for e in events if e.to_dict()["event"] == "plan")
    assert problems[0].hints == ()  # nothing in flight yet
    flying = loop.plans[first.plan_id]

    def on_plan(t: float) -> TrackSnapshot:  # both where the plan has them, at its velocity
        pos = {m: flying.expected_m(m, t) for m in ("sys:1", "sys:2")}
        ahead = {m: flying.expected_m(m, t + 0.1) for m in pos}
        return snapshot(t, pos, {m: ((ahead[m][0] - pos[m][0]) / 0.1, (ahead[m][1] - pos[m][1]) / 0.1) for m in pos})

    for t in np.arange(T0 + 1, T0 + 5):
        for s in (1, 2):
            reg.ingest(heartbeat(s, float(t), "GUIDED"))
        loop.on_cycle(float(t), [], [c], on_plan(float(t)), GOALS)
    assert len(problems) == 1  # no replan while they fly it
    reg.ingest(heartbeat(1, T0 + 5, "GUIDED"))
    reg.ingest(heartbeat(2, T0 + 5, "STABILIZE"))
    events, _ = loop.on_cycle(T0 + 5, [], [c], on_plan(T0 + 5), GOALS)
    assert any(e.to_dict()["event"] == "plan" for e in events)
    hints = problems[-1].hints
    assert [h.id for h in hints] == ["sys:1"]
    old = next(u for u in first.plan.uavs if u.id == "sys:1")
    k = round(((T0 + 5 + 2.0) - (T0 + 2.0)) / 6.0)  # the new start (lead 2 s) against the old plan's step 0
    last = len(old.speed_mps) if old.arrived_step is None else old.arrived_step + 1
    assert k == 1
    assert hints[0].speed_mps == tuple(float(v) for v in old.speed_mps[k:last])
    assert hints[0].heading_rad == pytest.approx([np.deg2rad(h) for h in old.heading_deg[k:last]])


def test_a_vehicle_being_handed_back_is_planned_around_on_its_way_to_its_goal(
        world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    """sys:1 is handed back while it hovers, its goal 120 m east.  A plan made before the hand-back is confirmed
    must expect it to fly straight there and hold (what its release was judged on, and what its mission mode
    does), not to hover on at its present velocity."""
    loop, reg = world
    problems = spy_problems(loop)
    t = taken_over(loop, reg)
    pos = {"sys:1": (-60.0, 0.0), "sys:2": (0.0, -60.0)}
    still = {"sys:1": (0.0, 0.0), "sys:2": (0.0, 0.0)}
    snap = snapshot(t, pos, still)
    for plan in loop.plans.values():
        plan.paths = {m: np.tile(snap.pos_m[snap.index(m)], (plan.steps + 1, 1)) for m in plan.members}
    goals = {"sys:1": (60.0, 0.0), "sys:2": (0.0, 60.0)}
    events, _ = loop.on_cycle(t, [], [], snap, goals)
    assert [e.to_dict()["vehicle"] for e in events if e.to_dict()["event"] == "release"] == ["sys:1"]
    problems.clear()
    events = []  # sys:2 replanned (as a conformance replan would) while sys:1's hand-back is in flight
    loop._plan(t + 1, ("sys:1", "sys:2"), (("sys:1", "sys:2"),), "conformance", snapshot(t + 1, pos, still), goals,
               events)
    plans = [e.to_dict() for e in events if e.to_dict()["event"] == "plan"]
    assert plans and plans[-1]["cluster"] == ["sys:2"] and plans[-1]["intruders"] == ["sys:1"]
    x = next(x for x in problems[-1].intruders if x.id == "sys:1")
    vx, vy = x.velocity_mps
    assert vx > 1.0 and vy == pytest.approx(0.0, abs=1e-9)  # on its way east, not hovering on
    # where it is at the plan's start (lead 2 s): accelerated from rest at 2.5 m/s² (WPNAV_ACCEL's default) to vx
    assert vx / 2.5 <= 2.0 and x.start_m == pytest.approx((-60.0 + 0.5 * vx * vx / 2.5 + vx * (2.0 - vx / 2.5), 0.0))
    t_hold, v_hold = x.legs[-1]
    assert v_hold == (0.0, 0.0) and x.position_at(t_hold + 10.0) == pytest.approx((60.0, 0.0))
    watched = loop.plans[plans[-1]["plan_id"]].intruder_paths["sys:1"]
    assert watched == x  # and its deviation is judged along that path


def test_the_release_check_follows_the_turn_onto_the_line_to_the_goal(world: tuple[ClosedLoop, VehicleRegistry]) -> None:
    """sys:1 may be handed back towards its goal 300 m east while sys:2 hovers on its plan 45 m north of that line.
    Already flying east, it is clear (45 m > 36 m).  Flying north at 7.5 m/s it is not: turning east at its
    acceleration limit (2.5 m/s²) it first runs on about 14 m north, within 32 m of sys:2.  (The live test of a
    link that drops and returns lost separation, 27 m against 30 m, to two copters handed back at once that
    were each judged on an instant turn.)"""
    loop, reg = world
    t = taken_over(loop, reg)
    goals = {"sys:1": (300.0, 0.0), "sys:2": (10.0, -300.0)}
    pos = {"sys:1": (0.0, 0.0), "sys:2": (10.0, 45.0)}
    for vel, clear in (((5.0, 0.0), True), ((0.0, 7.5), False)):
        snap = snapshot(t, pos, {"sys:1": vel, "sys:2": (0.0, 0.0)})
        for plan in loop.plans.values():
            plan.paths = {m: np.tile(snap.pos_m[snap.index(m)], (plan.steps + 1, 1)) for m in plan.members}
        assert loop._straight_is_clear(loop.commanded["sys:1"], t, snap, goals) is clear, vel
