"""Replay cost is bounded by counted work (separation evaluations), so a replay is both exact and bounded.

A seeded conflict storm (:mod:`sitl_fixtures.storm`: fleet vehicles crossing one point again and
again, real pymavlink packets in a tlog) is replayed through :func:`adapters.runner.replay` with
small budgets: the work each cycle spends is counted (never timed) and stays within its budget,
plans cut short say ``stop_reason`` "budget" and are checked exactly all the same, and two
replays (one paced) give the same events.  The canned logs are replayed with the default
budgets and with none that binds: their events are the same.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import JsonLinesSink
from adapters.runner import replay
from gcs.config import Config, ResolutionConfig, load_config
from gcs.counters import Counters
from gcs.resolution import ResolutionHandler, fallback_separation_m
from gcs.resolver import (
    Plan,
    Problem,
    Resolver,
    make_resolver,
    plan_min_separation,
    segment_min_distance,
)
from gcs.resolver.work import WorkMeter
from sitl_fixtures.resolve_scale import scale_case
from sitl_fixtures.storm import StormParams, storm_config_toml, write_storm

STORM = StormParams(seed=3, vehicles=12, group_size=4, duration_s=90.0)  # three clusters of four, 90 s
# Small budgets, so that the storm meets them within a short log (unbounded, its solves spend up to 2.6 M
# evaluations in a cycle); each is checked below.
BUDGET = {"replay_solve_evals": 300_000, "replay_cycle_evals": 450_000, "replay_cycle_plans": 2}
# Budgets that never bind (the most the keys allow is far beyond any solve here).
UNBOUNDED = {"replay_solve_evals": 10**15, "replay_cycle_evals": 10**15, "replay_cycle_plans": 10_000}


@dataclasses.dataclass
class Replayed:
    events: list[dict[str, Any]]
    handler: ResolutionHandler
    solves: list[tuple[Problem, Plan, int | None]]  # each solve's problem (with its solver's params), plan, budget

    def plans(self) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == "plan"]

    def body(self) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] != "summary"]


def run(log: Path, config: Config, **kw: Any) -> Replayed:
    """Replay ``log`` with a :class:`ResolutionHandler` whose solves are recorded as they are made."""
    handler = ResolutionHandler(config)
    solves: list[tuple[Problem, Plan, int | None]] = []
    inner = handler._solve

    def solve(resolver: Resolver, problem: Problem, seed: int) -> Plan:
        limit = handler._work_limit_evals()
        plan = inner(resolver, problem, seed)
        params = getattr(resolver, "params", None) or problem.params  # the fallback solves for less separation
        solves.append((dataclasses.replace(problem, params=params), plan, limit))
        return plan

    handler._solve = solve  # type: ignore[method-assign]
    out = io.StringIO()
    replay(log, config, Counters(), [JsonLinesSink(out)], handler=handler, **kw)
    return Replayed([json.loads(line) for line in out.getvalue().splitlines()], handler, solves)


def with_resolution(config: Config, **keys: Any) -> Config:
    return dataclasses.replace(config, resolution=dataclasses.replace(config.resolution, **keys))


@pytest.fixture(scope="module")
def storm_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("storm") / "storm.tlog"
    write_storm(STORM, path)
    return path


@pytest.fixture(scope="module", params=["advice", "closed_loop"])
def storm(request: pytest.FixtureRequest, storm_log: Path) -> tuple[Config, Replayed]:
    config = load_config(storm_config_toml(STORM, {"command": request.param == "closed_loop", **BUDGET}))
    return config, run(storm_log, config)


def test_the_storm_is_a_storm_and_meets_its_budgets(storm: tuple[Config, Replayed]) -> None:
    config, r = storm
    res = config.resolution
    assert len(r.plans()) >= 10, "the storm asks for too few plans to test a budget"
    assert any(p["stop_reason"] == "budget" for p in r.plans()), "no solve was cut short: the budget never bound"
    assert r.handler.max_cycle_plans <= res.replay_cycle_plans
    # Counted, not timed.  A solve stops at the first check after its budget is spent (at least one colony
    # iteration runs): it may overrun by one indivisible step, a small part of a solve's budget.
    for _, plan, limit in r.solves:
        assert limit is not None and limit <= res.replay_solve_evals
        assert plan.work_evals <= limit + res.replay_solve_evals / 2, (plan.work_evals, limit)
    assert r.handler.max_cycle_work_evals <= 1.5 * res.replay_cycle_evals
    assert r.handler.work_evals == sum(plan.work_evals for _, plan, _ in r.solves)
    cycles = len({p["time"] for p in r.plans()})
    assert r.handler.work_evals <= 1.5 * res.replay_cycle_evals * cycles


def test_plans_cut_short_are_checked_exactly(storm: tuple[Config, Replayed]) -> None:
    config, r = storm
    cut = [(problem, plan) for problem, plan, _ in r.solves if plan.stop_reason == "budget"]
    assert cut
    for problem, plan in cut:
        again = plan_min_separation(problem, plan)  # independently, from the plan's path and speeds
        assert again == pytest.approx(plan.min_separation_m, abs=1e-6)
        assert plan.feasible == (plan.min_separation_m > problem.params.separation_m)
    events = r.plans()
    assert {p["stop_reason"] for p in events} >= {"budget"}
    low = fallback_separation_m(config) or config.resolver.separation_m
    for p in events:
        sep = math.inf if p["min_separation_m"] is None else p["min_separation_m"]
        assert sep > low if p["feasible"] else sep <= config.resolver.separation_m


def test_the_storm_replays_identically_on_every_run_and_at_any_speed(storm: tuple[Config, Replayed],
                                                                     storm_log: Path) -> None:
    config, first = storm
    again = run(storm_log, config)
    assert again.body() == first.body()
    paced = run(storm_log, config, speed=1e4)  # x10,000 real time: sleeps between records, same work
    assert paced.body() == first.body()
    assert again.handler.work_evals == paced.handler.work_evals == first.handler.work_evals


@pytest.mark.parametrize("command", [False, True])
def test_the_default_budgets_leave_the_canned_replays_unchanged(command: bool) -> None:
    config = with_resolution(load_config(SEED4_CONFIG.read_text()), command=command)
    assert config.resolution.replay_solve_evals == ResolutionConfig().replay_solve_evals  # the defaults
    bounded = run(SEED4_TLOG, config)
    free = run(SEED4_TLOG, with_resolution(config, **UNBOUNDED))
    assert bounded.plans(), "the canned log plans nothing"
    assert bounded.body() == free.body()
    assert not any(p["stop_reason"] == "budget" for p in bounded.plans())
    # ... and with room to spare: every solve of the canned log spends under a tenth of the default budget.
    assert max(plan.work_evals for _, plan, _ in bounded.solves) < config.resolution.replay_solve_evals / 10


def test_a_work_budget_cuts_a_solve_reproducibly() -> None:
    # a case no phase solves with zero delay (Table 1 is solved by the first warm start, too cheaply to be cut)
    problem = scale_case("tight", 17, 1)
    problem = dataclasses.replace(problem, params=dataclasses.replace(problem.params, patience=0, iterations=6))
    resolver = make_resolver("improved+")
    full = resolver.solve(problem, seed=5)
    limit = full.work_evals // 4
    a, b = (resolver.solve(problem, seed=5, work_evals=limit) for _ in range(2))
    assert a.stop_reason == b.stop_reason == "budget"
    assert a.work_evals == b.work_evals and a.to_dict() == b.to_dict()
    assert limit <= a.work_evals < full.work_evals
    assert full.stop_reason != "budget"
    roomy = resolver.solve(problem, seed=5, work_evals=2 * full.work_evals)  # a budget that does not bind ...
    assert roomy.to_dict() == full.to_dict() and roomy.work_evals == full.work_evals  # ... changes nothing


def test_the_meter_counts_only_inside_its_block() -> None:
    meter = WorkMeter(limit_evals=10)
    segment_min_distance(np.zeros(7, dtype=complex), np.ones(7, dtype=complex), np.ones(7))
    with meter.counting():
        segment_min_distance(np.zeros((2, 3), dtype=complex), np.ones((2, 3), dtype=complex), np.ones((2, 3)))
        assert meter.evals == 6 and not meter.spent()
        with WorkMeter().counting() as inner:  # nested: the innermost meter is charged
            segment_min_distance(np.zeros(5, dtype=complex), np.ones(5, dtype=complex), np.ones(5))
        segment_min_distance(np.zeros(4, dtype=complex), np.ones(4, dtype=complex), np.ones(4))
    assert (meter.evals, inner.evals) == (10, 5) and meter.spent()
