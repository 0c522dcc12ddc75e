"""Geometries nobody tuned on: generated scenarios, resolved as ``gcs resolve`` does, refereed independently.

The scenarios come from ``sitl_fixtures.resolve_scenarios`` (seeded; every kind; each with
a conflict-free witness found by that module's own beam search, so each is solvable).  The
plans are refereed by ``tests/resolver_check.py``, which imports nothing from ``gcs``.
"""

from __future__ import annotations

import functools
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from resolver_check import check_plan

from adapters.resolve_cli import DEFAULT_ALGORITHM, plan_to_json
from gcs.resolver import make_resolver, parse_scenario
from sitl_fixtures.resolve_scenarios import KINDS, ResolveScenario, Uav, generate, unsolvable

ROOT = Path(__file__).resolve().parent.parent
CASES = [(1000 + i, KINDS[i % len(KINDS)]) for i in range(40)]


@functools.cache
def _scenario(seed: int, kind: str) -> ResolveScenario:
    return generate(seed, kind)


def _witness_plan(scn: ResolveScenario) -> dict[str, Any]:
    assert scn.witness is not None
    return {"uavs": [w.to_dict(u.id) for w, u in zip(scn.witness, scn.uavs, strict=True)]}


def _resolve_like_the_cli(text: str, seed: int = 0) -> dict[str, Any]:
    """What ``gcs resolve X.toml --json --seed N`` computes, through the public API."""
    problem = parse_scenario(text, "generated.toml")
    t0 = time.perf_counter()
    plan = make_resolver(DEFAULT_ALGORITHM).solve(problem, seed=seed, now_s=time.perf_counter)
    return plan_to_json(plan, time.perf_counter() - t0)


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "kind"), CASES, ids=[f"{k}-{s}" for s, k in CASES])
def test_generated_scenario_is_resolved_conflict_free(seed: int, kind: str) -> None:
    scn = _scenario(seed, kind)
    text = scn.to_toml()
    witness = check_plan(text, _witness_plan(scn))
    assert not witness.problems and witness.conflict_free  # solvable, and the referee accepts a valid plan
    doc = _resolve_like_the_cli(text)
    verdict = check_plan(text, doc)
    assert not verdict.problems, verdict.problems[:5]
    assert doc["feasible"] is True, f"min separation {doc['min_separation_m']} (needs > {scn.params.separation_m})"
    assert verdict.conflict_free
    assert verdict.sampled_min_separation_m > scn.params.separation_m


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "kind", "flags"), [
    (2001, "mixed", ["--seed", "3"]),
    (2002, "intruders", ["--deadline-s", "30"]),
    (2003, "circle", []),
    (2004, "capture", ["--seed", "11", "--deadline-s", "60"]),
])
def test_generated_scenario_through_the_gcs_command(tmp_path: Path, seed: int, kind: str, flags: list[str]) -> None:
    scn = generate(seed, kind)
    path = tmp_path / f"{kind}.toml"
    path.write_text(scn.to_toml())
    out = subprocess.run([sys.executable, "-m", "adapters.cli", "resolve", str(path), "--json", *flags],
                         capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    verdict = check_plan(path.read_text(), doc)
    assert not verdict.problems, verdict.problems[:5]
    assert doc["feasible"] is True and verdict.conflict_free
    assert doc["seed"] == (int(flags[flags.index("--seed") + 1]) if "--seed" in flags else 0)


def test_generator_is_seeded_and_its_cli_writes_the_file(tmp_path: Path) -> None:
    assert generate(5, "crossing").to_toml() == generate(5, "crossing").to_toml()
    assert generate(5, "crossing").to_toml() != generate(6, "crossing").to_toml()
    out = tmp_path / "s.toml"
    run = subprocess.run([sys.executable, "-m", "sitl_fixtures.resolve_scenarios", "--seed", "5", "--kind", "crossing",
                          "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr
    assert out.read_text() == generate(5, "crossing").to_toml()
    parse_scenario(out.read_text(), str(out))  # a valid gcs resolve file


def test_generator_covers_what_it_promises() -> None:
    """Across the scenarios above: the parameter ranges, and every feature the module's docstring lists."""
    drawn = [_scenario(seed, kind) for seed, kind in CASES]
    seen: dict[str, bool] = dict.fromkeys(
        ["turned away", "priority", "unreachable", "capture", "intruder", "fast intruder", "one speed", "12 UAVs"], False)
    for scn in drawn:
        p = scn.params
        assert 10 <= p.step_s <= 120 and 100 <= p.separation_m <= 2000 and 15 <= p.yaw_deg <= 45
        assert 8 <= p.steps <= 30 and 1 <= len(p.speeds_mps) <= 4
        assert 2 <= len(scn.uavs) <= (20 if scn.kind == "box" else 12)
        assert len(scn.intruders) <= 4
        reach = max(p.speeds_mps) * p.steps * p.step_s
        for u in scn.uavs:
            to_goal = math.degrees(math.atan2(u.goal_m[1] - u.start_m[1], u.goal_m[0] - u.start_m[0]))
            seen["turned away"] |= abs((u.heading_deg - to_goal + 180) % 360 - 180) > 2 * p.yaw_deg
            seen["priority"] |= u.priority != 1.0
            dist = math.dist(u.start_m, u.goal_m)
            seen["unreachable"] |= dist > reach
            seen["capture"] |= dist <= max(p.speeds_mps) * p.step_s
        for x in scn.intruders:
            seen["intruder"] = True
            seen["fast intruder"] |= math.hypot(*x.velocity_mps) > 2 * max(p.speeds_mps)
        seen["one speed"] |= len(p.speeds_mps) == 1
        seen["12 UAVs"] |= len(scn.uavs) >= 10
        # nobody starts inside the separation of another
        starts = np.array([u.start_m for u in scn.uavs] + [x.start_m for x in scn.intruders])
        gaps = np.hypot(*(starts[:, None] - starts[None, :]).transpose(2, 0, 1))
        assert gaps[np.triu_indices(len(scn.uavs), 1)].min() > p.separation_m
    assert all(seen.values()), [k for k, v in seen.items() if not v]


def test_uncertified_draws_are_not_provably_unsolvable() -> None:
    for seed in range(6):
        scn = generate(seed, KINDS[seed], certify=False)
        assert scn.witness is None and "no witness sought" in scn.to_toml()
        assert unsolvable(scn.params, scn.uavs, scn.intruders) is None


def test_unsolvable_proves_a_lost_first_step() -> None:
    scn = generate(3, "crossing")
    a, b = scn.uavs[:2]
    # b on a's nose, head-on, both at top speed: no first-step manoeuvre pair can part them
    nose = (a.start_m[0] + 1.01 * scn.params.separation_m * math.cos(math.radians(a.heading_deg)),
            a.start_m[1] + 1.01 * scn.params.separation_m * math.sin(math.radians(a.heading_deg)))
    b = Uav(b.id, nose, b.goal_m, b.speed_mps, a.heading_deg + 180.0)
    why = unsolvable(scn.params, (a, b), ())
    assert why is not None and "first step" in why
    assert unsolvable(scn.params, scn.uavs, scn.intruders) is None


# --- the referee must be able to fail -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def solved() -> tuple[str, dict[str, Any]]:
    scn = generate(7, "crossing")
    text = scn.to_toml()
    return text, _resolve_like_the_cli(text)


def _corrupt(doc: dict[str, Any], uav: int, key: str, index: int, value: Any) -> dict[str, Any]:
    bad = json.loads(json.dumps(doc))
    bad["uavs"][uav][key][index] = value
    return bad


def test_referee_accepts_the_plan_and_agrees_with_it(solved: tuple[str, dict[str, Any]]) -> None:
    text, doc = solved
    v = check_plan(text, doc)
    assert not v.problems and v.conflict_free
    assert v.min_separation_m == pytest.approx(doc["min_separation_m"])
    assert v.total_delay_m == pytest.approx(doc["total_delay_m"])


def test_referee_catches_broken_plans(solved: tuple[str, dict[str, Any]]) -> None:
    text, doc = solved
    heading = doc["uavs"][0]["heading_deg"][0]
    speeds = check_plan(text, doc)  # baseline: valid
    assert not speeds.problems
    p1 = doc["uavs"][0]["path_m"][1]
    cases = {
        "moved point": _corrupt(doc, 0, "path_m", 1, [p1[0] + 1.0, p1[1]]),
        "odd turn": _corrupt(doc, 0, "heading_deg", 0, heading + 1.0),
        "speed not in the set": _corrupt(doc, 0, "speed_mps", 0, doc["uavs"][0]["speed_mps"][0] + 0.5),
    }
    for what, bad in cases.items():
        assert check_plan(text, bad).problems, what
    lying = json.loads(json.dumps(doc))
    lying["min_separation_m"] += 10.0
    lying["total_delay_m"] += 10.0
    problems = check_plan(text, lying).problems
    assert any("min_separation_m" in p for p in problems) and any("total_delay_m" in p for p in problems)


def test_referee_sees_a_conflict(solved: tuple[str, dict[str, Any]]) -> None:
    text, doc = solved
    # put UAV 2 on UAV 1's route: the same points, speeds and headings
    clash = json.loads(json.dumps(doc))
    clash["uavs"][1].update({k: doc["uavs"][0][k] for k in ("path_m", "speed_mps", "heading_deg")})
    v = check_plan(text, clash)
    assert v.min_separation_m == 0.0 and not v.conflict_free
