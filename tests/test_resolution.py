"""The resolution seam: confirmed conflicts among fleet vehicles become checked plans."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs.config import load_config
from gcs.lifecycle import ActiveConflict, Prediction
from gcs.resolution import PlanEvent, ResolutionHandler, clusters
from gcs.resolver import Intruder, Problem, UavState, plan_min_separation
from gcs.tracks import TrackSnapshot
from tests.resolver_sampling import sampled_min_separation

CONFIG = """
[detection]
horizontal_separation_m = 100.0
vertical_separation_m = 30.0
[fleet]
sysids = [1, 2, 3]
[resolver]
steps = 20
step_s = 6.0
separation_m = 120.0
"""


def conflict(a: str, b: str, confirmed: bool = True) -> ActiveConflict:
    p = Prediction(10.0, 20.0, 15.0, 0.0)
    return ActiveConflict(a, b, 0.0, 3, confirmed, p, 0.0, 10.0, 0.0)


def snapshot(tracks: dict[str, tuple[tuple[float, float], tuple[float, float], float]]) -> TrackSnapshot:
    ids = tuple(tracks)
    pos = np.array([tracks[t][0] for t in ids], dtype=float)
    vel = np.array([tracks[t][1] for t in ids], dtype=float)
    alt = np.array([tracks[t][2] for t in ids], dtype=float)
    zero = np.zeros(len(ids))
    return TrackSnapshot(100.0, ids, pos, alt, vel, zero, zero, ())


HEADON = {"sys:1": ((-600.0, 0.0), (10.0, 0.0), 100.0), "sys:2": ((600.0, 0.0), (-10.0, 0.0), 100.0)}


def problem_of(ev: PlanEvent, snap: TrackSnapshot, goals: dict[str, tuple[float, float]]) -> Problem:
    """Rebuild, independently of the handler, the problem its plan must satisfy."""
    cfg = load_config(CONFIG)
    uavs = []
    for u in ev.plan.uavs:
        k = snap.index(u.id)
        start = tuple(snap.pos_m[k])
        uavs.append(UavState(u.id, start, goals[u.id], 0.0, 10.0))
    intruders = tuple(Intruder(t, tuple(snap.pos_m[snap.index(t)]), tuple(snap.vel_mps[snap.index(t)]))
                      for t in ev.intruders)
    return Problem(tuple(uavs), intruders, cfg.resolver)


def test_clusters_are_connected_components_of_confirmed_conflicts() -> None:
    got = clusters([conflict("sys:1", "sys:2"), conflict("sys:3", "sys:2"), conflict("sys:7", "icao:ABCDEF"),
                    conflict("sys:8", "sys:9", confirmed=False)])
    assert got == [("icao:ABCDEF", "sys:7"), ("sys:1", "sys:2", "sys:3")]


def test_head_on_pair_gets_a_conflict_free_plan_to_their_goals() -> None:
    handler = ResolutionHandler(load_config(CONFIG))
    snap = snapshot(HEADON)
    goals = {"sys:1": (600.0, 0.0), "sys:2": (-600.0, 0.0)}
    c = conflict("sys:1", "sys:2")
    (ev,) = handler.on_confirmed(100.0, [c], [c], snap, goals)
    assert isinstance(ev, PlanEvent) and ev.cluster == ("sys:1", "sys:2") and ev.plan.feasible
    problem = problem_of(ev, snap, goals)
    assert plan_min_separation(problem, ev.plan) > 120.0
    assert sampled_min_separation(problem, ev.plan, dt_s=0.05) > 120.0
    for u in ev.plan.uavs:
        assert u.path_m[0] == pytest.approx(snap.pos_m[snap.index(u.id)])
    d = ev.to_dict()
    assert d["event"] == "plan" and d["feasible"] is True and json.loads(json.dumps(d)) == d
    # course (clockwise from north) and heading (seed: counter-clockwise from east) agree
    for u in d["uavs"]:
        for h, c_deg in zip(u["heading_deg"], u["course_deg"], strict=True):
            assert math.isclose((90.0 - h) % 360.0, c_deg, abs_tol=1e-3)


def test_intruders_are_kept_clear_and_fleet_outside_the_cluster_flies_on() -> None:
    handler = ResolutionHandler(load_config(CONFIG))
    tracks = dict(HEADON)
    tracks["icao:A1B2C3"] = ((0.0, -400.0), (0.0, 10.0), 110.0)  # crosses the meeting point, non-cooperative
    tracks["sys:3"] = ((0.0, 500.0), (0.0, -8.0), 90.0)  # fleet, not in the conflict: flies on
    tracks["sys:9"] = ((50.0, 50.0), (0.0, 0.0), 900.0)  # far above: no constraint
    snap = snapshot(tracks)
    goals = {"sys:1": (600.0, 0.0), "sys:2": (-600.0, 0.0)}
    c = conflict("sys:1", "sys:2")
    (ev,) = handler.on_confirmed(100.0, [c], [c], snap, goals)
    assert set(ev.intruders) == {"icao:A1B2C3", "sys:3"}
    assert ev.plan.feasible
    problem = problem_of(ev, snap, goals)
    assert sampled_min_separation(problem, ev.plan, dt_s=0.05) > 120.0


def test_without_a_target_the_goal_is_the_point_ahead_on_the_present_course() -> None:
    handler = ResolutionHandler(load_config(CONFIG))
    snap = snapshot(HEADON)
    c = conflict("sys:1", "sys:2")
    (ev,) = handler.on_confirmed(100.0, [c], [c], snap, {})
    horizon = 20 * 6.0
    goals = {"sys:1": (-600.0 + 10.0 * horizon, 0.0), "sys:2": (600.0 - 10.0 * horizon, 0.0)}
    assert ev.plan.feasible
    problem = problem_of(ev, snap, goals)
    assert sampled_min_separation(problem, ev.plan, dt_s=0.05) > 120.0
    assert ev.plan.total_delay_m == pytest.approx(sum(u.delay_m for u in ev.plan.uavs))


def test_no_plan_for_clusters_without_fleet_vehicles_or_without_a_fleet() -> None:
    c = conflict("icao:000001", "sys:5")
    snap = snapshot({"icao:000001": ((0, 0), (10, 0), 100), "sys:5": ((500, 0), (-10, 0), 100)})
    assert ResolutionHandler(load_config(CONFIG)).on_confirmed(100.0, [c], [c], snap, {}) == []
    c = conflict("sys:1", "sys:2")
    no_fleet = load_config(CONFIG.replace("sysids = [1, 2, 3]", "sysids = []"))
    assert ResolutionHandler(no_fleet).on_confirmed(100.0, [c], [c], snapshot(HEADON), {}) == ()
    disabled = load_config(CONFIG + "[resolution]\nenabled = false\n")
    assert ResolutionHandler(disabled).on_confirmed(100.0, [c], [c], snapshot(HEADON), {}) == ()


def test_a_fleet_vehicle_against_traffic_is_planned_alone() -> None:
    snap = snapshot({"sys:1": ((-600.0, 0.0), (10.0, 0.0), 100.0), "icao:ABCDEF": ((600.0, 0.0), (-10.0, 0.0), 100.0)})
    c = conflict("icao:ABCDEF", "sys:1")
    (ev,) = ResolutionHandler(load_config(CONFIG)).on_confirmed(100.0, [c], [c], snap, {"sys:1": (600.0, 0.0)})
    assert ev.cluster == ("sys:1",) and ev.intruders == ("icao:ABCDEF",) and ev.plan.feasible


def test_plans_are_deterministic() -> None:
    c = conflict("sys:1", "sys:2")
    goals = {"sys:1": (600.0, 0.0), "sys:2": (-600.0, 0.0)}
    a = ResolutionHandler(load_config(CONFIG)).on_confirmed(100.0, [c], [c], snapshot(HEADON), goals)
    b = ResolutionHandler(load_config(CONFIG)).on_confirmed(100.0, [c], [c], snapshot(HEADON), goals)
    assert [e.to_dict() for e in a] == [e.to_dict() for e in b]


def test_a_hovering_fleet_vehicle_without_target_is_an_obstacle_not_a_plan() -> None:
    """The resolver does not hover, so a fleet vehicle holding position with no target is not planned
    (it must not be "captured" and vanish from the separation constraints): the others keep clear of it."""
    snap = snapshot({"sys:1": ((-600.0, 0.0), (10.0, 0.0), 100.0), "sys:3": ((0.0, 0.0), (0.0, 0.0), 100.0)})
    c = conflict("sys:1", "sys:3")
    (ev,) = ResolutionHandler(load_config(CONFIG)).on_confirmed(100.0, [c], [c], snap, {"sys:1": (600.0, 0.0)})
    assert ev.cluster == ("sys:1",) and "sys:3" in ev.intruders and ev.plan.feasible
    problem = problem_of(ev, snap, {"sys:1": (600.0, 0.0)})
    assert sampled_min_separation(problem, ev.plan, dt_s=0.05) > 120.0
    # both hovering with no target: nothing to plan
    still = snapshot({"sys:1": ((-50.0, 0.0), (0.0, 0.0), 100.0), "sys:3": ((0.0, 0.0), (0.0, 0.0), 100.0)})
    assert ResolutionHandler(load_config(CONFIG)).on_confirmed(100.0, [c], [c], still, {}) == []
