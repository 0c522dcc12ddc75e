"""Intent: another station's published plan changes how the planner models its vehicle.

The monitor ingests :class:`~gcs.model.IntentReport` into its :class:`~gcs.intents.IntentBook`;
the :class:`~gcs.resolution.ResolutionHandler` then keeps clear of that vehicle along the
plan's path.  The plans are judged by the independent referee (``tests/resolver_check.py``)
against the vehicle's TRUE path, written here from the intent by hand.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from resolver_check import check_plan

from gcs.closed_loop import ClosedLoop
from gcs.config import load_config
from gcs.counters import Counters
from gcs.intents import IntentBook, intent_intruder
from gcs.lifecycle import ActiveConflict, Prediction
from gcs.model import HeartbeatReport, IntentReport
from gcs.monitor import Monitor
from gcs.resolution import PlanEvent, ResolutionHandler
from gcs.tracks import TrackSnapshot
from gcs.vehicles import VehicleRegistry
from tests.test_event_schema import SCHEMA

T0 = 1_700_000_100.0  # the cycle (UNIX s)
CONFIG = """
[detection]
horizontal_separation_m = 500.0
vertical_separation_m = 30.0
[fleet]
sysids = [1]
[zenoh]
station = "A"
[resolver]
steps = 20
step_s = 60.0
separation_m = 1000.0
"""

# Our sys:1 flies east along y = 0 to (15 km, 0).  Station B's sys:1 ("sys:1@B") flies east 4 km south;
# B's plan (step 60 s, started 30 s ago) has it turn north 330 s from now, mid-step for us, and cross our
# lane at t0 + 730 s, where our vehicle flying straight at 15 m/s then is.  At constant velocity it never
# comes near.
OURS, THEIRS = "sys:1", "sys:1@B"
THEIR_PLAN = IntentReport(THEIRS, T0 - 1.0, "B", "sys:1@1700000069.000", T0 - 30.0, 60.0,
                          (0.0,) * 6 + (90.0,) * 14, (10.0,) * 20)
TRUE_PATH = """
[[intruder]]
id = "sys:1@B"
start_m = [7650.0, -4000.0]
velocity_mps = [10.0, 0.0]
legs = [{ t_s = 330.0, velocity_mps = [0.0, 10.0] }, { t_s = 1170.0, velocity_mps = [10.0, 0.0] }]
"""  # B's plan ends at t0 + 1170 s: from then on the track's own velocity


def _snapshot() -> TrackSnapshot:
    ids = (OURS, THEIRS)
    pos = np.array([[0.0, 0.0], [7650.0, -4000.0]])
    vel = np.array([[15.0, 0.0], [10.0, 0.0]])
    zero = np.zeros(2)
    return TrackSnapshot(T0, ids, pos, np.full(2, 100.0), vel, zero, zero, ())


def _conflict() -> ActiveConflict:
    return ActiveConflict(OURS, THEIRS, T0, 3, True, Prediction(700.0, 760.0, 730.0, 0.0), T0, 700.0, 0.0)


def _plan(handler: ResolutionHandler) -> PlanEvent:
    c = _conflict()
    (ev,) = handler.on_confirmed(T0, [c], [c], _snapshot(), {OURS: (15_000.0, 0.0)})
    assert isinstance(ev, PlanEvent)
    return ev


def _truth(resolver_steps: int = 20) -> str:
    return (f"[resolver]\nsteps = {resolver_steps}\nstep_s = 60.0\nseparation_m = 1000.0\n\n"
            '[[uav]]\nid = "sys:1"\nstart_m = [0.0, 0.0]\ngoal_m = [15000.0, 0.0]\nspeed_mps = 15.0\n'
            f"heading_deg = 0.0\n{TRUE_PATH}")


def _setup() -> tuple[Monitor, ResolutionHandler, Counters]:
    config = load_config(CONFIG)
    counters = Counters()
    handler = ResolutionHandler(config)
    return Monitor(config, counters, handler), handler, counters


def test_an_ingested_intent_changes_the_plans_intruder_model() -> None:
    monitor, handler, counters = _setup()
    blind = _plan(handler)
    assert blind.intruders == (THEIRS,) and blind.intents == ()
    assert "intents" not in blind.to_dict()  # the event's form is as before when no intent is used
    assert blind.models[0].legs == ()
    # without the intent the plan is straight, and cuts across B's vehicle's real path
    claims = {k: v for k, v in blind.plan.to_dict().items() if k not in ("feasible", "min_separation_m")}
    verdict = check_plan(_truth(), claims)  # (its own claims were about the constant-velocity model)
    assert not verdict.problems and not verdict.conflict_free

    monitor.ingest(THEIR_PLAN)
    assert len(monitor.intents) == 1
    aware = _plan(handler)
    assert aware.intruders == (THEIRS,) and aware.intents == (THEIRS,)
    assert aware.to_dict()["intents"] == [THEIRS]
    model = aware.models[0]
    assert model.start_m == (7650.0, -4000.0)  # the track's position at the problem's t0
    assert model.velocity_mps == pytest.approx((10.0, 0.0))
    assert [t for t, _ in model.legs] == pytest.approx([330.0, 1170.0])  # steps at one heading merge
    assert model.legs[0][1] == pytest.approx((0.0, 10.0), abs=1e-12)
    assert model.legs[1][1] == (10.0, 0.0)  # after B's plan: the track's own velocity
    assert aware.plan.feasible
    verdict = check_plan(_truth(), aware.plan.to_dict())
    assert not verdict.problems, verdict.problems
    assert verdict.conflict_free  # the referee, against the true path, in continuous time
    assert counters.total() == 0


def test_the_plan_event_with_intents_validates() -> None:
    monitor, handler, _ = _setup()
    monitor.ingest(THEIR_PLAN)
    body = _plan(handler).to_dict()
    assert not list(Draft202012Validator(SCHEMA).iter_errors(body))
    bad = body | {"intents": "sys:1@B"}
    assert list(Draft202012Validator(SCHEMA).iter_errors(bad))


def test_intents_for_our_own_fleet_are_ignored() -> None:
    monitor, handler, counters = _setup()
    # station B claims to know where OUR sys:1 is going: not taken
    monitor.ingest(IntentReport(OURS, T0 - 1.0, "B", "x", T0 - 30.0, 60.0, (90.0,) * 20, (10.0,) * 20))
    # and our own station's plans coming back over the network are not intents either
    monitor.ingest(IntentReport("sys:1@A", T0 - 1.0, "A", "x", T0 - 30.0, 60.0, (90.0,) * 20, (10.0,) * 20))
    assert len(monitor.intents) == 0
    assert counters["intent_own_fleet"] == 2
    assert _plan(handler).intents == ()


def test_withdrawn_and_ended_intents_are_gone() -> None:
    monitor, handler, _ = _setup()
    monitor.ingest(THEIR_PLAN)
    monitor.ingest(IntentReport(THEIRS, T0 - 0.5, "B", THEIR_PLAN.plan_id, T0 - 0.5, 0.0, (), ()))  # withdrawn
    assert len(monitor.intents) == 0
    assert _plan(handler).intents == ()
    monitor.ingest(THEIR_PLAN)  # older than the withdrawal: stale, not taken
    assert len(monitor.intents) == 0
    book = monitor.intents
    later = IntentReport(THEIRS, T0, "B", "p", T0 - 30.0, 60.0, (0.0, 90.0), (10.0, 10.0))
    assert book.ingest(later)
    assert THEIRS in book.live(T0 + 89.0)
    assert book.live(T0 + 90.0) == {}  # its last step ended: expired
    assert len(book) == 0


@pytest.mark.parametrize(("report", "why"), [
    (IntentReport(THEIRS, T0, "B", "p", T0, 60.0, (0.0, 1.0), (10.0,)), "headings but"),
    (IntentReport(THEIRS, T0, "B", "p", T0, 0.0, (0.0,), (10.0,)), "step_s"),
    (IntentReport(THEIRS, T0, "B", "p", T0, 60.0, (math.nan,), (10.0,)), "heading_deg"),
    (IntentReport(THEIRS, T0, "B", "p", T0, 60.0, (0.0,), (1e6,)), "speed_mps"),
    (IntentReport(THEIRS, T0, "B", "p", math.inf, 60.0, (0.0,), (10.0,)), "start_s"),
    (IntentReport("sys:1@C", T0, "B", "p", T0, 60.0, (0.0,), (10.0,)), "its own vehicles"),
    (IntentReport("icao:ABC123", T0, "B", "p", T0, 60.0, (0.0,), (10.0,)), "its own vehicles"),
])
def test_bad_intents_are_counted_and_ignored(report: IntentReport, why: str, caplog: pytest.LogCaptureFixture) -> None:
    counters = Counters()
    book = IntentBook({OURS}, "A", counters)
    assert not book.ingest(report)
    assert len(book) == 0 and counters["intent_bad"] == 1
    assert why in caplog.text


def test_intent_intruder_from_the_step_in_progress_to_the_tracks_own_velocity() -> None:
    # B's plan: started 30 s ago, 3 steps of 60 s: east, north, west (speeds 10, 5, 10)
    r = IntentReport(THEIRS, T0, "B", "p", T0 - 30.0, 60.0, (0.0, 90.0, 180.0), (10.0, 5.0, 10.0))
    x = intent_intruder(THEIRS, (1.0, 2.0), (3.0, 4.0), T0, r, horizon_s=1000.0)
    assert x.start_m == (1.0, 2.0) and x.velocity_mps == (10.0, 0.0)
    assert [t for t, _ in x.legs] == [30.0, 90.0, 150.0]
    assert [v for _, v in x.legs] == [pytest.approx((0.0, 5.0), abs=1e-12), pytest.approx((-10.0, 0.0), abs=1e-12),
                                      (3.0, 4.0)]
    assert x.position_at(200.0) == pytest.approx((1.0 + 300.0 - 600.0 + 150.0, 2.0 + 300.0 + 200.0))
    # a plan that starts later: the track's velocity until then; legs beyond the horizon are dropped
    late = IntentReport(THEIRS, T0, "B", "p", T0 + 100.0, 60.0, (90.0,) * 30, (10.0,) * 30)
    y = intent_intruder(THEIRS, (0.0, 0.0), (3.0, 4.0), T0, late, horizon_s=1200.0)
    assert y.velocity_mps == (3.0, 4.0) and [t for t, _ in y.legs] == [100.0]


LOOP_CONFIG = """
[detection]
horizontal_separation_m = 30.0
lookahead_s = 40.0
[fleet]
sysids = [1]
[zenoh]
station = "A"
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
"""


def _loop() -> tuple[ClosedLoop, ResolutionHandler]:
    config = load_config(LOOP_CONFIG)
    reg = VehicleRegistry()
    reg.ingest(HeartbeatReport(OURS, T0, 1, 1, 2, 3, 217, 0, 4, mode="AUTO", armed=True))
    handler = ResolutionHandler(config)
    return ClosedLoop(config, reg, handler), handler


def _loop_snap(t: float, theirs: tuple[float, float], vel: tuple[float, float]) -> TrackSnapshot:
    """Ours at (-60 + 5 t, 0) eastbound at 5 m/s; B's vehicle as given."""
    arrays = [np.array([[-60.0 + 5.0 * t, 0.0], theirs]), np.full(2, 100.0), np.array([[5.0, 0.0], vel]),
              np.zeros(2), np.zeros(2)]
    return TrackSnapshot(T0 + t, (OURS, THEIRS), *arrays, ())


LOOP_CONFLICT = ActiveConflict(OURS, THEIRS, T0 - 2, 3, True, Prediction(5.0, 20.0, 12.0, 0.0), T0, T0 + 5.0, 0.0)


def test_closed_loop_watches_a_vehicle_on_a_published_plan_along_that_plan() -> None:
    """A foreign vehicle that turns as its station published is not 'off its course'; one that does
    not turn is (it is then replanned around, as any intruder off its predicted course)."""
    loop, handler = _loop()
    # B's vehicle flies east 40 m south of our lane, its plan (started 3 s ago, 6 s steps) turns it north
    # 9 s from now
    intent = IntentReport(THEIRS, T0, "B", "p", T0 - 3.0, 6.0, (0.0, 0.0) + (90.0,) * 10, (5.0,) * 12)
    assert handler.intents.ingest(intent)

    def where(t: float, turns: bool) -> tuple[float, float]:
        return (5.0 * t, -40.0) if t < 9.0 or not turns else (45.0, -40.0 + 5.0 * (t - 9.0))

    def snap(t: float, turns: bool) -> TrackSnapshot:
        return _loop_snap(t, where(t, turns), (5.0, 0.0) if t < 9.0 or not turns else (0.0, 5.0))

    c = LOOP_CONFLICT
    events, _ = loop.on_cycle(T0, [c], [c], snap(0.0, True), {OURS: (150.0, 0.0)})
    (ev,) = [e for e in events if isinstance(e, PlanEvent)]
    assert ev.intents == (THEIRS,) and ev.to_dict()["intents"] == [THEIRS]
    plan = loop.plans[ev.plan_id]
    for turns, deviates in ((True, False), (False, True)):
        replan: dict[str, str] = {}
        plan.intruder_off.clear()
        for t in np.arange(1.0, 30.0, 1.0):
            loop._watch_intruders(plan, T0 + t, snap(float(t), turns), replan)
        assert (replan.get(plan.id) == "intruder_deviation") is deviates


def test_release_check_flies_a_foreign_vehicle_along_its_published_plan() -> None:
    """Whether our vehicle may fly straight to its goal (to be released) is judged with B's vehicle on
    its published path: it turns north into our lane, which at constant velocity it never reaches."""
    loop, handler = _loop()
    c = LOOP_CONFLICT
    loop.on_cycle(T0, [c], [c], _loop_snap(0.0, (0.0, -40.0), (5.0, 0.0)), {OURS: (150.0, 0.0)})
    ours = loop.commanded[OURS]
    # B's vehicle 60 m south, westbound at 5 m/s; its plan: 6 s on, then north at 8 m/s across our lane
    snap = _loop_snap(1.0, (60.0, -60.0), (-5.0, 0.0))
    goals = {OURS: (150.0, 0.0)}
    assert loop._straight_is_clear(ours, T0 + 1.0, snap, goals)  # at constant velocity: 60 m > 36 m, clear
    assert handler.intents.ingest(IntentReport(THEIRS, T0 + 1.0, "B", "p", T0 + 1.0, 6.0, (180.0, 90.0), (5.0, 8.0)))
    assert not loop._straight_is_clear(ours, T0 + 1.0, snap, goals)  # along its plan: 17.5 m at t + 13.5 s


def _station(name: str) -> str:
    return CONFIG.replace('station = "A"', f'station = "{name}"')


def test_station_bs_own_avoidance_reaches_our_plan_through_the_subscriber() -> None:
    """End to end in the core: station B's planner turns its sys:1 away from a target only B sees; B's plan
    event, as published, goes through our Zenoh subscriber (validated, no session) into our monitor; our
    plan then keeps clear of B's vehicle along B's planned path (the referee, against B's path points),
    where the constant-velocity model flies us within 700 m of it."""
    from adapters.zenoh_session import ENCODING
    from adapters.zenoh_sub import ZenohSubscriber

    # station B, 5 s ago (within detection.track_timeout_s, as the subscriber requires): its sys:1 eastbound 1.6 km south of our lane, head-on with a target just south
    ago = 5.0
    tb = T0 - ago
    b_snap = TrackSnapshot(tb, ("sys:1", "icao:ABCDEF"), np.array([[7350.0, -1600.0], [15350.0, -2100.0]]),
                           np.full(2, 100.0), np.array([[15.0, 0.0], [-10.0, 0.0]]), np.zeros(2), np.zeros(2), ())
    c = ActiveConflict("icao:ABCDEF", "sys:1", tb, 3, True, Prediction(300.0, 400.0, 350.0, 0.0), tb, 300.0, 0.0)
    (b_plan,) = ResolutionHandler(load_config(_station("B"))).on_confirmed(tb, [c], [c], b_snap,
                                                                          {"sys:1": (37_350.0, -1600.0)})
    published = b_plan.to_dict()
    path = np.array(published["uavs"][0]["path_m"])
    assert published["uavs"][0]["arrived_step"] is None and max(path[:, 1]) > -1000.0  # B turned north
    # here, at T0: our sys:1 westbound on y = 0; B's vehicle where its plan has it
    v0 = (path[1] - path[0]) / 60.0
    theirs = path[0] + v0 * ago
    snap = TrackSnapshot(T0, (OURS, THEIRS), np.array([[22_000.0, 0.0], theirs]), np.full(2, 100.0),
                         np.array([[-15.0, 0.0], v0]), np.zeros(2), np.zeros(2), ())
    config = load_config(CONFIG)
    counters = Counters()
    handler = ResolutionHandler(config)
    monitor = Monitor(config, counters, handler)
    ca = _conflict()

    def plan() -> PlanEvent:
        (ev,) = handler.on_confirmed(T0, [ca], [ca], snap, {OURS: (5000.0, 0.0)})
        assert isinstance(ev, PlanEvent)
        return ev

    blind = plan()
    sub = ZenohSubscriber(config.zenoh, counters, timeout_s=config.detection.track_timeout_s)
    assert sub.offer("gcs/B/plans/sys:1", False, json.dumps(published).encode(), ENCODING)
    for report in sub.drain(T0):
        monitor.ingest(report)
    aware = plan()
    assert aware.intents == (THEIRS,) and blind.intents == ()
    # B's vehicle's true path, from B's published points (after B's plan: its track's velocity)
    legs = [f"{{ t_s = {60.0 * k - ago!r}, velocity_mps = [{float(d[0]) / 60.0!r}, {float(d[1]) / 60.0!r}] }}"
            for k, d in enumerate(np.diff(path, axis=0)) if k >= 1]
    legs.append(f"{{ t_s = {60.0 * 20 - ago!r}, velocity_mps = [{float(v0[0])!r}, {float(v0[1])!r}] }}")
    truth = (f"[resolver]\nsteps = 20\nstep_s = 60.0\nseparation_m = 1000.0\n\n"
             '[[uav]]\nid = "sys:1"\nstart_m = [22000.0, 0.0]\ngoal_m = [5000.0, 0.0]\nspeed_mps = 15.0\n'
             f'heading_deg = 180.0\n\n[[intruder]]\nid = "sys:1@B"\nstart_m = [{float(theirs[0])!r}, '
             f"{float(theirs[1])!r}]\nvelocity_mps = [{float(v0[0])!r}, {float(v0[1])!r}]\nlegs = [{', '.join(legs)}]\n")

    def judged(ev: PlanEvent) -> float:
        claims = {k: v for k, v in ev.plan.to_dict().items() if k not in ("feasible", "min_separation_m")}
        verdict = check_plan(truth, claims)
        assert not verdict.problems, verdict.problems
        return min(verdict.min_separation_m, verdict.sampled_min_separation_m)

    assert judged(blind) < 1000.0 < judged(aware)
    assert aware.plan.feasible
