"""The compiled beam search (:mod:`gcs.resolver.beam_kernel`) against brute force.

On problems small enough to fly every manoeuvre sequence (3 steps: 9^3 = 729), a beam wider than the
states it meets, with cells too small to merge two different states, must be exhaustive: its route
is the least delay of all the conflict-free sequences, found by the colony's own simulator
(:func:`gcs.resolver.aco.simulate`, exact closest approach per step), and it finds none exactly when
there is none.  The obstacles are intruders at constant velocity, intruders that change velocity
inside a step (legs), and another UAV's fixed route.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gcs.resolver import Intruder, Problem, ResolverParams, UavState, sequential
from gcs.resolver.aco import simulate
from gcs.resolver.kinematics import Geometry, delays
from gcs.resolver.work import WorkMeter

_PARAMS = ResolverParams(steps=3, step_s=90.0, separation_m=1000.0)


def _problem(rng: np.random.Generator, legs: bool) -> Problem:
    top = max(_PARAMS.speeds_mps) * _PARAMS.step_s
    goal = complex(*rng.normal(0.0, 1.0, 2))
    goal *= top * rng.uniform(1.5, 3.6) / abs(goal)
    heading = float(np.angle(goal)) + rng.uniform(-0.6, 0.6)
    ours = UavState("A", (0.0, 0.0), (goal.real, goal.imag), heading, 15.0)
    other_start = goal * rng.uniform(0.3, 0.7) + complex(*rng.uniform(-3000, 3000, 2))
    other_goal = other_start + complex(*rng.uniform(-4000, 4000, 2))
    other = UavState("B", (other_start.real, other_start.imag), (other_goal.real, other_goal.imag),
                     float(np.angle(other_goal - other_start)), 10.0)
    intruders = []
    for j in range(int(rng.integers(1, 4))):
        at = goal * rng.uniform(0.2, 0.9) + complex(*rng.uniform(-2500, 2500, 2))
        vel = complex(*rng.uniform(-20, 20, 2))
        start = at - vel * rng.uniform(0.0, _PARAMS.horizon_s)
        turn = ((float(rng.uniform(10, 250)), tuple(rng.uniform(-20, 20, 2))),) if legs and j == 0 else ()
        intruders.append(Intruder(f"X{j}", (start.real, start.imag), (vel.real, vel.imag), turn))
    return Problem((ours, other), tuple(intruders), _PARAMS)


def _brute_force(geom: Geometry, other_choice: np.ndarray) -> tuple[float | None, np.ndarray]:
    """The least delay of UAV 0 over every conflict-free sequence (None: there is none), and which are."""
    seqs = np.array(list(itertools.product(range(geom.k), repeat=geom.steps)))  # (729, steps)
    choice = np.stack([seqs, np.broadcast_to(other_choice, seqs.shape)], axis=-1)  # (R, steps, 2)
    run = simulate(geom, choice)
    q = geom.intruder_start_m.shape[0]
    ours = [0, *range(1, 1 + q)]  # pair columns: (A, B), then A with each intruder (B's own do not matter)
    clear = (run.step_min_m[:, :, ours] > geom.separation_m).all(axis=(1, 2))
    late = delays(geom, run.final)[:, 0]
    return (float(late[clear].min()) if clear.any() else None), clear


@pytest.mark.parametrize("legs", [False, True], ids=["constant", "legs"])
def test_a_wide_beam_is_exhaustive(legs: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sequential, "_CELL_SHARE", 1e-9)  # a cell merges only states at the same point
    rng = np.random.default_rng(11 if legs else 5)
    found = blocked = delayed = evals = 0
    for trial in range(40):
        problem = _problem(rng, legs)
        geom = Geometry.from_problem(problem)
        other_choice = np.full(geom.steps, int(rng.integers(0, geom.k)))
        other = sequential.routes_of(geom, np.stack([other_choice, other_choice], axis=1))[1]
        want, clear = _brute_force(geom, other_choice)
        meter = WorkMeter(None)
        with meter.counting():
            got = sequential.plan_one(geom, 0, [other], 10**5, np.random.default_rng(trial))
        if want is None:
            assert got is None, trial
            blocked += 1
            continue
        assert got is not None, trial
        assert got.delay_m == pytest.approx(want, abs=1e-6), trial
        # its route is one of the conflict-free sequences (the steps after an arrival are never flown)
        flown = int((got.t_end_s > 0).sum())
        seqs = np.array(list(itertools.product(range(geom.k), repeat=geom.steps)))
        assert clear[(seqs[:, :flown] == got.choice[:flown]).all(axis=1)].any(), trial
        evals += meter.evals
        found += 1
        delayed += want > 0
    assert found >= 10 and blocked >= 1 and delayed >= 5, (found, blocked, delayed)  # the draws reach every case
    assert evals > 0  # and the separation checks were counted on the work meter


def test_the_delay_bound_drops_only_what_cannot_end_within_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sequential, "_CELL_SHARE", 1e-9)
    rng = np.random.default_rng(3)
    checked = 0
    for trial in range(40):
        problem = _problem(rng, False)
        geom = Geometry.from_problem(problem)
        other_choice = np.full(geom.steps, geom.k // 2)
        other = sequential.routes_of(geom, np.stack([other_choice, other_choice], axis=1))[1]
        want, _ = _brute_force(geom, other_choice)
        if want is None or want < 1.0:
            continue
        over, = sequential.plan_many(geom, [0], [[other]], 10**5, np.random.default_rng(0), max_delay=[want + 1.0])
        under, = sequential.plan_many(geom, [0], [[other]], 10**5, np.random.default_rng(0), max_delay=[want - 1.0])
        assert over is not None and over.delay_m == pytest.approx(want, abs=1e-6), trial
        assert under is None, trial
        checked += 1
    assert checked >= 5
