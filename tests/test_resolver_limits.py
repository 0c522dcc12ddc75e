"""Per-UAV speed limits (``UavState.max_speed_mps``, issue 6): a plan never flies a UAV faster than its limit.

Plans are refereed by ``tests/resolver_check.py`` (which imports nothing from ``gcs`` and reads
the limits from the scenario's TOML itself), and the limit is also checked directly on the
plan's JSON.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from resolver_check import check_plan

from gcs.resolver import ALGORITHMS, Problem, ResolverParams, UavState, make_resolver, parse_scenario
from gcs.resolver.aco import simulate
from gcs.resolver.kinematics import Geometry, State, advance, candidate_positions
from gcs.resolver.sequential import sequential_plans
from sitl_fixtures.resolve_scenarios import KINDS, generate

ROOT = Path(__file__).resolve().parent.parent
TABLE1 = ROOT / "sitl_fixtures" / "scenarios" / "seed_table1_resolve.toml"


def _with_limits(text: str, limits: dict[str, float]) -> str:
    """A scenario's TOML with ``max_speed_mps`` added to the [[uav]] tables named in ``limits``."""
    out, uav = [], None
    for line in text.splitlines():
        out.append(line)
        if line.startswith("id = "):
            uav = line.split("=", 1)[1].strip().strip('"')
        if line.startswith("speed_mps = ") and uav in limits:
            out.append(f"max_speed_mps = {limits[uav]!r}")
    return "\n".join(out) + "\n"


def _plan_json(problem: Problem, algorithm: str, seed: int, params: ResolverParams | None = None) -> dict[str, Any]:
    plan = make_resolver(algorithm, params).solve(problem, seed=seed)
    doc: dict[str, Any] = json.loads(json.dumps(plan.to_dict()))  # as `gcs resolve --json` would carry it
    return doc


def _assert_within_limits(problem: Problem, doc: dict[str, Any]) -> None:
    """Directly on the JSON: every flown speed of a limited UAV is at or below its limit."""
    for u, pu in zip(problem.uavs, doc["uavs"], strict=True):
        if u.max_speed_mps is not None:
            assert max(pu["speed_mps"]) <= u.max_speed_mps, (u.id, pu["speed_mps"], u.max_speed_mps)
            if u.max_speed_mps < min(problem.params.speeds_mps):  # below every option: the limit alone
                assert {v for v in pu["speed_mps"] if v > 0} <= {u.max_speed_mps}


# --- the speed options ----------------------------------------------------------------------------------------

def _state(limit: float | None) -> UavState:
    return UavState("A", (0.0, 0.0), (1000.0, 0.0), 0.0, 10.0, max_speed_mps=limit)


@pytest.mark.parametrize(("limit", "options"), [
    (None, (5.0, 10.0, 15.0)),
    (15.0, (5.0, 10.0, 15.0)),
    (40.0, (5.0, 10.0, 15.0)),
    (10.0, (5.0, 10.0)),
    (12.5, (5.0, 10.0)),
    (5.0, (5.0,)),
    (3.0, (3.0,)),  # below every option: the limit itself
])
def test_speed_options_are_the_speeds_at_or_below_the_limit(limit: float | None, options: tuple[float, ...]) -> None:
    assert _state(limit).speed_options((5.0, 10.0, 15.0)) == options


def test_speed_options_keep_the_configured_order() -> None:
    assert _state(11.0).speed_options((15.0, 5.0, 10.0)) == (5.0, 10.0)
    assert _state(np.float32(10.0)).speed_options((5.0, 10.0, 15.0)) == (5.0, 10.0)  # any real number will do


@pytest.mark.parametrize("bad", [0.0, -5.0, math.nan, math.inf, True, "10"])
def test_a_bad_limit_is_refused(bad: Any) -> None:
    with pytest.raises(ValueError, match=r"UAV 'A': max_speed_mps must be None or a finite speed > 0"):
        _state(bad)


def test_geometry_has_one_speed_row_per_uav() -> None:
    uavs = (_state(None), replace(_state(12.0), id="B"), replace(_state(3.0), id="C"), replace(_state(15.0), id="D"))
    geom = Geometry.from_problem(Problem(uavs))
    assert geom.speed_mps.shape == (4, 9)
    row = [5.0, 10.0, 15.0]
    assert geom.speed_mps.tolist() == [row * 3, [5.0, 10.0, 10.0] * 3, [3.0] * 9, row * 3]
    assert geom.top_speed_mps.tolist() == [15.0, 10.0, 3.0, 15.0]
    assert geom.uniform_speed_mps is None
    choice = np.array([[8, 8, 8, 8], [0, 4, 2, 3]])  # fastest left turn; then assorted
    assert geom.speeds(choice).tolist() == [[15.0, 10.0, 3.0, 15.0], [5.0, 10.0, 3.0, 5.0]]
    sub = geom.subset(np.array([0, 3]))  # the unlimited and the non-binding limit: one shared row again
    assert sub.uniform_speed_mps is not None and sub.uniform_speed_mps.tolist() == row * 3
    assert sub.speed_mps.shape == (2, 9) and sub.top_speed_mps.tolist() == [15.0, 15.0]
    unlimited = Geometry.from_problem(Problem((_state(None), replace(_state(15.0), id="B"))))
    assert unlimited.uniform_speed_mps is not None and unlimited.uniform_speed_mps.tolist() == row * 3


def test_the_per_uav_table_and_the_shared_row_fly_the_same() -> None:
    """The shared-row fast path (no limit binds) and the general (n, K) lookup agree exactly."""
    problem = parse_scenario(TABLE1.read_text())
    fast = Geometry.from_problem(problem)
    slow = replace(fast, uniform_speed_mps=None)
    rng = np.random.default_rng(5)
    choice = rng.integers(0, fast.k, (16, fast.steps, fast.n))
    a, b = simulate(fast, choice), simulate(slow, choice)
    for name in ("pos_m", "heading_rad", "active", "step_min_m", "vel_mps", "t_end_s"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    state = State(a.pos_m[:, 7], a.heading_rad[:, 7], a.active[:, 7])
    assert np.array_equal(candidate_positions(fast, state), candidate_positions(slow, state))
    assert np.array_equal(advance(fast, state, choice[:, 7]).speed_mps, advance(slow, state, choice[:, 7]).speed_mps)
    def never() -> bool:
        return False

    warm_fast = sequential_plans(fast, 50, np.random.default_rng(1), never, 3)
    warm_slow = sequential_plans(slow, 50, np.random.default_rng(1), never, 3)
    assert len(warm_fast) == len(warm_slow) and all(np.array_equal(x, y) for x, y in zip(warm_fast, warm_slow,
                                                                                           strict=True))


# --- plans ------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_non_binding_limits_change_nothing(algorithm: str) -> None:
    problem = parse_scenario(TABLE1.read_text())
    limited = replace(problem, uavs=tuple(replace(u, max_speed_mps=lim)
                                          for u, lim in zip(problem.uavs, (15.0, None, 100.0, 15.0), strict=True)))
    params = replace(problem.params, iterations=25)
    assert _plan_json(problem, algorithm, 4, params) == _plan_json(limited, algorithm, 4, params)


@pytest.mark.parametrize(("algorithm", "seed"), [("improved+", 0), ("improved+", 1), ("improved+", 2),
                                                 ("basic", 0), ("improved", 0)])
def test_table1_with_u3_and_u4_limited_to_10_mps_is_conflict_free(algorithm: str, seed: int) -> None:
    text = _with_limits(TABLE1.read_text(), {"U3": 10.0, "U4": 10.0})
    problem = parse_scenario(text, "table1-limited")
    assert [u.max_speed_mps for u in problem.uavs] == [None, None, 10.0, 10.0]
    doc = _plan_json(problem, algorithm, seed)
    verdict = check_plan(text, doc)
    assert not verdict.problems, verdict.problems[:5]
    assert doc["feasible"] is True and verdict.conflict_free
    _assert_within_limits(problem, doc)
    by_id = {u["id"]: u for u in doc["uavs"]}
    for uid in ("U3", "U4"):
        assert set(by_id[uid]["speed_mps"]) <= {5.0, 10.0}
        # the diagonal is 25.5 km and 20 steps at 10 m/s fly 18 km: at least 7.46 km are left
        assert by_id[uid]["delay_m"] >= 18000.0 * math.sqrt(2) - 18000.0 - 1e-6
    if algorithm == "improved+":
        assert doc["total_delay_m"] < 2 * (18000.0 * math.sqrt(2) - 18000.0) + 1000.0  # close to that floor


def test_table1_all_at_5_mps() -> None:
    """The issue's example: vehicles limited to 5 m/s never fly the seed's 10 or 15 m/s options."""
    text = _with_limits(TABLE1.read_text(), {u: 5.0 for u in ("U1", "U2", "U3", "U4")})
    problem = parse_scenario(text)
    doc = _plan_json(problem, "improved+", 0)
    verdict = check_plan(text, doc)
    assert not verdict.problems, verdict.problems[:5]
    assert doc["feasible"] is True and verdict.conflict_free
    assert {v for u in doc["uavs"] for v in u["speed_mps"]} == {5.0}


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_a_limit_below_every_option_is_the_only_speed(algorithm: str) -> None:
    text = """
[resolver]
iterations = 30

[[uav]]
id = "SLOW"
start_m = [0.0, 9000.0]
goal_m = [18000.0, 9000.0]
speed_mps = 10.0
max_speed_mps = 3.5

[[uav]]
id = "B"
start_m = [14000.0, 9000.0]
goal_m = [0.0, 9000.0]
speed_mps = 10.0
"""
    problem = parse_scenario(text)
    doc = _plan_json(problem, algorithm, 0)
    verdict = check_plan(text, doc)
    assert not verdict.problems, verdict.problems[:5]
    assert doc["feasible"] is True and verdict.conflict_free
    slow = doc["uavs"][0]
    assert set(slow["speed_mps"]) == {3.5}  # never arrives: flies every step, at its limit
    _assert_within_limits(problem, doc)


def test_alone_and_limited_it_flies_straight_at_its_limit() -> None:
    problem = Problem((UavState("A", (0.0, 0.0), (18000.0, 0.0), 0.0, 10.0, max_speed_mps=3.0),))
    plan = make_resolver("improved+").solve(problem, seed=0)
    u = plan.uavs[0]
    assert plan.feasible and u.arrived_step is None
    assert np.all(u.speed_mps == 3.0) and np.allclose(u.heading_deg, 0.0)
    assert u.delay_m == pytest.approx(18000.0 - 3.0 * 20 * 90.0)


def _random_limits(speeds: tuple[float, ...], ids: list[str], rng: np.random.Generator) -> dict[str, float]:
    """A limit for most UAVs: below every option, exactly an option, between options, or above them all."""
    lo, hi = min(speeds), max(speeds)
    limits = {}
    for uid in ids:
        case = int(rng.integers(5))
        if case == 0:
            continue
        limits[uid] = float(round([rng.uniform(0.3, 0.99) * lo, float(rng.choice(speeds)), rng.uniform(lo, hi),
                                   rng.uniform(hi, 2 * hi)][case - 1], 3))
    limits.setdefault(ids[0], float(round(0.8 * lo, 3)))
    return limits


PROPERTY_CASES = [(4000 + i, KINDS[i % len(KINDS)]) for i in range(10)]


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "kind"), PROPERTY_CASES, ids=[f"{k}-{s}" for s, k in PROPERTY_CASES])
def test_random_scenarios_with_random_limits_never_exceed_them(seed: int, kind: str) -> None:
    scn = generate(seed, kind, certify=False)  # may be unsolvable: the limit must hold in any plan
    rng = np.random.default_rng(seed)
    limits = _random_limits(scn.params.speeds_mps, [u.id for u in scn.uavs], rng)
    text = _with_limits(scn.to_toml(), limits)
    problem = parse_scenario(text, f"{kind}-{seed}")
    assert sum(u.max_speed_mps is not None for u in problem.uavs) == len(limits)
    for algorithm in ALGORITHMS:
        params = replace(problem.params, iterations=6 if algorithm == "improved+" else 4, polish_after=2,
                         local_search_rounds=4)
        doc = _plan_json(problem, algorithm, seed, params)
        verdict = check_plan(text, doc)
        assert not verdict.problems, (algorithm, verdict.problems[:5])
        assert not doc["feasible"] or verdict.conflict_free
        _assert_within_limits(problem, doc)


def test_the_referee_catches_a_speed_above_the_limit() -> None:
    text = TABLE1.read_text()
    doc = _plan_json(parse_scenario(text), "improved+", 0)
    assert not check_plan(text, doc).problems
    u3 = doc["uavs"][2]
    assert max(u3["speed_mps"]) == 15.0  # unlimited, U3 flies its 15 m/s option
    problems = check_plan(_with_limits(text, {"U3": 10.0}), doc).problems
    assert any("U3" in p and "above its limit max_speed_mps = 10.0" in p for p in problems), problems
    below = check_plan(_with_limits(text, {"U3": 4.0}), doc).problems  # below every option: 4 m/s is all it may fly
    assert any("U3" in p and "is not one of [4.0]" in p for p in below), below


def test_gcs_resolve_honours_limits_in_a_scenario_file(tmp_path: Path) -> None:
    path = tmp_path / "limited.toml"
    path.write_text(_with_limits(TABLE1.read_text(), {"U3": 10.0, "U4": 10.0}))
    out = subprocess.run([sys.executable, "-m", "adapters.cli", "resolve", str(path), "--json", "--seed", "1"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    verdict = check_plan(path.read_text(), doc)
    assert not verdict.problems, verdict.problems[:5]
    assert doc["feasible"] is True and verdict.conflict_free
    assert max(doc["uavs"][2]["speed_mps"]) <= 10.0 and max(doc["uavs"][3]["speed_mps"]) <= 10.0
