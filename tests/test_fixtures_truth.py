"""Ground truth: analytic conflict intervals, against closed forms and dense sampling."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_fixtures.motion import Leg, Motion, constant_velocity, fly_to_goal
from sitl_fixtures.scenario import load_scenario
from sitl_fixtures.truth import conflicts, pair_conflicts, scenario_truth

SCENARIOS = Path(__file__).resolve().parents[1] / "sitl_fixtures" / "scenarios"
D_HOR, D_VER = 100.0, 30.0


def line(e: float, n: float, ve: float, vn: float, alt: float = 100.0, climb: float = 0.0) -> tuple[Leg, ...]:
    return constant_velocity((e, n), alt, (ve, vn), climb)


def one(la: tuple[Leg, ...], lb: tuple[Leg, ...], t1: float = 200.0) -> list[tuple[float, float]]:
    return [(c.t_in_s, c.t_out_s) for c in pair_conflicts("a", "b", la, lb, 0.0, t1, D_HOR, D_VER)]


def test_head_on() -> None:
    (t_in, t_out), = one(line(-500, 0, 10, 0), line(500, 0, -10, 0))
    assert math.isclose(t_in, 45.0) and math.isclose(t_out, 55.0)


def test_crossing_at_right_angles() -> None:
    # a: east along y = 0, b: north along x = 0, both at the origin at t = 50 s
    (t_in, t_out), = one(line(-500, 0, 10, 0), line(0, -500, 0, 10))
    half = D_HOR / (10.0 * math.sqrt(2.0))  # |dp| = 10 sqrt(2) |t - 50|
    assert math.isclose(t_in, 50.0 - half) and math.isclose(t_out, 50.0 + half)


def test_parallel_inside_outside_and_exactly_at_d() -> None:
    inside = pair_conflicts("a", "b", line(0, 0, 10, 0), line(0, 60, 10, 0), 0.0, 200.0, D_HOR, D_VER)
    assert [(c.t_in_s, c.t_out_s, c.open_at_start, c.open_at_end, c.d_cpa_m) for c in inside] == [
        (0.0, 200.0, True, True, 60.0)]
    assert one(line(0, 0, 10, 0), line(0, 150, 10, 0)) == []
    assert one(line(0, 0, 10, 0), line(0, D_HOR, 10, 0)) == []  # the zone is open


def test_tangent_at_exactly_d_is_no_conflict() -> None:
    assert one(line(-500, 0, 10, 0), line(500, D_HOR, -10, 0)) == []
    assert len(one(line(-500, 0, 10, 0), line(500, D_HOR - 0.01, -10, 0))) == 1


def test_zero_relative_velocity_and_in_conflict_at_t0() -> None:
    (c,) = pair_conflicts("a", "b", line(0, 0, 5, 5), line(10, 0, 5, 5), 0.0, 100.0, D_HOR, D_VER)
    assert (c.t_in_s, c.t_out_s, c.open_at_start) == (0.0, 100.0, True)
    (c,) = pair_conflicts("a", "b", line(0, 0, 10, 0), line(50, 0, -10, 0), 0.0, 100.0, D_HOR, D_VER)
    assert c.open_at_start and math.isclose(c.t_out_s, 7.5) and math.isclose(c.t_cpa_s, 2.5)


def test_vertical_only_and_climbing_into_the_zone() -> None:
    assert one(line(0, 0, 0, 0, alt=100), line(0, 0, 0, 0, alt=130)) == []  # exactly D_ver: open zone
    # same spot, b climbs from 40 m below at 2 m/s: inside while |dz| < 30, i.e. t in (5, 35)
    (t_in, t_out), = one(line(0, 0, 0, 0, alt=100), line(10, 0, 0, 0, alt=60, climb=2.0))
    assert math.isclose(t_in, 5.0) and math.isclose(t_out, 35.0)
    # head-on (horizontal window 45..55 s) while b descends through a's altitude (vertical window 40..52 s)
    (t_in, t_out), = one(line(-500, 0, 10, 0), line(500, 0, -10, 0, alt=330, climb=-5.0))
    assert math.isclose(t_in, 45.0) and math.isclose(t_out, 52.0)


def test_a_conflict_across_a_leg_boundary_is_one_interval() -> None:
    # a flies to (0, 0) and holds from t = 50 s; b passes through the origin at t = 50 s
    a = fly_to_goal((-500.0, 0.0), 100.0, (0.0, 0.0), 10.0)
    (c,) = pair_conflicts("a", "b", a, line(0, -500, 0, 10), 0.0, 200.0, D_HOR, D_VER)
    # before 50 s |dp| = 10 sqrt(2) (50 - t); after, b alone moves at 10 m/s
    assert math.isclose(c.t_in_s, 50.0 - D_HOR / (10.0 * math.sqrt(2.0)))
    assert math.isclose(c.t_out_s, 60.0) and math.isclose(c.d_cpa_m, 0.0, abs_tol=1e-9)


def test_conflicts_orders_ids_and_checks_others_only_against_tracks() -> None:
    tracks = [("sys:2", line(-500, 0, 10, 0)), ("icao:ABCDEF", line(500, 0, -10, 0))]
    (c,) = conflicts(tracks, 0.0, 200.0, D_HOR, D_VER)
    assert (c.a, c.b) == ("icao:ABCDEF", "sys:2")
    others = [("sys:3", line(0, -500, 0, 10)), ("sys:4", line(0, 500, 0, -10))]  # 3-4 conflict, not reported
    found = conflicts(tracks[:1], 0.0, 200.0, D_HOR, D_VER, others=others)
    assert {(c.a, c.b) for c in found} == {("sys:2", "sys:3"), ("sys:2", "sys:4")}


def test_seed_table1_truth() -> None:
    truth = scenario_truth(load_scenario(SCENARIOS / "seed_table1.toml"), 1000.0, 100.0)
    assert truth.pairs() == {(f"sys:{i}", f"sys:{j}") for i in range(1, 5) for j in range(i + 1, 5)}
    by_pair = {(c.a, c.b): c for c in truth.conflicts}
    u12 = by_pair[("sys:1", "sys:2")]  # both at (9, 9) km at t = 900 s, closing at 10 sqrt(2) m/s
    assert math.isclose(u12.t_cpa_s, 900.0) and math.isclose(u12.t_in_s, 900.0 - 1000.0 / (10 * math.sqrt(2)))
    doc = json.loads(truth.to_json())
    assert doc["end_unix_s"] - doc["start_unix_s"] == 1800.0
    assert doc["conflicts"][0]["t_in_unix_s"] == round(1_700_000_000.0 + u12.t_in_s, 6)


legs_strategy = st.builds(
    lambda e, n, ve, vn, alt, climb, goal, speed: (
        fly_to_goal((e, n), alt, goal, speed, climb) if goal is not None else constant_velocity((e, n), alt, (ve, vn), climb)),
    st.floats(-800, 800), st.floats(-800, 800), st.floats(-20, 20), st.floats(-20, 20), st.floats(50, 150),
    st.sampled_from([0.0, 0.0, 1.0, -1.5]), st.one_of(st.none(), st.tuples(st.floats(-800, 800), st.floats(-800, 800))),
    st.floats(2, 20))


@settings(max_examples=150, deadline=None)
@given(legs_strategy, legs_strategy)
def test_intervals_agree_with_dense_sampling(la: tuple[Leg, ...], lb: tuple[Leg, ...]) -> None:
    found = pair_conflicts("a", "b", la, lb, 0.0, 100.0, D_HOR, D_VER)
    ma, mb = Motion(la), Motion(lb)
    step, guard = 0.05, 0.02  # points this close to an interval end are not judged
    for k in range(int(100.0 / step) + 1):
        t = k * step
        sa, sb = ma.state_at(t), mb.state_at(t)
        hor = math.hypot(sb.east_m - sa.east_m, sb.north_m - sa.north_m) - D_HOR
        ver = abs(sb.alt_m - sa.alt_m) - D_VER
        inside = hor < 0.0 and ver < 0.0
        near_edge = any(abs(t - c.t_in_s) < guard or abs(t - c.t_out_s) < guard for c in found)
        on_boundary = abs(hor) < 1e-6 or abs(ver) < 1e-6  # floating point decides these, not the truth
        if not (near_edge or on_boundary):
            assert inside == any(c.t_in_s < t < c.t_out_s or (c.open_at_start and t == 0.0) for c in found), t
    for c in found:
        sa, sb = ma.state_at(c.t_cpa_s), mb.state_at(c.t_cpa_s)
        assert c.t_in_s <= c.t_cpa_s <= c.t_out_s
        assert math.isclose(math.hypot(sb.east_m - sa.east_m, sb.north_m - sa.north_m), c.d_cpa_m, abs_tol=1e-6)


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_intervals_shrink_with_the_zone(scale: float) -> None:
    la, lb = line(-500, 0, 10, 0), line(500, 30, -10, 0)
    (base,) = pair_conflicts("a", "b", la, lb, 0.0, 200.0, D_HOR, D_VER)
    (other,) = pair_conflicts("a", "b", la, lb, 0.0, 200.0, D_HOR * scale, D_VER)
    assert (other.t_out_s - other.t_in_s > base.t_out_s - base.t_in_s) == (scale > 1.0)
