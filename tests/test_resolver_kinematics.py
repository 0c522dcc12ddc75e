"""The step model: the 9 manoeuvres of Eq. 6 and the capture leg."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.resolver import Problem, ResolverParams, UavState
from gcs.resolver.kinematics import Geometry, State, advance, candidate_positions, delays, to_complex, to_xy


def _geom(start: tuple[float, float] = (0.0, 0.0), goal: tuple[float, float] = (100_000.0, 0.0),
          heading_deg: float = 0.0, **params: float) -> Geometry:
    uav = UavState("A", start, goal, math.radians(heading_deg), 10.0)
    return Geometry.from_problem(Problem((uav,), params=ResolverParams(**params)))  # type: ignore[arg-type]


def test_nine_manoeuvres_follow_eq6() -> None:
    geom = _geom(heading_deg=30.0)
    assert geom.k == 9
    state = State.initial(geom, 9)
    move = advance(geom, state, np.arange(9).reshape(9, 1))
    expected = {}
    for turn_idx, turn_deg in enumerate((-30.0, 0.0, 30.0)):
        for s_idx, v in enumerate((5.0, 10.0, 15.0)):
            theta = math.radians(30.0 + turn_deg)
            expected[turn_idx * 3 + s_idx] = (v * 90.0 * math.cos(theta), v * 90.0 * math.sin(theta), theta, v)
    for c, (x, y, theta, v) in expected.items():
        assert move.end.pos_m[c, 0] == pytest.approx(complex(x, y), abs=1e-9)
        assert move.end.heading_rad[c, 0] == pytest.approx(theta)
        assert move.speed_mps[c, 0] == v
        assert move.t_end_s[c, 0] == 90.0
    # nine distinct nodes, as in Fig. 2
    assert len({(round(z.real, 6), round(z.imag, 6)) for z in move.end.pos_m[:, 0]}) == 9
    assert np.allclose(candidate_positions(geom, state)[0, 0], move.end.pos_m[:, 0])


def test_heading_carries_over_between_steps() -> None:
    geom = _geom()
    state = State.initial(geom, 1)
    left_fast = np.array([[2 * 3 + 2]])  # +yaw, 15 m/s
    straight_slow = np.array([[1 * 3 + 0]])  # 0, 5 m/s
    s1 = advance(geom, state, left_fast).end
    s2 = advance(geom, s1, straight_slow).end
    assert s2.heading_rad[0, 0] == pytest.approx(math.radians(30.0))  # kept, not reset to the start heading
    step2 = s2.pos_m[0, 0] - s1.pos_m[0, 0]
    assert step2 == pytest.approx(5.0 * 90.0 * complex(math.cos(math.radians(30)), math.sin(math.radians(30))))


def test_capture_flies_straight_onto_the_goal_and_leaves() -> None:
    # goal 1000 m away at 45 deg while heading east: within a 15 m/s step (1350 m), not within 10 m/s (900 m)
    goal = (1000 / math.sqrt(2), 1000 / math.sqrt(2))
    geom = _geom(goal=goal)
    state = State.initial(geom, 2)
    move = advance(geom, state, np.array([[1 * 3 + 2], [1 * 3 + 1]]))  # straight at 15 and at 10 m/s
    assert move.end.pos_m[0, 0] == pytest.approx(complex(*goal))
    assert not move.end.active[0, 0]
    assert move.t_end_s[0, 0] == pytest.approx(1000 / 15)
    assert move.end.heading_rad[0, 0] == pytest.approx(math.radians(45))  # heading onto the goal
    assert abs(move.vel_mps[0, 0]) == pytest.approx(15.0)
    assert move.end.active[1, 0]  # 900 m < 1000 m: no capture
    assert move.end.pos_m[1, 0] == pytest.approx(900 + 0j)
    assert delays(geom, move.end)[0, 0] == 0.0
    assert delays(geom, move.end)[1, 0] == pytest.approx(abs(complex(*goal) - 900))
    # once arrived, a UAV stays on its goal, with no speed and no segment
    after = advance(geom, move.end, np.array([[8], [8]]))
    assert after.end.pos_m[0, 0] == pytest.approx(complex(*goal))
    assert after.speed_mps[0, 0] == 0.0 and after.t_end_s[0, 0] == 0.0
    assert candidate_positions(geom, move.end)[0, 0, 0] == pytest.approx(complex(*goal))


def test_point_conversions_round_trip() -> None:
    pts = np.array([[1.0, 2.0], [-3.0, 4.5]])
    assert np.array_equal(to_xy(to_complex(pts)), pts)
    assert to_complex([]).shape == (0,)
