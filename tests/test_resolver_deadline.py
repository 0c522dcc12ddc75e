"""improved+ under a deadline (issue 10, punctuality): checked with fake clocks, never by timing.

The clocks here are injected through ``now_s``.  :class:`_WorkClock` runs on the solve's own
counted work (the separation evaluations of :mod:`gcs.resolver.work`), so "how late" is a count:
with it, the solve returns within 1.1 x the deadline *of its own work*, whatever the phase the
deadline falls in.  :class:`_SwitchClock` jumps past the deadline when the test says so (from
inside a phase), and the work done after that moment is counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

import gcs.resolver.aco as aco
import gcs.resolver.sequential as sequential
from gcs.resolver import (
    ImprovedPlusACO,
    Intruder,
    Plan,
    Problem,
    ResolverParams,
    plan_min_separation,
)
from gcs.resolver.deadline import RESERVE, Deadline, DeadlinePassedError
from gcs.resolver.kinematics import Geometry
from gcs.resolver.work import WorkMeter, counted
from sitl_fixtures.resolve_scale import antipodal_circle, box_uavs

_S_PER_EVAL = 1e-7  # the work clock: 10 M separation evaluations a second (about this machine's rate)


def _box(n: int, intruders: int, seed: int) -> Problem:
    """A dense box: ``n`` UAVs with random starts and goals 1.5 separations apart, ``intruders`` at 1-3x top speed.

    Not the benchmark's :func:`sitl_fixtures.resolve_scale.dense_box` (which draws the intruders differently): on
    these boxes the colony alone stays in conflict long enough for every local-search phase to run, which the
    phase cuts below need."""
    rng = np.random.default_rng([seed, n, intruders])
    params = ResolverParams()
    uavs, side = box_uavs(rng, n, params)
    xs = []
    centre = complex(side / 2, side / 2)
    for j in range(intruders):
        start = centre + 0.75 * side * np.exp(1j * rng.uniform(0, 2 * math.pi))
        aim = centre + complex(*rng.normal(0, side / 6, 2))
        v = (aim - start) / abs(aim - start) * rng.uniform(1.0, 3.0) * max(params.speeds_mps)
        xs.append(Intruder(f"X{j}", (start.real, start.imag), (v.real, v.imag)))
    return Problem(tuple(uavs), tuple(xs), params)


class _WorkClock:
    """Seconds = the solve's separation evaluations so far x :data:`_S_PER_EVAL` (+ 1 ns a read)."""

    def __init__(self) -> None:
        self.reads = 0

    def __call__(self) -> float:
        self.reads += 1
        return counted() * _S_PER_EVAL + self.reads * 1e-9


class _SwitchClock:
    """0 until :meth:`jump` is called, then far past any deadline; remembers the work counted at the jump."""

    def __init__(self) -> None:
        self.t = 0.0
        self.evals_at_jump: int | None = None
        self.reads_after = 0

    def jump(self) -> None:
        if self.evals_at_jump is None:
            self.t, self.evals_at_jump = 1e9, counted()

    def __call__(self) -> float:
        self.reads_after += self.evals_at_jump is not None
        return self.t


@contextmanager
def _wrapped(module: Any, name: str, before: Callable[[int], None]) -> Iterator[list[Any]]:
    """Patch ``module.name`` so that ``before(call_number)`` runs before each call; yields the calls' arguments."""
    original = getattr(module, name)
    calls: list[Any] = []

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        calls.append(args)
        before(len(calls))
        return original(*args, **kwargs)

    setattr(module, name, wrapper)
    try:
        yield calls
    finally:
        setattr(module, name, original)


def _pairs(problem: Problem) -> int:
    n = len(problem.uavs)
    return n * (n - 1) // 2 + n * len(problem.intruders)


def _plan_check_evals(problem: Problem) -> int:
    """What building the final plan costs: one flight of the plan, every pair at every step."""
    return problem.params.steps * _pairs(problem)


def _consistent(problem: Problem, plan: Plan) -> None:
    """The plan says what it is: its separation and feasibility agree with the independent re-check."""
    sep = plan_min_separation(problem, plan)
    assert sep == pytest.approx(plan.min_separation_m, abs=1e-6)
    assert plan.feasible == (sep > problem.params.separation_m)


# --- the mechanism ---------------------------------------------------------------------------------------------

def test_the_deadline_keeps_a_reserve_and_latches() -> None:
    reads = []

    def clock() -> float:
        reads.append(1)
        return 0.88 + 0.02 * len(reads)  # 0.90, 0.92, 0.94, ...

    d = Deadline(clock, start_s=0.0, budget_s=1.0, reserve=0.07)
    assert d.end_s == pytest.approx(0.93) and 0.05 <= RESERVE <= 0.08
    assert Deadline(clock, 2.0, 1.0).end_s == pytest.approx(3.0 - RESERVE)
    assert not d.due()  # 0.90
    assert not d.due()  # 0.92
    assert d.due() and d.passed  # 0.94: the search's share (93 %) is spent
    with pytest.raises(DeadlinePassedError):
        d.check()
    assert len(reads) == 3  # once passed, the clock is not read again


def test_chunked_scores_are_the_same_bits() -> None:
    problem = _box(12, 3, 0)
    geom = Geometry.from_problem(problem)
    tau = np.full((geom.n, geom.steps, geom.k), 1.0)
    run = aco._construct(geom, problem.params, aco.IMPROVED_PLUS, tau, 200, np.random.default_rng(0))
    whole = run.scores(geom, problem.params)
    calls = []
    chunked = run.scores(geom, problem.params, check=lambda: calls.append(1))
    assert len(calls) == math.ceil(200 / aco._SCORE_ROWS)
    for a, b in zip(whole, chunked, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.parametrize("make", [lambda: _box(12, 3, 0), lambda: _box(16, 4, 1), lambda: antipodal_circle(12)],
                         ids=["box12", "box16", "circle12"])
def test_a_deadline_that_does_not_bind_changes_nothing(make: Callable[[], Problem]) -> None:
    problem = make()
    problem = replace(problem, params=replace(problem.params, iterations=6))
    free = ImprovedPlusACO().solve(problem, seed=3)
    clock = _WorkClock()
    timed = ImprovedPlusACO().solve(problem, seed=3, deadline_s=1e9, now_s=clock)
    assert clock.reads > 100  # the deadline was checked all along
    assert timed.to_dict() == free.to_dict() and timed.work_evals == free.work_evals


# --- punctuality on the solve's own work --------------------------------------------------------------------------

@pytest.mark.parametrize("make", [lambda: _box(12, 3, 0), lambda: _box(20, 4, 2), lambda: antipodal_circle(16)],
                         ids=["box12", "box20", "circle16"])
@pytest.mark.parametrize("deadline_s", [0.05, 0.2, 1.0])
def test_returns_within_a_tenth_of_the_deadline_of_its_own_work(make: Callable[[], Problem],
                                                                deadline_s: float) -> None:
    problem = make()
    plan = ImprovedPlusACO().solve(problem, seed=0, deadline_s=deadline_s, now_s=_WorkClock())
    if plan.work_evals * _S_PER_EVAL >= (1.0 - RESERVE) * deadline_s:
        assert plan.stop_reason == "deadline"
    # on this clock, time is work: the whole solve, the plan's own check included, within 1.1 x the deadline
    assert plan.work_evals * _S_PER_EVAL <= 1.1 * deadline_s
    _consistent(problem, plan)


# --- which plan comes back -------------------------------------------------------------------------------------

def test_cut_after_the_warm_start_returns_its_plan_and_does_no_more() -> None:
    problem = _box(12, 3, 0)
    clock = _SwitchClock()
    original = sequential.sequential_plans
    warm: list[np.ndarray] = []

    def warm_start(*args: Any, **kwargs: Any) -> list[np.ndarray]:
        warm.extend(original(*args, **kwargs))
        clock.jump()
        return list(warm)

    aco.sequential_plans = warm_start
    try:
        plan = ImprovedPlusACO().solve(problem, seed=0, deadline_s=1.0, now_s=clock)
    finally:
        aco.sequential_plans = original
    geom = Geometry.from_problem(problem)
    best, _, _ = aco._best_of(geom, problem.params, aco.simulate(geom, np.stack(warm)), repair=True)
    assert not best.conflict  # a feasible warm start
    assert plan.feasible and plan.stop_reason == "deadline" and plan.iterations_run == 0
    assert plan.objective == best.objective
    expected = aco.build_plan(problem, geom, "x", 0, best.choice, (), "x")
    for mine, theirs in zip(plan.uavs, expected.uavs, strict=True):
        assert np.array_equal(mine.heading_deg, theirs.heading_deg) and np.array_equal(mine.path_m, theirs.path_m)
    assert clock.evals_at_jump is not None
    # after the jump: only the flights of the warm plans (to rank them) and of the plan returned
    assert plan.work_evals - clock.evals_at_jump <= (len(warm) + 1) * _plan_check_evals(problem)
    _consistent(problem, plan)


_CIRCLE, _BOX = antipodal_circle(12), _box(12, 3, 0)


@pytest.mark.parametrize("case, beam, phase, call", [
    (_CIRCLE, 0, "_rollout_from", 3), (_CIRCLE, 0, "_rollout_from", 400), (_BOX, 0, "_rollout_from", 30),
    (_BOX, 200, "plan_one", 5), (_BOX, 0, "_clear_first_conflict", 2), (_BOX, 0, "_pair_moves", 5),
    (_BOX, 0, "_construct", 4), (antipodal_circle(20), 200, "plan_many", 60)],
    ids=["circle-local-3", "circle-local-400", "box-local-30", "box-warm-5", "box-clear-2", "box-pairs-5",
         "box-colony-4", "circle20-lns-60"])
def test_cut_inside_a_phase_keeps_the_best_feasible_plan(case: Problem, beam: int, phase: str, call: int) -> None:
    """The deadline passes inside a phase: the best plan so far comes back (feasible if one was), at once."""
    # (the large-neighbourhood search only where it is the phase cut: elsewhere it would end the solve early)
    problem = replace(case, params=replace(case.params, patience=0, polish_after=2, iterations=12, beam_width=beam,
                                           lns_tries=400 if phase == "plan_many" else 0))
    clock = _SwitchClock()
    feasible: list[float] = []  # the objective of every conflict-free plan the solve ranked best of a batch
    original = aco._best_of

    def best_of(*args: Any, **kwargs: Any) -> Any:
        out = original(*args, **kwargs)
        if not out[0].conflict:
            feasible.append(out[0].objective)
        return out

    module = sequential if phase in ("plan_one", "plan_many") else aco
    aco._best_of = best_of
    try:
        with _wrapped(module, phase, lambda k: clock.jump() if k == call else None) as calls:
            plan = ImprovedPlusACO().solve(problem, seed=1, deadline_s=1.0, now_s=clock)
    finally:
        aco._best_of = original
    assert len(calls) >= call
    assert plan.stop_reason == "deadline"
    assert clock.evals_at_jump is not None
    if feasible:  # never an infeasible plan once a feasible one was found, and never a worse one
        assert plan.feasible and plan.objective <= min(feasible) * (1 + 1e-9) + 1e-9
    # after the jump: the rest of a colony iteration without redraws at most (only when there is no plan yet)
    # and the plan's own check
    geom = Geometry.from_problem(problem)
    batches = max(problem.params.ants // geom.n, problem.params.min_batches)
    assert plan.work_evals - clock.evals_at_jump <= (batches + 1) * _plan_check_evals(problem)
    assert clock.reads_after <= 1  # the deadline latches: once past, the clock is not read again
    _consistent(problem, plan)


def test_nothing_feasible_in_time_says_so() -> None:
    """Cut in the warm start's first beam search of a dense box: no feasible plan yet, one cheap iteration."""
    problem = _box(20, 4, 0)
    clock = _SwitchClock()
    with _wrapped(sequential, "plan_one", lambda k: clock.jump() if k == 2 else None):
        plan = ImprovedPlusACO().solve(problem, seed=0, deadline_s=1.0, now_s=clock)
    assert not plan.feasible and plan.stop_reason == "deadline" and plan.iterations_run == 1
    assert len(plan.uavs) == 20 and all(u.path_m.shape == (problem.params.steps + 1, 2) for u in plan.uavs)
    geom = Geometry.from_problem(problem)
    batches = max(problem.params.ants // geom.n, problem.params.min_batches)
    assert clock.evals_at_jump is not None and batches == 24
    assert plan.work_evals - clock.evals_at_jump <= 2 * _plan_check_evals(problem)  # one joint plan, and its check
    _consistent(problem, plan)


def test_basic_and_improved_keep_the_seeds_deadline() -> None:
    """Only improved+ is punctual this way: basic and improved still finish the iteration the deadline falls in."""
    problem = _box(12, 3, 0)
    for algorithm in (aco.BasicACO, aco.ImprovedACO):
        clock = _SwitchClock()

        def at_first(k: int, c: _SwitchClock = clock) -> None:
            if k == 1:
                c.jump()

        with _wrapped(aco, "_construct", at_first):
            plan = algorithm().solve(problem, seed=0, deadline_s=1.0, now_s=clock)
        assert plan.iterations_run == 1 and plan.stop_reason == "deadline"
        meter = WorkMeter()
        with meter.counting():
            aco.simulate(Geometry.from_problem(problem), np.zeros((1, problem.params.steps, 12), dtype=np.int64))
        assert meter.evals == _plan_check_evals(problem)
