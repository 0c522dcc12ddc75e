"""improved+'s search at scale (issue 10): the screened beam step, the repairing prioritised planner and
the large-neighbourhood search.  Every plan is re-checked by the independent referee
(:func:`sitl_fixtures.resolve_scale.referee`: its own kinematics and exact separation)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from gcs.errors import ConfigError
from gcs.resolver import (
    Hint,
    ImprovedPlusACO,
    Intruder,
    Plan,
    Problem,
    ResolverParams,
    UavState,
    lns,
    sequential,
)
from gcs.resolver.aco import build_plan, simulate
from gcs.resolver.kinematics import Geometry, delays
from gcs.resolver.separation import piece_min_distances, segment_min_distance
from sitl_fixtures import resolve_scale as sc


def _uav(name: str, start: tuple[float, float], goal: tuple[float, float], speed: float = 10.0) -> UavState:
    heading = float(np.angle(complex(goal[0] - start[0], goal[1] - start[1])))
    return UavState(name, start, goal, heading, speed)


def _referee_ok(problem: Problem, choice: np.ndarray) -> sc.Verdict:
    geom = Geometry.from_problem(problem)
    plan = build_plan(problem, geom, "improved+", 0, choice, (), "x")
    return sc.referee(problem, plan.to_dict(history=False)["uavs"])


# --- the screened beam step -------------------------------------------------------------------------------

@pytest.mark.parametrize("pieces", [False, True], ids=["constant", "pieces"])
def test_screened_step_equals_measuring_every_pair(pieces: bool) -> None:
    """_clear skips the pairs too far apart to meet: it must agree with measuring them all, exactly."""
    rng = np.random.default_rng(7)
    geom = Geometry.from_problem(Problem((_uav("A", (0.0, 0.0), (1.0, 0.0)),), (), ResolverParams()))
    sep = geom.separation_m
    kept = lost = 0
    for trial in range(60):
        b, m = int(rng.integers(1, 40)), int(rng.integers(0, 30))
        pos = rng.uniform(-8000, 8000, b) + 1j * rng.uniform(-8000, 8000, b)
        vel = rng.uniform(-15, 15, (b, geom.k)) + 1j * rng.uniform(-15, 15, (b, geom.k))
        t_end = np.where(rng.random((b, geom.k)) < 0.2, rng.uniform(0, geom.step_s, (b, geom.k)), geom.step_s)
        o_pos = rng.uniform(-8000, 8000, m) + 1j * rng.uniform(-8000, 8000, m)
        o_vel = rng.uniform(-45, 45, m) + 1j * rng.uniform(-45, 45, m)
        o_to = rng.uniform(1.0, geom.step_s, m)
        o_from = rng.uniform(0.0, 1.0, m) * o_to if pieces else None
        reach = np.full(b, float(np.abs(vel).max() * geom.step_s))
        frm = np.zeros(m) if o_from is None else o_from
        rows = [np.broadcast_to(a, (b, m)) for a in (o_pos, o_vel, o_to, frm, o_to > frm,
                                                      o_vel * (o_to - frm))]  # each state, the same obstacles
        got = sequential._clear(geom, pos, vel, t_end, reach, *rows)
        if o_from is None:
            d = segment_min_distance(pos[:, None, None] - o_pos, vel[..., None] - o_vel,
                                     np.minimum(t_end[..., None], o_to))
            want = (d > sep).all(axis=-1)
        else:
            want = piece_min_distances(pos[:, None, None], vel[..., None], t_end[..., None], o_pos, o_vel, o_from,
                                       o_to) > sep
        assert got.shape == (b, geom.k) and np.array_equal(got, want), trial
        kept += int(want.sum())
        lost += int((~want).sum())
    assert kept and lost  # the draws reach both outcomes
    # and a pair just inside the screen's reach that does meet is caught
    one = np.ones((1, 1))
    got = sequential._clear(geom, np.array([0j]), np.full((1, geom.k), 15.0 + 0j), np.full((1, geom.k), geom.step_s),
                            np.array([15.0 * geom.step_s]), 2000.0 + 0j * one, 0j * one, geom.step_s * one,
                            0.0 * one, one > 0, 0j * one)
    assert not got.any()


# --- the repairing prioritised planner ----------------------------------------------------------------------

def test_no_route_past_the_intruders_gives_none() -> None:
    params = ResolverParams(steps=6, step_s=60.0, separation_m=1000.0)
    # the intruder sits on the UAV's start: no manoeuvre keeps separation
    problem = Problem((_uav("A", (0.0, 0.0), (5000.0, 0.0)),), (Intruder("X", (100.0, 0.0), (0.0, 0.0)),), params)
    geom = Geometry.from_problem(problem)
    assert sequential._prioritised(geom, [0], 50, np.random.default_rng(0), lambda: False, None) is None


def test_box40_is_repaired_not_restarted() -> None:
    """A dense 40-UAV box (seed 3; the benchmark's is seed 0): in the first order some UAVs find no route
    among those planned before them, and two (UAVs 30 and 37 here) block each other in either order.
    The repair bumps the routes in the way, plans that pair jointly, and ends conflict-free in one
    pass (the old planner restarted with a new order at each failure, and ran out of orders)."""
    problem = sc.scale_case("box", 40, 3)
    geom = Geometry.from_problem(problem)
    failed: list[int] = []
    pairs: list[tuple[int, int, bool]] = []
    one, two = sequential.plan_one, sequential.plan_pair

    def spy_one(g: Geometry, uav: int, routes: list[sequential._Route], *args: Any, **kw: Any) -> Any:
        out = one(g, uav, routes, *args, **kw)
        if out is None and routes:
            failed.append(uav)
        return out

    def spy_two(g: Geometry, a: int, b: int, *args: Any, **kw: Any) -> Any:
        out = two(g, a, b, *args, **kw)
        pairs.append((a, b, out is not None))
        return out

    sequential.plan_one, sequential.plan_pair = spy_one, spy_two  # type: ignore[assignment]
    try:
        found = sequential.sequential_plans(geom, 200, np.random.default_rng([0, 1]), lambda: False, 1)
    finally:
        sequential.plan_one, sequential.plan_pair = one, two  # type: ignore[assignment]
    assert len(found) == 1
    assert len(set(failed)) >= 2
    assert any(ok for _, _, ok in pairs)  # a joint plan of a pair that blocked each other
    assert _referee_ok(problem, found[0]).feasible


@pytest.mark.parametrize("seed", [1, 2, 4, 5])
def test_unseen_box40_warm_starts_are_conflict_free(seed: int) -> None:
    problem = sc.scale_case("box", 40, seed)
    geom = Geometry.from_problem(problem)
    found = sequential.sequential_plans(geom, 200, np.random.default_rng([0, 1]), lambda: False, 1)
    assert len(found) == 1 and _referee_ok(problem, found[0]).feasible


def test_joint_pair_plan_is_conflict_free_and_reaches_both_goals() -> None:
    """Head-on on one line, 3 separations apart: the pair plan must split them, and both arrive."""
    params = ResolverParams(steps=10, step_s=60.0, separation_m=500.0)
    problem = Problem((_uav("A", (0.0, 0.0), (6000.0, 0.0)), _uav("B", (6000.0, 0.0), (0.0, 0.0))), (), params)
    geom = Geometry.from_problem(problem)
    pair = sequential.plan_pair(geom, 0, 1, [], 100, np.random.default_rng(0))
    assert pair is not None
    choice = np.stack([pair[0].choice, pair[1].choice], axis=1)
    verdict = _referee_ok(problem, choice)
    assert verdict.feasible and verdict.total_delay_m == 0.0
    assert pair[0].delay_m == pair[1].delay_m == 0.0
    # the routes it reports are the ones the kinematics fly
    flown = sequential.routes_of(geom, choice)
    for mine, theirs in zip(pair, flown, strict=True):
        live = theirs.t_end_s > 0
        assert np.array_equal(mine.t_end_s > 0, live)
        assert np.allclose(mine.pos_m[live], theirs.pos_m[live], atol=1e-6)


# --- the large-neighbourhood search -------------------------------------------------------------------------

def _warm(problem: Problem) -> tuple[Geometry, np.ndarray]:
    geom = Geometry.from_problem(problem)
    found = sequential.sequential_plans(geom, 200, np.random.default_rng([0, 1]), lambda: False, 1)
    assert found
    return geom, found[0]


@pytest.mark.parametrize(("kind", "size", "seed"), [("tight", 18, 1), ("live", 12, 1), ("circle", 16, 0)])
def test_lns_never_worse_always_conflict_free_and_reproducible(kind: str, size: int, seed: int) -> None:
    problem = sc.scale_case(kind, size, seed)
    params = replace(problem.params, lns_tries=60)
    geom, choice = _warm(problem)
    before = float(delays(geom, simulate(geom, choice[None]).final)[0] @ geom.weight)
    out, tries = lns.improve(geom, params, choice, np.random.default_rng(5), lambda: False)
    again, _ = lns.improve(geom, params, choice, np.random.default_rng(5), lambda: False)
    assert np.array_equal(out, again)
    assert 1 <= tries <= 60
    after = float(delays(geom, simulate(geom, out[None]).final)[0] @ geom.weight)
    assert after <= before + 1e-6
    verdict = _referee_ok(problem, out)
    assert verdict.feasible and verdict.total_delay_m == pytest.approx(after, abs=1e-3)


def test_lns_improves_the_warm_start() -> None:
    """live 12 (seed 1): the first warm start leaves about 900 m of delay; 96 tries take off most of it."""
    problem = sc.scale_case("live", 12, 1)
    geom, choice = _warm(problem)
    before = float(delays(geom, simulate(geom, choice[None]).final)[0].sum())
    out, _ = lns.improve(geom, replace(problem.params, lns_tries=96), choice, np.random.default_rng(0),
                         lambda: False)
    after = float(delays(geom, simulate(geom, out[None]).final)[0].sum())
    assert before > 500.0 and after < 0.5 * before


def test_lns_stops_when_told_and_at_zero_delay() -> None:
    problem = sc.scale_case("circle", 16, 0)
    geom, choice = _warm(problem)
    out, tries = lns.improve(geom, problem.params, choice, np.random.default_rng(0), lambda: True)
    assert tries == 0 and np.array_equal(out, choice)
    zero = sc.scale_case("box", 20, 0)
    geom, choice = _warm(zero)
    assert float(delays(geom, simulate(geom, choice[None]).final).sum()) == 0.0
    assert lns.improve(geom, zero.params, choice, np.random.default_rng(0), lambda: False)[1] == 0


def test_improved_plus_runs_the_lns_and_without_it_does_not() -> None:
    problem = sc.scale_case("circle", 16, 0)
    params = replace(problem.params, iterations=3)
    with_lns = ImprovedPlusACO(params).solve(problem, seed=0)
    without = ImprovedPlusACO(replace(params, lns_tries=0)).solve(problem, seed=0)
    for plan in (with_lns, without):
        assert sc.referee(problem, plan.to_dict(history=False)["uavs"]).feasible
    assert with_lns.total_delay_m < without.total_delay_m


# --- hints: the plan in flight as the start of a replan ----------------------------------------------------

def _hints_of(plan: Plan, first: int = 0) -> tuple[Hint, ...]:
    out = []
    for u in plan.uavs:
        last = len(u.speed_mps) if u.arrived_step is None else u.arrived_step + 1
        out.append(Hint(u.id, tuple(float(np.deg2rad(h)) for h in u.heading_deg[first:last]),
                        tuple(float(v) for v in u.speed_mps[first:last])))
    return tuple(out)


def test_a_hint_flies_the_plan_it_came_from_and_shifted_its_remainder() -> None:
    problem = sc.scale_case("live", 9, 0)
    plan = ImprovedPlusACO(replace(problem.params, iterations=3)).solve(problem, seed=0)
    assert plan.feasible
    geom = Geometry.from_problem(problem)
    choice = sequential.hinted_choice(geom, replace(problem, hints=_hints_of(plan)))
    assert choice is not None
    flown = build_plan(problem, geom, "x", 0, choice, (), "x")
    for mine, theirs in zip(flown.uavs, plan.uavs, strict=True):
        assert np.allclose(mine.path_m, theirs.path_m, atol=1e-6) and mine.arrived_step == theirs.arrived_step
    # mid-flight: the UAVs where the plan has them after 5 steps, the plan's remainder as the hint
    j = 5
    moved = tuple(replace(u, start_m=tuple(p.path_m[j]), heading_rad=float(np.deg2rad(p.heading_deg[j - 1])))
                  for u, p in zip(problem.uavs, plan.uavs, strict=True) if p.arrived_step is None or p.arrived_step >= j)
    later = replace(problem, uavs=moved, hints=tuple(h for h in _hints_of(plan, j) if h.id in {u.id for u in moved}))
    geom = Geometry.from_problem(later)
    choice = sequential.hinted_choice(geom, later)
    assert choice is not None
    again = build_plan(later, geom, "x", 0, choice, (), "x")
    by_id = {p.id: p for p in plan.uavs}
    for mine in again.uavs:
        theirs = by_id[mine.id]
        n = len(theirs.path_m) - j
        assert np.allclose(mine.path_m[:n], theirs.path_m[j:], atol=1e-6)
    assert sc.referee(later, again.to_dict(history=False)["uavs"]).feasible  # the rest of a conflict-free plan


def test_improved_plus_starts_from_a_conflict_free_hint() -> None:
    """With a tiny work budget nothing else gets planned: the hint's plan (or a better one) comes back."""
    problem = sc.scale_case("live", 9, 0)
    plan = ImprovedPlusACO(replace(problem.params, iterations=3)).solve(problem, seed=0)
    hinted = replace(problem, hints=_hints_of(plan))
    got = ImprovedPlusACO().solve(hinted, seed=1, work_evals=1)
    assert got.feasible and got.objective <= plan.objective + 1e-6
    blind = ImprovedPlusACO().solve(problem, seed=1, work_evals=1)
    assert not blind.feasible or blind.objective > got.objective
    # the seed's variants ignore hints
    from gcs.resolver import ImprovedACO
    a, b = (ImprovedACO(replace(problem.params, iterations=2)).solve(p, seed=0) for p in (problem, hinted))
    assert a.objective == b.objective and a.min_separation_m == b.min_separation_m


def test_bad_hints_are_refused() -> None:
    with pytest.raises(ValueError, match="as many finite headings as speeds"):
        Hint("U1", (0.0, 1.0), (5.0,))
    with pytest.raises(ValueError, match="finite"):
        Hint("U1", (float("nan"),), (5.0,))


# --- searches run together ----------------------------------------------------------------------------------

def test_searches_run_together_give_each_ones_own_route() -> None:
    """plan_many of several UAVs, each against its own obstacles, equals planning each alone when nothing
    random is drawn (a beam wider than the states, ties "late")."""
    problem = sc.scale_case("live", 6, 3)
    problem = replace(problem, params=replace(problem.params, steps=8))
    geom = Geometry.from_problem(problem)
    routes = sequential.routes_of(geom, np.full((geom.steps, geom.n), geom.k // 2 + 1))  # all straight, faster
    sets = [[r for j, r in enumerate(routes) if j != i] for i in range(geom.n)]
    rng = np.random.default_rng(0)
    together = sequential.plan_many(geom, list(range(geom.n)), sets, 10**6, rng)
    for i in range(geom.n):
        alone = sequential.plan_one(geom, i, sets[i], 10**6, np.random.default_rng(1))
        a, b = together[i], alone
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert np.array_equal(a.choice, b.choice) and a.delay_m == b.delay_m
    assert any(r is not None for r in together)


def test_workers_keep_the_jobs_order_and_run_them_on_their_threads() -> None:
    import threading
    from concurrent.futures import ThreadPoolExecutor

    def who(i: int) -> tuple[int, str]:
        return i, threading.current_thread().name

    with ThreadPoolExecutor(2, "t") as pool:
        done = sequential.Workers(pool, 3).run(who, [(i,) for i in range(10)])
    assert [i for i, _ in done] == list(range(10))
    assert len({name for _, name in done}) >= 2  # the caller's thread and at least one of the pool's
    assert sequential.Workers(None, 4).threads == 1  # no pool: the caller's thread only


def test_the_plan_is_the_same_on_any_number_of_threads() -> None:
    """The searches are seeded one by one, so sharing them out over threads changes nothing (a work budget, not a
    deadline, bounds the solve, so both runs do the same work)."""
    problem = sc.scale_case("circle", 24, 0)
    plans = [ImprovedPlusACO().solve(replace(problem, params=replace(problem.params, search_threads=t)), seed=4,
                                     work_evals=3_000_000) for t in (1, 2, 3)]
    first = plans[0].to_dict(history=False)
    assert all(p.to_dict(history=False) == first and p.work_evals == plans[0].work_evals for p in plans[1:])
    assert plans[0].stop_reason == "budget"  # the LNS ran (its searches are the ones shared out)
    with pytest.raises(ConfigError, match="search_threads"):
        ResolverParams(search_threads=0)


def test_tie_rules_shape_the_route_and_bad_ones_are_refused() -> None:
    problem = sc.scale_case("circle", 12, 0)
    geom = Geometry.from_problem(problem)
    straight = sequential.routes_of(geom, np.full((geom.steps, geom.n), geom.k // 2 + 1))  # all at the centre
    late, early = (sequential.plan_one(geom, 0, straight[1:], 200, np.random.default_rng(0), ties=t)
                   for t in ("late", "early"))
    assert late is not None and early is not None

    def lateness(r: sequential._Route) -> int:  # sum of step x |turn|
        flown = np.flatnonzero(r.t_end_s > 0)
        return int((flown * np.abs(r.choice[flown] // (geom.k // 3) - 1)).sum())

    assert not np.array_equal(late.choice, early.choice)
    assert lateness(late) > lateness(early) > 0  # it had to turn: later with "late", earlier with "early"
    with pytest.raises(ValueError, match="ties must be one of"):
        sequential.plan_many(geom, [0], [[]], 10, np.random.default_rng(0), ties=["soon"])
    with pytest.raises(ValueError, match="one route set each"):
        sequential.plan_many(geom, [0, 1], [[]], 10, np.random.default_rng(0))


def test_a_try_never_frees_a_uav_twice() -> None:
    """When no UAV flies at the same time as the delayed one (every gap infinite), its 'nearest' must still
    exclude it: freed twice, its delay would be counted out twice and a worse plan could be kept."""
    problem = sc.scale_case("live", 6, 0)
    geom, choice = _warm(problem)
    routes = sequential.routes_of(geom, choice)
    routes = [replace(r, delay_m=100.0) if i == 0 else replace(r, t_end_s=np.zeros_like(r.t_end_s))
              for i, r in enumerate(routes)]
    rng = np.random.default_rng(0)
    alone: list[sequential._Route | None] = [None] * geom.n
    for _ in range(300):
        free = lns._pick(geom, lns._Fleet.of(geom, routes), rng, 4, alone)
        assert len(set(free)) == len(free) <= 4 and free


# --- restarts: the other warm starts, then perturbations of the best plan --------------------------------------

def test_a_kick_is_a_conflict_free_perturbation_and_reproducible() -> None:
    problem = sc.scale_case("live", 12, 0)
    geom, choice = _warm(problem)
    kicked = lns.kick(geom, problem.params, choice, np.random.default_rng(3))
    again = lns.kick(geom, problem.params, choice, np.random.default_rng(3))
    assert kicked is not None and again is not None and np.array_equal(kicked, again)
    moved = [i for i in range(geom.n) if not np.array_equal(kicked[:, i], choice[:, i])]
    assert 1 <= len(moved) <= geom.n // 3  # only the freed third may change
    verdict = _referee_ok(problem, kicked)
    assert verdict.feasible


def test_a_stalled_search_starts_again_and_keeps_the_best(monkeypatch: pytest.MonkeyPatch) -> None:
    """live 12 (seed 0), counted work (reproducible): the search from the best warm start stalls; the solve then
    searches from other starts (and perturbations), within one budget of tries, and returns the best of all."""
    from gcs.resolver import aco

    problem = sc.scale_case("live", 12, 0)
    problem = replace(problem, params=replace(problem.params, lns_tries=600))
    calls: list[tuple[float, float, int]] = []  # (start objective, result objective, tries)
    original = aco.improve

    def improve(geom: Geometry, params: ResolverParams, choice: np.ndarray, *args: Any,
                **kwargs: Any) -> tuple[np.ndarray, int]:
        out, tries = original(geom, params, choice, *args, **kwargs)
        objective = [float(delays(geom, simulate(geom, c[None]).final)[0] @ geom.weight) for c in (choice, out)]
        calls.append((objective[0], objective[1], tries))
        return out, tries

    monkeypatch.setattr(aco, "improve", improve)
    plan = ImprovedPlusACO().solve(problem, seed=0, work_evals=10**9)
    assert len(calls) >= 2  # it started again
    assert sum(c[2] for c in calls) <= 600  # one budget for the whole solve
    assert calls[1][0] != calls[0][1]  # from another plan than where the first search ended
    assert plan.feasible and plan.objective <= min(c[1] for c in calls) + 1e-6
