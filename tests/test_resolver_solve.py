"""The colonies end to end: resolved encounters checked independently, determinism, deadline, priorities."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from resolver_sampling import sampled_min_separation

from gcs.resolver import (
    ALGORITHMS,
    BasicACO,
    ImprovedACO,
    ImprovedPlusACO,
    Intruder,
    Plan,
    Problem,
    ResolverParams,
    UavState,
    flying_on_min_separation,
    make_resolver,
    parse_scenario,
    plan_min_separation,
)

SCENARIOS = Path(__file__).resolve().parent.parent / "sitl_fixtures" / "scenarios"


def _uav(name: str, start: tuple[float, float], goal: tuple[float, float], speed: float = 10.0) -> UavState:
    return UavState(name, start, goal, math.atan2(goal[1] - start[1], goal[0] - start[0]), speed)


def _table1() -> Problem:
    return parse_scenario((SCENARIOS / "seed_table1_resolve.toml").read_text(), "table1")


def _check_plan(problem: Problem, plan: Plan) -> None:
    """Structural invariants, and conflict-free by an independent fine-sampled check."""
    p = problem.params
    for u, state in zip(plan.uavs, problem.uavs, strict=True):
        limit = state.max_speed_mps
        speeds = set(p.speeds_mps) if limit is None else ({v for v in p.speeds_mps if v <= limit} or {limit})
        assert u.path_m.shape == (p.steps + 1, 2) and u.speed_mps.shape == u.heading_deg.shape == (p.steps,)
        assert tuple(u.path_m[0]) == state.start_m
        flown = p.steps if u.arrived_step is None else u.arrived_step + 1
        assert set(u.speed_mps[:flown]) <= speeds and not u.speed_mps[flown:].any()
        assert limit is None or u.speed_mps.max() <= limit
        if u.arrived_step is not None:
            assert np.allclose(u.path_m[u.arrived_step + 1:], state.goal_m) and u.delay_m == 0.0
        # each step turns by -yaw, 0 or +yaw from the previous heading (but the capture leg heads at the goal)
        turned = u.heading_deg[:flown] if u.arrived_step is None else u.heading_deg[:flown - 1]
        turns = np.diff(np.concatenate([[math.degrees(state.heading_rad)], turned]))
        assert np.abs(np.abs(turns)[:, None] - [0.0, p.yaw_deg]).min(axis=1).max() < 1e-6
        assert u.delay_m == pytest.approx(math.dist(u.path_m[-1], state.goal_m), abs=1e-6)
    assert plan.total_delay_m == pytest.approx(sum(u.delay_m for u in plan.uavs))
    assert plan.objective == pytest.approx(sum(s.priority * u.delay_m for u, s in zip(plan.uavs, problem.uavs,
                                                                                       strict=True)))
    assert plan_min_separation(problem, plan) == pytest.approx(plan.min_separation_m)
    if plan.feasible:
        assert sampled_min_separation(problem, plan) > p.separation_m


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_head_on_resolved(algorithm: str) -> None:
    problem = Problem((_uav("A", (0.0, 9000.0), (18000.0, 9000.0)), _uav("B", (18000.0, 9000.0), (0.0, 9000.0))))
    plan = make_resolver(algorithm).solve(problem, seed=1)
    assert plan.feasible and plan.algorithm == algorithm
    _check_plan(problem, plan)


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_crossing_resolved(algorithm: str) -> None:
    # both reach the crossing point (9, 9) km at t = 900 s if they fly on
    problem = Problem((_uav("A", (0.0, 9000.0), (18000.0, 9000.0)), _uav("B", (9000.0, 0.0), (9000.0, 18000.0))))
    plan = make_resolver(algorithm).solve(problem, seed=2)
    assert plan.feasible
    _check_plan(problem, plan)


def test_intruder_avoided() -> None:
    # X flies south across A's straight route, reaching it exactly when A would
    intruder = Intruder("X", (9000.0, 18000.0), (0.0, -10.0))
    problem = Problem((_uav("A", (0.0, 9000.0), (18000.0, 9000.0)),), (intruder,))
    straight = replace(problem, params=replace(problem.params, iterations=1))
    plan = ImprovedPlusACO().solve(problem, seed=3)
    assert plan.feasible
    _check_plan(problem, plan)
    # the intruder did constrain the plan: flying on at 10 m/s would have met it
    assert flying_on_min_separation(problem) == pytest.approx(0.0, abs=1e-6)
    assert sampled_min_separation(straight, _straight_plan(straight)) < 1000.0


def _straight_plan(problem: Problem) -> Plan:
    from gcs.resolver.aco import build_plan
    from gcs.resolver.kinematics import Geometry

    choice = np.full((problem.params.steps, len(problem.uavs)), 1 * 3 + 1)  # straight on at 10 m/s
    return build_plan(problem, Geometry.from_problem(problem), "straight", 0, choice, (), "fixed")


@pytest.mark.parametrize("seed", range(5))
def test_table1_improved_plus_is_conflict_free_with_low_delay(seed: int) -> None:
    problem = _table1()
    assert flying_on_min_separation(problem) < 1000.0  # Table 1 is a conflict (Fig. 5)
    plan = ImprovedPlusACO().solve(problem, seed=seed)
    assert plan.feasible
    assert plan.total_delay_m < 1000.0
    _check_plan(problem, plan)


@pytest.mark.parametrize("resolver", [BasicACO(), ImprovedACO()], ids=["basic", "improved"])
def test_table1_seed_algorithms_give_conflict_free_plans(resolver: object) -> None:
    problem = _table1()
    plan = resolver.solve(problem, seed=0)  # type: ignore[attr-defined]
    assert plan.feasible
    _check_plan(problem, plan)
    assert len(plan.best_history) == plan.iterations_run
    assert all(b <= a for a, b in zip(plan.best_history, plan.best_history[1:], strict=False))  # best so far


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_same_seed_same_plan(algorithm: str) -> None:
    problem = _table1()
    params = replace(problem.params, iterations=15)
    a, b = (make_resolver(algorithm, params).solve(problem, seed=7) for _ in range(2))
    assert (a.total_delay_m, a.min_separation_m, a.best_history) == (b.total_delay_m, b.min_separation_m,
                                                                     b.best_history)
    for ua, ub in zip(a.uavs, b.uavs, strict=True):
        assert np.array_equal(ua.path_m, ub.path_m) and np.array_equal(ua.speed_mps, ub.speed_mps)
        assert np.array_equal(ua.heading_deg, ub.heading_deg)


def test_different_seeds_explore_differently() -> None:
    problem = _table1()
    params = replace(problem.params, iterations=3)
    plans = [BasicACO(params).solve(problem, seed=s) for s in range(3)]
    assert len({p.uavs[0].path_m.tobytes() for p in plans}) > 1


class _TickClock:
    """A fake monotonic clock that advances one second every time it is read."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_deadline_returns_a_valid_plan_early(algorithm: str) -> None:
    problem = _table1()
    params = replace(problem.params, patience=0)  # never stop on convergence: only the deadline can
    # (without the warm start, which alone solves Table 1 with zero delay and stops improved+ at once, nor
    # the large-neighbourhood search, which does the same from the colony's first conflict-free plan)
    full = make_resolver(algorithm, replace(params, iterations=8, beam_width=0, lns_tries=0)).solve(problem, seed=0)
    plan = make_resolver(algorithm, params).solve(problem, seed=0, deadline_s=0.5, now_s=_TickClock())
    assert full.iterations_run == 8
    # the clock reads 1 s more each time: the budget is spent after the first iteration
    assert plan.iterations_run == 1 and plan.stop_reason == "deadline"
    _check_plan(problem, plan)


def test_without_a_clock_a_deadline_is_ignored() -> None:
    problem = _table1()
    params = replace(problem.params, iterations=4, patience=0)
    plan = BasicACO(params).solve(problem, seed=0, deadline_s=1e-9)
    assert plan.iterations_run == 4 and plan.stop_reason == "iterations"


def test_separation_lost_at_t0_gives_a_flagged_best_effort_plan() -> None:
    problem = Problem((_uav("A", (0.0, 0.0), (18000.0, 0.0)), _uav("B", (0.0, 400.0), (18000.0, 400.0))),
                      params=ResolverParams(iterations=10))
    for algorithm in ALGORITHMS:
        plan = make_resolver(algorithm).solve(problem, seed=0)
        assert not plan.feasible
        assert plan.min_separation_m <= 400.0
        assert plan.iterations_run == 10  # no convergence stop without a conflict-free plan
        _check_plan(problem, plan)


def test_resolver_params_replace_the_problems() -> None:
    problem = _table1()
    plan = BasicACO(replace(problem.params, iterations=2, patience=0)).solve(problem, seed=0)
    assert plan.iterations_run == 2


def test_priority_weights_the_objective() -> None:
    problem = parse_scenario((SCENARIOS / "seed_table1_priority.toml").read_text(), "priority")
    assert [u.priority for u in problem.uavs] == [2.0, 2.0, 1.0, 1.0]
    plan = ImprovedACO(replace(problem.params, iterations=20)).solve(problem, seed=0)
    _check_plan(problem, plan)  # objective = sum w_i D_i, total = sum D_i


def test_unknown_algorithm() -> None:
    with pytest.raises(ValueError, match="unknown algorithm"):
        make_resolver("greedy")


def _circle(n: int) -> Problem:
    """n UAVs on a 9 km circle, each bound for the opposite point: all meet at the centre together."""
    uavs = []
    for i in range(n):
        c, s = math.cos(2 * math.pi * i / n), math.sin(2 * math.pi * i / n)
        uavs.append(_uav(f"C{i}", (9000 + 9000 * c, 9000 + 9000 * s), (9000 - 9000 * c, 9000 - 9000 * s)))
    return Problem(tuple(uavs))


@pytest.mark.parametrize("seed", [1, 2])
def test_local_search_resolves_what_the_colony_alone_does_not(seed: int) -> None:
    from gcs.resolver.aco import ColonyResolver, Variant

    problem = _circle(8)
    assert flying_on_min_separation(problem) == pytest.approx(0.0, abs=1e-6)
    alone = ColonyResolver(Variant("no-polish", heuristic="progress", ranked=True)).solve(problem, seed=seed)
    plan = ImprovedPlusACO().solve(problem, seed=seed)
    # the colony alone is left in conflict (seed 1) or with kilometres of delay (seed 2)
    assert not alone.feasible or alone.total_delay_m > 1000.0
    assert plan.feasible and plan.total_delay_m < 1000.0
    _check_plan(problem, plan)
