"""Scenario files: the shipped fixtures parse, bad files fail clearly."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gcs.errors import ScenarioError
from gcs.resolver import ImprovedPlusACO, ResolverParams, parse_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "sitl_fixtures" / "scenarios"

GOOD = """
[resolver]
steps = 12
speeds_mps = [6, 12.0]
gamma = 3

[[uav]]
id = "U1"
start_m = [0.0, 9000.0]
goal_m = [18000, 9000.0]
speed_mps = 10.0
heading_deg = 10.0
priority = 2.0

[[uav]]
id = "U2"
start_m = [9000.0, 0.0]
goal_m = [9000.0, 18000.0]
speed_mps = 12
max_speed_mps = 11.0

[[intruder]]
id = "X1"
start_m = [0.0, 3000.0]
velocity_mps = [12.0, 6.0]
"""


def test_good_scenario() -> None:
    problem = parse_scenario(GOOD)
    assert problem.params == ResolverParams(steps=12, speeds_mps=(6.0, 12.0), gamma=3)
    u1, u2 = problem.uavs
    assert (u1.id, u1.start_m, u1.goal_m, u1.speed_mps, u1.priority) == ("U1", (0.0, 9000.0), (18000.0, 9000.0),
                                                                         10.0, 2.0)
    assert u1.heading_rad == pytest.approx(math.radians(10.0))
    assert u2.heading_rad == pytest.approx(math.pi / 2)  # default: towards the goal, counter-clockwise from east
    assert u2.priority == 1.0
    assert u1.max_speed_mps is None and u2.max_speed_mps == 11.0  # the limit is optional; none by default
    assert u2.speed_options(problem.params.speeds_mps) == (6.0,)
    assert problem.intruders[0].velocity_mps == (12.0, 6.0)


def test_shipped_scenarios() -> None:
    table1 = parse_scenario((SCENARIOS / "seed_table1_resolve.toml").read_text())
    assert table1.params == ResolverParams()  # the file spells out the defaults, which are the seed's
    assert [u.id for u in table1.uavs] == ["U1", "U2", "U3", "U4"]
    assert [round(math.degrees(u.heading_rad)) for u in table1.uavs] == [0, -90, -135, 135]
    assert [u.speed_mps for u in table1.uavs] == [10.0, 10.0, 15.0, 15.0]
    priority = parse_scenario((SCENARIOS / "seed_table1_priority.toml").read_text())
    assert [u.priority for u in priority.uavs] == [2.0, 2.0, 1.0, 1.0]
    assert [u.start_m for u in priority.uavs] == [u.start_m for u in table1.uavs]


@pytest.mark.parametrize(("edit", "message"), [
    (("[resolver]\n", "[resolver]\nants_per_uav = 3\n"), r"resolver\.ants_per_uav: unknown key"),
    (("gamma = 3\n", "gamma = 2.5\n"), r"resolver\.gamma: expected an integer"),
    (("steps = 12\n", "steps = 0\n"), r"resolver\.steps: must be >= 1"),
    (("speeds_mps = [6, 12.0]", "speeds_mps = []"), r"resolver\.speeds_mps: expected a non-empty list"),
    (("priority = 2.0\n", "priority = 2.0\ncolour = 'red'\n"), r"uav 'U1'\.colour: unknown key"),
    (('goal_m = [18000, 9000.0]\n', ""), r"uav 'U1'\.goal_m: missing"),
    (('id = "U1"\n', ""), r"uav\[0\]\.id: missing"),
    (("speed_mps = 12\n", "speed_mps = '12'\n"), r"uav 'U2'\.speed_mps: expected a finite number"),
    (("speed_mps = 12\n", "speed_mps = -1\n"), r"uav 'U2'\.speed_mps: must be > 0"),
    (("goal_m = [9000.0, 18000.0]", "goal_m = [9000.0, 0.0]"), r"uav 'U2'\.goal_m: equals start_m"),
    (("max_speed_mps = 11.0", "max_speed_mps = 0"), r"uav 'U2'\.max_speed_mps: must be > 0, got 0"),
    (("max_speed_mps = 11.0", "max_speed_mps = -3.0"), r"uav 'U2'\.max_speed_mps: must be > 0"),
    (("max_speed_mps = 11.0", "max_speed_mps = '11'"), r"uav 'U2'\.max_speed_mps: expected a finite number"),
    (("max_speed_mps = 11.0", "max_speed_mps = true"), r"uav 'U2'\.max_speed_mps: expected a finite number"),
    (("max_speed_mps = 11.0", "max_speed_mps = inf"), r"uav 'U2'\.max_speed_mps: expected a finite number"),
    (("start_m = [9000.0, 0.0]", "start_m = [9000.0]"), r"uav 'U2'\.start_m: expected \[x, y\]"),
    (("velocity_mps = [12.0, 6.0]\n", ""), r"intruder 'X1'\.velocity_mps: missing"),
    (('id = "X1"', 'id = "U2"'), r"id 'U2': used twice"),
    (("[[intruder]]", "[[intruders]]"), r"intruders: unknown key"),
    (("[resolver]", "[resolver"), r"not valid TOML"),
])
def test_bad_scenarios_name_the_key(edit: tuple[str, str], message: str) -> None:
    old, new = edit
    assert old in GOOD
    with pytest.raises(ScenarioError, match=message) as info:
        parse_scenario(GOOD.replace(old, new, 1), "bad.toml")
    assert "loading scenario bad.toml" in str(info.value)


def test_no_uav() -> None:
    with pytest.raises(ScenarioError, match=r"uav: missing"):
        parse_scenario("[resolver]\nsteps = 3\n")


def test_separation_already_lost_is_a_flagged_plan_not_an_error() -> None:
    text = GOOD.replace("start_m = [9000.0, 0.0]", "start_m = [300.0, 9000.0]").replace(
        "goal_m = [9000.0, 18000.0]", "goal_m = [18300.0, 9000.0]")
    problem = parse_scenario(text)
    plan = ImprovedPlusACO(ResolverParams(iterations=5, steps=12, speeds_mps=(6.0, 12.0))).solve(problem, seed=0)
    assert not plan.feasible and plan.min_separation_m <= 300.0
