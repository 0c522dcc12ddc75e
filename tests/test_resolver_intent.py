"""Intruders on a piecewise-linear path (``Intruder.legs``): exact continuous separation, and plans
that keep clear of a vehicle along its published plan where a constant-velocity model would not.

The references are independent of gcs.resolver's geometry: dense sampling of positions
integrated leg by leg (``tests/resolver_sampling.py``), and the referee
(``tests/resolver_check.py``, which imports nothing from ``gcs``), which reads the scenario's
TOML and the plan's JSON and splits each step where the intruder turns.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from resolver_check import check_plan
from resolver_sampling import intruder_positions, sampled_min_separation

from gcs.errors import ScenarioError
from gcs.resolver import (
    ALGORITHMS,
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
from gcs.resolver.aco import build_plan
from gcs.resolver.kinematics import Geometry
from gcs.resolver.separation import pair_min_distances

STRAIGHT_15 = 1 * 3 + 2  # manoeuvre index: no turn, 15 m/s


def to_toml(problem: Problem) -> str:
    """The scenario file of ``problem`` (for the referee), legs included."""
    p = problem.params
    out = ["[resolver]", f"steps = {p.steps}", f"step_s = {float(p.step_s)!r}", f"separation_m = {float(p.separation_m)!r}",
           f"yaw_deg = {float(p.yaw_deg)!r}", f"speeds_mps = [{', '.join(repr(v) for v in p.speeds_mps)}]", ""]
    for u in problem.uavs:
        out += ["[[uav]]", f'id = "{u.id}"', f"start_m = [{float(u.start_m[0])!r}, {float(u.start_m[1])!r}]",
                f"goal_m = [{float(u.goal_m[0])!r}, {float(u.goal_m[1])!r}]", f"speed_mps = {float(u.speed_mps)!r}",
                f"heading_deg = {float(math.degrees(u.heading_rad))!r}", ""]
    for x in problem.intruders:
        legs = ", ".join(f"{{ t_s = {float(t)!r}, velocity_mps = [{float(v[0])!r}, {float(v[1])!r}] }}" for t, v in x.legs)
        out += ["[[intruder]]", f'id = "{x.id}"', f"start_m = [{float(x.start_m[0])!r}, {float(x.start_m[1])!r}]",
                f"velocity_mps = [{float(x.velocity_mps[0])!r}, {float(x.velocity_mps[1])!r}]", f"legs = [{legs}]", ""]
    return "\n".join(out)


def _plan(problem: Problem, choice: np.ndarray) -> Plan:
    return build_plan(problem, Geometry.from_problem(problem), "fixed", 0, choice, (), "fixed")


def _random_problem(rng: np.random.Generator) -> Problem:
    steps, step_s = int(rng.integers(3, 8)), float(rng.choice([30.0, 45.0, 60.0]))
    params = ResolverParams(steps=steps, step_s=step_s, separation_m=500.0)
    uavs = tuple(UavState(f"U{i}", tuple(rng.uniform(-3000, 3000, 2)), tuple(rng.uniform(-9000, 9000, 2)),
                          float(rng.uniform(-math.pi, math.pi)), 10.0) for i in range(int(rng.integers(1, 3))))
    intruders = []
    for j in range(int(rng.integers(1, 4))):
        times = np.sort(rng.uniform(1.0, steps * step_s * 1.1, int(rng.integers(0, 6))))
        times = times[np.diff(times, prepend=0.0) > 1e-3]
        legs = tuple((float(t), tuple(rng.uniform(-25, 25, 2))) for t in times)
        intruders.append(Intruder(f"X{j}", tuple(rng.uniform(-4000, 4000, 2)), tuple(rng.uniform(-25, 25, 2)), legs))
    return Problem(uavs, tuple(intruders), params)


def _sampled_step_min(problem: Problem, plan: Plan, k: int, uav: int, intruder: Intruder, samples: int) -> float:
    """Brute force: one UAV against one intruder during step ``k``, positions sampled ``samples`` times."""
    step_s = problem.params.step_s
    u = plan.uavs[uav]
    p0, p1, v = u.path_m[k], u.path_m[k + 1], u.speed_mps[k]
    if v == 0:
        return math.inf
    seg_t = float(np.hypot(*(p1 - p0))) / v
    tau = np.linspace(0.0, seg_t, samples + 1)
    own = p0 + np.outer(tau / seg_t if seg_t > 0 else 0 * tau, p1 - p0)
    theirs = intruder_positions(intruder.start_m, intruder.velocity_mps, intruder.legs, k * step_s + tau)
    return float(np.hypot(*(own - theirs).T).min())


@pytest.mark.parametrize("seed", range(40))
def test_path_intruder_separation_is_exact_against_brute_force_and_the_referee(seed: int) -> None:
    rng = np.random.default_rng(seed)
    problem = _random_problem(rng)
    geom = Geometry.from_problem(problem)
    choice = rng.integers(0, geom.k, (geom.steps, geom.n))
    plan = _plan(problem, choice)
    n, q = geom.n, len(problem.intruders)
    # per step, per UAV-intruder pair: exact against dense sampling (never above any sample, within a spacing)
    path = np.stack([u.path_m for u in plan.uavs], axis=1)
    for k in range(geom.steps):
        speed = np.array([u.speed_mps[k] for u in plan.uavs])
        seg = (path[k + 1] - path[k]) @ np.array([1, 1j])
        t_end = np.where(speed > 0, np.abs(seg) / np.where(speed > 0, speed, 1), 0.0)
        vel = np.where(t_end > 0, seg / np.where(t_end > 0, t_end, 1), 0)
        d = pair_min_distances(geom, (path[k] @ np.array([1, 1j]))[None], vel[None], t_end[None], (speed > 0)[None],
                               k)[0, n * (n - 1) // 2:].reshape(n, q)
        for i in range(n):
            for j, x in enumerate(problem.intruders):
                brute = _sampled_step_min(problem, plan, k, i, x, 4000)
                if math.isinf(brute):
                    assert math.isinf(d[i, j])
                    continue
                rel_speed = 15.0 + max(math.hypot(*v) for v in [x.velocity_mps, *(v for _, v in x.legs)])
                assert d[i, j] <= brute + 1e-6
                assert brute - d[i, j] <= rel_speed * problem.params.step_s / 4000 + 1e-6
    # the whole plan: the referee's own exact split and its sampling agree with the plan's figure
    verdict = check_plan(to_toml(problem), plan.to_dict(), samples=400)
    assert not verdict.problems
    assert verdict.min_separation_m == pytest.approx(plan.min_separation_m, rel=1e-9, abs=1e-6)
    assert plan_min_separation(problem, plan) == pytest.approx(plan.min_separation_m, rel=1e-12, abs=1e-9)
    assert sampled_min_separation(problem, plan, dt_s=0.5) >= plan.min_separation_m - 1e-6


def test_a_velocity_change_mid_step_is_split_not_sampled_at_the_step_ends() -> None:
    # The UAV flies east along y = 0 for one 100 s step at 15 m/s.  The intruder starts 2 km north and
    # flies east with it; at t = 50 s it turns to (15, -80) m/s, crosses the lane at t = 75 s exactly where
    # the UAV is, and is 2 km south at the step's end.  2 km apart at both step ends, 0 m mid-step; at
    # constant velocity it would stay 2 km away.
    params = ResolverParams(steps=1, step_s=100.0, speeds_mps=(15.0,), separation_m=1000.0)
    uav = UavState("U", (0.0, 0.0), (10_000.0, 0.0), 0.0, 15.0)
    turning = Intruder("X", (0.0, 2000.0), (15.0, 0.0), ((50.0, (15.0, -80.0)),))
    problem = Problem((uav,), (turning,), params)
    plan = _plan(problem, np.full((1, 1), 1))  # straight (one speed: index 1)
    ends = [math.dist(plan.uavs[0].path_m[k], turning.position_at(100.0 * k)) for k in (0, 1)]
    assert ends == pytest.approx([2000.0, 2000.0])
    assert plan.min_separation_m == pytest.approx(0.0, abs=1e-6)
    assert not plan.feasible
    assert check_plan(to_toml(problem), plan.to_dict()).min_separation_m == pytest.approx(0.0, abs=1e-6)
    straight = _plan(Problem((uav,), (Intruder("X", (0.0, 2000.0), (15.0, 0.0)),), params), np.full((1, 1), 1))
    assert straight.min_separation_m == pytest.approx(2000.0)


def test_legs_that_change_nothing_give_the_constant_velocity_figures() -> None:
    """The piece code against the constant-velocity code: the same path, split or not."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        problem = _random_problem(rng)
        plain = tuple(Intruder(x.id, x.start_m, x.velocity_mps) for x in problem.intruders)
        split = tuple(Intruder(x.id, x.start_m, x.velocity_mps,
                               tuple((float(t), x.velocity_mps) for t in sorted(rng.uniform(1, 500, 3))))
                      for x in problem.intruders)
        geom = Geometry.from_problem(problem)
        choice = rng.integers(0, geom.k, (geom.steps, geom.n))
        a = _plan(Problem(problem.uavs, plain, problem.params), choice)
        b = _plan(Problem(problem.uavs, split, problem.params), choice)
        assert Geometry.from_problem(Problem(problem.uavs, plain, problem.params)).intruder_pieces is None
        assert b.min_separation_m == pytest.approx(a.min_separation_m, rel=1e-9, abs=1e-6)
        assert flying_on_min_separation(Problem(problem.uavs, split, problem.params)) == pytest.approx(
            flying_on_min_separation(Problem(problem.uavs, plain, problem.params)), rel=1e-9, abs=1e-6)


def test_intruder_position_and_bad_legs() -> None:
    x = Intruder("X", (0.0, 0.0), (10.0, 0.0), ((45.0, (0.0, 10.0)), (300.0, (-5.0, 0.0))))
    assert x.position_at(0.0) == (0.0, 0.0)
    assert x.position_at(45.0) == (450.0, 0.0)
    assert x.position_at(100.0) == (450.0, 550.0)
    assert x.position_at(400.0) == (-50.0, 2550.0)
    for legs in [((0.0, (1.0, 1.0)),), ((10.0, (1.0, 1.0)), (10.0, (2.0, 2.0))), ((math.nan, (1.0, 1.0)),),
                 ((5.0, (math.inf, 1.0)),)]:
        with pytest.raises(ValueError, match="legs"):
            Intruder("X", (0.0, 0.0), (1.0, 0.0), legs)  # type: ignore[arg-type]


# ---------------------------------------------------------------- the point of it: a vehicle that turns

#  Another station's vehicle F flies east 4 km south of our lane, then (its own plan: it is avoiding
#  something of its own) turns north at t = 330 s, mid-step, and crosses our lane at t = 730 s, where our
#  UAV flying straight at 15 m/s then is.  At constant velocity F never comes near.
PARAMS = ResolverParams(steps=20, step_s=60.0, separation_m=1000.0)
OURS = UavState("U1", (0.0, 0.0), (15_000.0, 0.0), 0.0, 15.0)
F_TRUE = Intruder("F", (7650.0, -4000.0), (10.0, 0.0), ((330.0, (0.0, 10.0)),))
F_CONSTANT = Intruder("F", (7650.0, -4000.0), (10.0, 0.0))


def test_turning_vehicle_premise() -> None:
    assert flying_on_min_separation(Problem((OURS,), (F_CONSTANT,), PARAMS)) > 3000.0
    assert flying_on_min_separation(Problem((OURS,), (F_TRUE,), PARAMS)) < 100.0


@pytest.mark.parametrize("algorithm", sorted(ALGORITHMS))
def test_plan_keeps_clear_of_the_published_path_and_constant_velocity_would_not(algorithm: str) -> None:
    truth = to_toml(Problem((OURS,), (F_TRUE,), PARAMS))
    blind = make_resolver(algorithm).solve(Problem((OURS,), (F_CONSTANT,), PARAMS), seed=0)
    assert blind.feasible  # against a constant-velocity F it sees nothing to avoid ...
    claims = {k: v for k, v in blind.to_dict().items() if k not in ("feasible", "min_separation_m")}
    verdict = check_plan(truth, claims)  # (its own claims were about the constant-velocity model)
    assert not verdict.problems and not verdict.conflict_free  # ... and it cuts across F's real path
    assert verdict.min_separation_m < PARAMS.separation_m
    aware = make_resolver(algorithm).solve(Problem((OURS,), (F_TRUE,), PARAMS), seed=0)
    assert aware.feasible
    verdict = check_plan(truth, aware.to_dict())
    assert not verdict.problems, verdict.problems
    assert verdict.conflict_free and verdict.min_separation_m > PARAMS.separation_m
    assert verdict.sampled_min_separation_m > PARAMS.separation_m


def test_turning_intruders_among_several_uavs_stay_clear() -> None:
    """Two UAVs crossing, two vehicles on turning published paths: improved+ (warm start, local search,
    first-conflict clearing all see the pieces) finds a plan the referee passes."""
    uavs = (OURS, UavState("U2", (15_000.0, 600.0), (0.0, 600.0), math.pi, 15.0))
    f2 = Intruder("G", (2000.0, 5000.0), (0.0, -5.0), ((200.0, (8.0, -8.0)), (470.0, (12.0, 2.0))))
    problem = Problem(uavs, (F_TRUE, f2), PARAMS)
    plan = make_resolver("improved+").solve(problem, seed=1)
    verdict = check_plan(to_toml(problem), plan.to_dict())
    assert not verdict.problems, verdict.problems
    assert plan.feasible and verdict.conflict_free


def test_scenario_file_legs_and_their_errors() -> None:
    text = to_toml(Problem((OURS,), (F_TRUE,), PARAMS))
    problem = parse_scenario(text, "t.toml")
    assert problem.intruders[0].legs == ((330.0, (0.0, 10.0)),)
    bad = text.replace("t_s = 330.0", "t_s = -1.0")
    with pytest.raises(ScenarioError, match=r"intruder 'F'.legs\[0\].t_s"):
        parse_scenario(bad, "t.toml")
    with pytest.raises(ScenarioError, match="unknown key"):
        parse_scenario(text.replace("t_s = 330.0", "t_s = 330.0, v = 1"), "t.toml")
    with pytest.raises(ScenarioError, match="velocity_mps"):
        parse_scenario(text.replace("velocity_mps = [0.0, 10.0]", "velocity_mps = [0.0]"), "t.toml")


def test_column_subsets_and_the_colony_agree_with_the_full_measure() -> None:
    """The incremental local search measures only some columns: with pieces, they are the full measure's."""
    from gcs.resolver.aco import simulate
    from gcs.resolver.separation import pair_columns

    rng = np.random.default_rng(3)
    uavs = tuple(UavState(f"U{i}", tuple(rng.uniform(-3000, 3000, 2)), tuple(rng.uniform(-9000, 9000, 2)),
                          0.0, 10.0) for i in range(4))
    problem = Problem(uavs, (Intruder("H", (500.0, 500.0), (-4.0, 2.0)), F_TRUE,  # one at constant velocity too
                             Intruder("G", (0.0, 0.0), (3.0, 1.0), ((95.0, (-9.0, 4.0)),))),
                      ResolverParams(steps=6, step_s=60.0))
    geom = Geometry.from_problem(problem)
    assert geom.intruder_pieces is not None and geom.intruder_pieces.which.tolist() == [1, 2]
    run = simulate(geom, rng.integers(0, geom.k, (5, geom.steps, geom.n)))
    for k in range(geom.steps):
        args = (run.pos_m[:, k], run.vel_mps[:, k], run.t_end_s[:, k], run.active[:, k], k)
        full = pair_min_distances(geom, *args)
        assert np.array_equal(full, run.step_min_m[:, k])
        for uav_set in ([0], [1, 3], [2]):
            cols = pair_columns(geom, np.array(uav_set))
            assert np.array_equal(pair_min_distances(geom, *args, columns=cols), full[:, cols])
