"""Exact continuous separation (segment closest approach) against brute-force time sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from resolver_sampling import sampled_min_separation

from gcs.resolver import (
    Intruder,
    Plan,
    Problem,
    ResolverParams,
    UavState,
    plan_min_separation,
    segment_min_distance,
)
from gcs.resolver.aco import build_plan
from gcs.resolver.kinematics import Geometry

STRAIGHT_15 = 1 * 3 + 2  # manoeuvre index: no turn, 15 m/s

coord = st.floats(-5000, 5000, allow_nan=False)
vel = st.floats(-40, 40, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(coord, coord, vel, vel, st.floats(0.0, 200.0))
def test_segment_min_distance_matches_sampling(px: float, py: float, vx: float, vy: float, t_end: float) -> None:
    p, v = complex(px, py), complex(vx, vy)
    exact = float(segment_min_distance(np.array([p]), np.array([v]), np.array([t_end]))[0])
    t = np.linspace(0.0, t_end, 20001)
    sampled = float(np.abs(p + v * t).min())
    assert exact <= sampled + 1e-6  # never more than any sampled distance
    assert sampled - exact <= abs(v) * t_end / 20000 + 1e-6  # and within one sample spacing of the minimum


def _plan(problem: Problem, choice: np.ndarray) -> Plan:
    return build_plan(problem, Geometry.from_problem(problem), "fixed", 0, choice, (), "fixed")


def _two(a: tuple[tuple[float, float], tuple[float, float], float], b: tuple[tuple[float, float], tuple[float, float], float],
         steps: int = 1, intruders: tuple[Intruder, ...] = ()) -> Problem:
    uavs = tuple(UavState(name, s, g, math.radians(h), 15.0) for name, (s, g, h) in zip("AB", (a, b), strict=True))
    return Problem(uavs, intruders, ResolverParams(steps=steps))


def test_pair_apart_at_both_step_ends_but_too_close_mid_step() -> None:
    # A flies east, B west, 300 m apart laterally: 1383 m apart at both ends of the step, 300 m in the middle
    problem = _two(((-675.0, 0.0), (50_000.0, 0.0), 0.0), ((675.0, 300.0), (-50_000.0, 300.0), 180.0))
    plan = _plan(problem, np.full((1, 2), STRAIGHT_15))
    ends = [np.hypot(*(plan.uavs[0].path_m[k] - plan.uavs[1].path_m[k])) for k in (0, 1)]
    assert min(ends) > 1000.0
    assert plan.min_separation_m == pytest.approx(300.0)
    assert not plan.feasible
    assert plan_min_separation(problem, plan) == pytest.approx(300.0)
    assert sampled_min_separation(problem, plan) == pytest.approx(300.0, abs=1.0)


def test_a_uav_that_arrived_has_left_the_airspace() -> None:
    # A reaches its goal 600 m ahead after 40 s and leaves; B, 3 km east and flying west, later crosses that goal
    problem = _two(((0.0, 0.0), (600.0, 0.0), 0.0), ((3000.0, 0.0), (-50_000.0, 0.0), 180.0), steps=3)
    plan = _plan(problem, np.full((3, 2), STRAIGHT_15))
    a = plan.uavs[0]
    assert a.arrived_step == 0 and a.delay_m == 0.0
    assert list(a.speed_mps) == [15.0, 0.0, 0.0]
    assert np.allclose(a.path_m[1:], [600.0, 0.0])
    # the closest moment is A's arrival (t = 40 s): B is at 3000 - 15 * 40 = 2400 m, A at 600 m
    assert plan.min_separation_m == pytest.approx(1800.0)
    assert plan.feasible  # B later flies over A's goal, but A is gone
    assert plan_min_separation(problem, plan) == pytest.approx(1800.0)
    assert sampled_min_separation(problem, plan) == pytest.approx(1800.0, abs=1.0)


def test_intruder_is_checked_in_continuous_time() -> None:
    # an intruder flying north crosses A's straight path mid-step
    intruder = Intruder("X", (675.0, -675.0), (0.0, 15.0))
    problem = Problem((UavState("A", (0.0, 0.0), (50_000.0, 0.0), 0.0, 15.0),), (intruder,), ResolverParams(steps=1))
    plan = _plan(problem, np.full((1, 1), STRAIGHT_15))
    assert plan.min_separation_m == pytest.approx(0.0, abs=1e-6)
    assert sampled_min_separation(problem, plan) == pytest.approx(0.0, abs=5.0)


@pytest.mark.parametrize("seed", range(12))
def test_random_plans_exact_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    uavs = tuple(UavState(f"U{i}", tuple(rng.uniform(0, 12_000, 2)), tuple(rng.uniform(0, 12_000, 2)),
                          float(rng.uniform(-math.pi, math.pi)), 10.0) for i in range(4))
    intruders = tuple(Intruder(f"X{i}", tuple(rng.uniform(0, 12_000, 2)), tuple(rng.uniform(-20, 20, 2)))
                      for i in range(2))
    problem = Problem(uavs, intruders, ResolverParams(steps=10, step_s=60.0))
    plan = _plan(problem, rng.integers(0, 9, (10, 4)))
    exact = plan_min_separation(problem, plan)
    sampled = sampled_min_separation(problem, plan, dt_s=0.1)
    assert exact == pytest.approx(plan.min_separation_m, abs=1e-6)  # the colony's own figure agrees
    assert exact <= sampled + 1e-6
    assert sampled - exact <= 50.0 * 0.1  # relative speed <= 15 + 15 + |v_intruder| < 50 m/s


def test_a_pair_exactly_one_separation_apart_is_not_conflict_free() -> None:
    # parallel lanes at 60 deg exactly 1000 m apart: rounding puts this pair 1e-13 m beyond 1000 m
    theta = math.radians(60.0)
    side = 1000.0 * complex(-math.sin(theta), math.cos(theta))
    far = 50_000.0 * complex(math.cos(theta), math.sin(theta))
    a = ((0.0, 0.0), (far.real, far.imag), 60.0)
    b = ((side.real, side.imag), ((side + far).real, (side + far).imag), 60.0)
    plan = _plan(_two(a, b, steps=3), np.full((3, 2), STRAIGHT_15))
    assert plan.min_separation_m == pytest.approx(1000.0, abs=1e-9)
    assert not plan.feasible
