"""Scenario loader (strict, units in key names) and the piecewise-linear vehicle model."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gcs.errors import ScenarioError
from sitl_fixtures.motion import Motion, fly_to_goal
from sitl_fixtures.scenario import load_scenario, parse_scenario, scenario_to_toml

SCENARIOS = Path(__file__).resolve().parents[1] / "sitl_fixtures" / "scenarios"

MINIMAL = """
[scenario]
name = "t"
duration_s = 60.0
[station]
lat_deg = 10.0
lon_deg = 20.0
[[vehicle]]
sysid = 1
start_m = [0.0, 0.0]
velocity_mps = [1.0, 2.0]
alt_m = 100.0
[[traffic]]
icao = "abcdef"
start_m = [100.0, 0.0]
velocity_mps = [0.0, 50.0]
alt_m = 300.0
"""


@pytest.mark.parametrize("name", ["seed_table1.toml", "headon.toml", "busy.toml"])
def test_shipped_scenarios_load_and_round_trip(name: str) -> None:
    s = load_scenario(SCENARIOS / name)
    assert parse_scenario(scenario_to_toml(s)) == s


def test_seed_table1_is_the_papers_table() -> None:
    s = load_scenario(SCENARIOS / "seed_table1.toml")
    assert (s.station.lat_deg, s.station.lon_deg) == (30.0, 120.0)
    # Table 1: start, end (km), heading (seed: counter-clockwise from +x) and speed (m/s)
    table = {1: ((0, 9), (18, 9), 0.0, 10.0), 2: ((9, 18), (9, 0), -90.0, 10.0),
             3: ((18, 18), (0, 0), -135.0, 15.0), 4: ((18, 0), (0, 18), 135.0, 15.0)}
    for v in s.vehicles:
        start, goal, heading, speed = table[v.sysid]
        first = v.motion.legs()[0]
        assert (first.east_m, first.north_m) == (start[0] * 1000.0, start[1] * 1000.0)
        assert v.motion.goal_m == (goal[0] * 1000.0, goal[1] * 1000.0)
        assert math.isclose(math.degrees(math.atan2(first.vn_mps, first.ve_mps)), heading, abs_tol=1e-9)
        assert math.isclose(math.hypot(first.ve_mps, first.vn_mps), speed)
    assert len({v.motion.alt_m for v in s.vehicles}) == 1
    assert {v.mode for v in s.vehicles} == {"GUIDED"}  # guided towards their goals: they report them


def test_minimal_defaults() -> None:
    s = parse_scenario(MINIMAL)
    assert s.station.alt_m == 0.0 and s.vehicles[0].mode == "GUIDED"
    t = s.traffic[0]
    assert (t.icao, t.track_id, t.altitude_type, t.invalid_flags) == (0xABCDEF, "icao:ABCDEF", "geometric", frozenset())
    assert s.vehicles[0].track_id == "sys:1"


def _edit(old: str, new: str) -> str:
    assert old in MINIMAL
    return MINIMAL.replace(old, new, 1)


BAD = [
    (_edit("alt_m = 100.0", "alt_m = 100.0\ncolour = 'red'"), "vehicle[0].colour: unknown key"),
    (_edit("velocity_mps = [1.0, 2.0]", "velocity_kts = [1.0, 2.0]"), "vehicle[0].velocity_kts: unknown key"),
    (_edit("alt_m = 100.0\n", ""), "vehicle[0].alt_m: missing"),
    (_edit("velocity_mps = [1.0, 2.0]", "velocity_mps = [1.0, 2.0]\ngoal_m = [5.0, 5.0]\nspeed_mps = 3.0"),
     "vehicle[0].goal_m: give either"),
    (_edit("velocity_mps = [1.0, 2.0]", "goal_m = [5.0, 5.0]"), "vehicle[0].velocity_mps: missing"),
    (_edit("velocity_mps = [1.0, 2.0]", "goal_m = [5.0, 0.0]\nspeed_mps = 3.0\nheading_seed_deg = 90.0"),
     "vehicle[0].heading_seed_deg: 90.0 disagrees"),
    (_edit("velocity_mps = [1.0, 2.0]", "goal_m = [0.0, 0.0]\nspeed_mps = 3.0"), "vehicle[0].goal_m: equals"),
    (_edit("velocity_mps = [1.0, 2.0]", "velocity_mps = [1.0]"), "vehicle[0].velocity_mps: expected [east, north]"),
    (_edit("velocity_mps = [1.0, 2.0]", "heading_seed_deg = 0.0\nspeed_mps = -1.0"), "vehicle[0].speed_mps: must be > 0"),
    (_edit("alt_m = 100.0", "alt_m = '100'"), "vehicle[0].alt_m: expected a number"),
    (_edit("sysid = 1", "sysid = 256"), "vehicle[0].sysid: must be within"),
    (_edit("sysid = 1", "sysid = 1\nmode = 'LOITER'"), "vehicle[0].mode: must be one of"),
    (_edit('icao = "abcdef"', 'icao = "abcdefg"'), "traffic[0].icao: expected 6 hex digits"),
    (_edit('icao = "abcdef"', 'icao = "abcdef"\ncallsign = "TOOLONGCALL"'), "traffic[0].callsign"),
    (_edit('icao = "abcdef"', 'icao = "abcdef"\ninvalid_flags = ["speed"]'), "traffic[0].invalid_flags"),
    (_edit('icao = "abcdef"', 'icao = "abcdef"\naltitude_type = "baro"'), "traffic[0].altitude_type"),
    (MINIMAL + '[[vehicle]]\nsysid = 1\nstart_m = [0.0, 0.0]\nvelocity_mps = [0.0, 0.0]\nalt_m = 5.0\n',
     "vehicle[1].sysid: duplicate"),
    (_edit("lat_deg = 10.0", "lat_deg = 91.0"), "station.lat_deg: must be within"),
    (_edit("duration_s = 60.0", "duration_s = 0.0"), "scenario.duration_s: must be > 0"),
    (_edit('name = "t"\n', ""), "scenario.name: missing"),
    (MINIMAL + "[weather]\nwind_mps = 3.0\n", "(file).weather: unknown key"),
    (MINIMAL.split("[[vehicle]]")[0], "(file).vehicle: at least one"),
    ("[scenario\nname=", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m for _, m in BAD])
def test_bad_scenarios_name_the_key_and_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad-scenario.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert message in str(err.value) and "bad-scenario.toml" in str(err.value)


def test_missing_file_is_a_scenario_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")


def test_fly_to_goal_then_hold_is_exact() -> None:
    m = Motion(fly_to_goal((0.0, 0.0), 100.0, (300.0, 400.0), 10.0, climb_mps=1.0))  # 500 m: 50 s
    mid = m.state_at(25.0)
    assert (mid.east_m, mid.north_m, mid.alt_m) == (150.0, 200.0, 125.0)
    assert (mid.ve_mps, mid.vn_mps, mid.vu_mps) == (6.0, 8.0, 1.0)
    assert math.isclose(mid.course_deg, math.degrees(math.atan2(6.0, 8.0)))
    late = m.state_at(1000.0)
    assert (late.east_m, late.north_m, late.alt_m, late.horizontal_speed_mps, late.vu_mps) == (300.0, 400.0, 150.0, 0.0, 0.0)


def test_set_velocity_replaces_the_future_only() -> None:
    m = Motion(fly_to_goal((0.0, 0.0), 100.0, (1000.0, 0.0), 10.0))
    m.set_velocity(20.0, 0.0, 5.0, -1.0)
    assert m.state_at(10.0).east_m == 100.0  # the past is unchanged
    s = m.state_at(30.0)
    assert (s.east_m, s.north_m, s.alt_m) == (200.0, 50.0, 90.0)
    assert len(m.legs) == 2  # the planned hold at the goal was dropped
    m.hold(40.0)
    assert m.state_at(100.0).north_m == 100.0 and m.state_at(100.0).horizontal_speed_mps == 0.0
    with pytest.raises(ValueError, match="increasing"):
        Motion([m.legs[1], m.legs[0]])
