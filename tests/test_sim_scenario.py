"""The live simulator's scenario keys: strict, clear errors, round trips; the shipped copter scenarios."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gcs.errors import ScenarioError
from sitl_fixtures.motion import Motion
from sitl_fixtures.scenario import load_scenario, parse_scenario, scenario_to_toml

SCENARIOS = Path(__file__).resolve().parents[1] / "sitl_fixtures" / "scenarios"
HEAD = """
[scenario]
name = "t"
duration_s = 60.0
[station]
lat_deg = 10.0
lon_deg = 20.0
[[vehicle]]
sysid = 1
start_m = [0.0, 0.0]
alt_m = 100.0
"""


def with_keys(keys: str) -> str:
    return HEAD + keys.strip() + "\n"


def test_live_keys_parse_and_round_trip() -> None:
    s = parse_scenario(with_keys("""
mode = "AUTO"
mission_m = [[100.0, 0.0], [100.0, 100.0]]
speed_mps = 5.0
wpnav_speed_mps = 8.0
wpnav_accel_mps2 = 1.5
ignore_commands = true
link_down_s = [10.0, 20.0]
pilot_takeover_s = 30.0
pilot_mode = "LOITER"
pilot_velocity_mps = [1.0, 2.0]
"""))
    v = s.vehicles[0]
    assert (v.autopilot, v.mode, v.on_ground, v.ignore_commands) == ("ardupilot", "AUTO", False, True)
    assert v.motion.waypoints_m == ((100.0, 0.0), (100.0, 100.0)) and v.motion.goal_m == (100.0, 100.0)
    assert (v.wpnav_speed_mps, v.wpnav_accel_mps2, v.link_down_s) == (8.0, 1.5, (10.0, 20.0))
    assert (v.pilot_takeover_s, v.pilot_mode, v.pilot_velocity_mps) == (30.0, "LOITER", (1.0, 2.0))
    assert parse_scenario(scenario_to_toml(s)) == s
    # the analytic model flies the polyline, then holds
    m = Motion(v.motion.legs())
    assert (m.state_at(20.0).east_m, m.state_at(30.0).north_m) == (100.0, 50.0)
    assert (m.state_at(100.0).east_m, m.state_at(100.0).north_m, m.state_at(100.0).vn_mps) == (100.0, 100.0, 0.0)
    ground = parse_scenario(with_keys('on_ground = true\nvelocity_mps = [0.0, 0.0]\nlink_down_s = [5.0]'))
    assert ground.vehicles[0].on_ground and ground.vehicles[0].link_down_s == (5.0, None)
    assert parse_scenario(scenario_to_toml(ground)) == ground


BAD = [
    ('mode = "AUTO"\nmission_m = []\nspeed_mps = 5.0', "vehicle[0].mission_m: expected [[east, north]"),
    ('mission_m = [[1.0, 2.0]]\nspeed_mps = 5.0', "vehicle[0].mission_m: needs mode = 'AUTO'"),
    ('mode = "AUTO"\nmission_m = [[1.0, 2.0]]\ngoal_m = [1.0, 2.0]\nspeed_mps = 5.0', "give either goal_m or mission_m"),
    ('mode = "AUTO"\nmission_m = [[1.0, 2.0], [1.0, 2.0]]\nspeed_mps = 5.0', "consecutive waypoints are the same"),
    ('on_ground = true\nvelocity_mps = [1.0, 0.0]', "vehicle[0].velocity_mps: an on_ground vehicle starts still"),
    ('on_ground = true\ngoal_m = [5.0, 5.0]\nspeed_mps = 2.0', "vehicle[0].goal_m: an on_ground vehicle flies"),
    ('on_ground = "yes"\nvelocity_mps = [0.0, 0.0]', "vehicle[0].on_ground: expected true or false"),
    ('velocity_mps = [1.0, 0.0]\nlink_down_s = [20.0, 10.0]', "vehicle[0].link_down_s: t1_s must be after"),
    ('velocity_mps = [1.0, 0.0]\nlink_down_s = [-1.0]', "vehicle[0].link_down_s: expected [t0_s]"),
    ('velocity_mps = [1.0, 0.0]\npilot_mode = "LOITER"', "vehicle[0].pilot_mode: needs pilot_takeover_s"),
    ('velocity_mps = [1.0, 0.0]\npilot_takeover_s = 5.0\npilot_mode = "ACRO"', "vehicle[0].pilot_mode: must be one of"),
    ('velocity_mps = [1.0, 0.0]\nwpnav_speed_mps = 0.0', "vehicle[0].wpnav_speed_mps: must be > 0"),
    ('velocity_mps = [1.0, 0.0]\nautopilot = "inav"', "vehicle[0].autopilot: must be one of"),
    ('velocity_mps = [1.0, 0.0]\nmode = "LOITER"', "vehicle[0].mode: must be one of"),
]


@pytest.mark.parametrize(("keys", "message"), BAD, ids=[m for _, m in BAD])
def test_bad_live_keys_name_the_key(keys: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(with_keys(keys), source="bad.toml")
    assert message in str(err.value) and "bad.toml" in str(err.value)


def test_seed_table1_copters_is_table1_scaled_1_to_30_at_half_speed() -> None:
    seed = load_scenario(SCENARIOS / "seed_table1.toml")
    copters = load_scenario(Path(__file__).resolve().parent.parent / "adapters" / "demo" / "seed_table1_copters.toml")
    assert copters.station == seed.station and len(copters.vehicles) == 4
    for big, small in zip(seed.vehicles, copters.vehicles, strict=True):
        assert small.sysid == big.sysid and small.mode == "AUTO"
        assert small.motion.start_m == (big.motion.start_m[0] / 30.0, big.motion.start_m[1] / 30.0)
        assert small.motion.goal_m == (big.motion.goal_m[0] / 30.0, big.motion.goal_m[1] / 30.0)  # type: ignore[index]
        assert small.motion.speed_mps == (big.motion.speed_mps or 0.0) / 2.0
    assert len({v.motion.alt_m for v in copters.vehicles}) == 1
    # unresolved they meet in the middle at about t = 60 s
    mid = [Motion(v.motion.legs()) for v in copters.vehicles]
    for m, t in zip(mid, (60.0, 60.0, 300.0 * math.sqrt(2) / 7.5, 300.0 * math.sqrt(2) / 7.5), strict=True):
        s = m.state_at(t)
        assert (s.east_m, s.north_m) == pytest.approx((300.0, 300.0))


def test_circle8_copters_fly_to_their_antipodes() -> None:
    s = load_scenario(SCENARIOS / "circle8_copters.toml")
    assert len(s.vehicles) == 8 and {v.mode for v in s.vehicles} == {"AUTO"}
    for v in s.vehicles:
        (e, n), goal = v.motion.start_m, v.motion.goal_m
        assert goal == (-e, -n) and math.hypot(e, n) == pytest.approx(300.0, abs=1e-3) and v.motion.speed_mps == 5.0
        assert parse_scenario(scenario_to_toml(s)) == s
