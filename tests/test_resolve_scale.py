"""The scale-case generator (issue 10), its independent referee and the stored long-run references."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gcs.resolver import make_resolver, parse_scenario, plan_min_separation
from sitl_fixtures import resolve_scale as sc

ROOT = Path(__file__).resolve().parent.parent
REFS = ROOT / "bench" / "resolver_refs"


def _pairwise_min(points: list[tuple[float, float]]) -> float:
    z = np.array([complex(*p) for p in points])
    d = np.abs(z[:, None] - z[None, :])
    return float(d[~np.eye(z.size, dtype=bool)].min())


@pytest.mark.parametrize(("kind", "size"), [("circle", 12), ("circle", 32), ("box", 20), ("live", 6), ("live", 12),
                                            ("tight", 17), ("tight", 19)])
def test_deterministic_and_round_trips_through_the_file(kind: str, size: int, tmp_path: Path) -> None:
    a, b = sc.scale_case(kind, size, 3), sc.scale_case(kind, size, 3)
    assert a == b
    assert sc.scale_case(kind, size, 4) != a
    out = tmp_path / "x.toml"
    assert sc.main(["--kind", kind, "--size", str(size), "--seed", "3", "--out", str(out)]) == 0
    parsed = parse_scenario(out.read_text(), str(out))
    assert parsed.params == a.params and parsed.intruders == a.intruders
    for u, v in zip(parsed.uavs, a.uavs, strict=True):
        assert (u.id, u.start_m, u.goal_m, u.speed_mps) == (v.id, v.start_m, v.goal_m, v.speed_mps)
        assert u.heading_rad == pytest.approx(v.heading_rad, abs=1e-12)


def test_circle() -> None:
    for size in (12, 20, 32):
        pr = sc.scale_case("circle", size, 1)
        p = pr.params
        assert len(pr.uavs) == size and not pr.intruders
        assert (p.steps, p.step_s, p.speeds_mps, p.separation_m) == (20, 90.0, (5.0, 10.0, 15.0), 1000.0)
        radius = p.horizon_s * 15.0 / (2 * 1.075)
        for u in pr.uavs:
            assert math.hypot(*u.start_m) == pytest.approx(radius, abs=0.01)
            assert u.goal_m == pytest.approx((-u.start_m[0], -u.start_m[1]), abs=0.002)  # the antipode
            straight_s = math.dist(u.start_m, u.goal_m) / 15.0
            assert p.horizon_s / straight_s == pytest.approx(1.075, abs=1e-5)  # 7.5 % slack
        assert _pairwise_min([u.start_m for u in pr.uavs]) > 1.5 * p.separation_m


def test_box() -> None:
    for size, intruders in ((20, 4), (30, 5), (40, 6)):
        pr = sc.scale_case("box", size, 0)
        p = pr.params
        assert len(pr.uavs) == size and len(pr.intruders) == intruders
        assert _pairwise_min([u.start_m for u in pr.uavs]) > 1.5 * p.separation_m
        side = 3000.0 * math.sqrt(size)
        for u in pr.uavs:
            assert all(0 <= c <= side for c in (*u.start_m, *u.goal_m))
            assert u.speed_mps in p.speeds_mps
        for x in pr.intruders:
            assert 15.0 - 1e-2 <= math.hypot(*x.velocity_mps) <= 45.0 + 1e-2  # 1..3x the UAVs' top speed
            assert min(math.dist(x.start_m, u.start_m) for u in pr.uavs) > 3 * p.separation_m


def test_live() -> None:
    for size in (6, 9, 12):
        pr = sc.scale_case("live", size, 2)
        p = pr.params
        assert (p.steps, p.step_s, p.speeds_mps, p.separation_m) == (20, 6.0, (5.0, 10.0, 15.0), 120.0)
        assert len(pr.uavs) == size and not pr.intruders
        for u in pr.uavs:
            assert math.hypot(*u.start_m) <= 2000.0 and math.hypot(*u.goal_m) <= 2000.0
            assert math.dist(u.start_m, u.goal_m) <= 0.97 * 15.0 * p.horizon_s + 1e-6
            assert u.speed_mps in (5.0, 10.0, 15.0)
        assert _pairwise_min([u.start_m for u in pr.uavs]) > 1.5 * p.separation_m


def test_tight() -> None:
    table1 = parse_scenario((ROOT / "sitl_fixtures" / "scenarios" / "seed_table1_resolve.toml").read_text(), "t1")
    for steps in (17, 18, 19):
        pr = sc.scale_case("tight", steps, 0)
        assert pr.params.steps == steps and pr.params.step_s == 90.0
        assert pr.uavs == table1.uavs
        other = sc.scale_case("tight", steps, 1)
        assert other.params.steps == steps and 4 <= len(other.uavs) <= 6
        for u in other.uavs:  # the horizon barely allows arrival at the top speed
            assert 0.93 - 1e-6 <= math.dist(u.start_m, u.goal_m) / (15.0 * other.params.horizon_s) <= 1.0 + 1e-6
    with pytest.raises(ValueError):
        sc.scale_case("tight", 20, 0)


def test_referee_agrees_with_the_resolver() -> None:
    for kind, size, seed in (("live", 6, 0), ("tight", 18, 0), ("box", 20, 1)):
        pr = sc.scale_case(kind, size, seed)
        plan = make_resolver("basic").solve(pr, seed=0, work_evals=3_000_000)  # a counted budget: the same plan on any machine
        verdict = sc.referee(pr, plan.to_dict()["uavs"])
        assert not verdict.errors
        assert verdict.min_separation_m == pytest.approx(plan_min_separation(pr, plan), abs=1e-6)
        assert verdict.total_delay_m == pytest.approx(plan.total_delay_m, abs=1e-6)
        assert verdict.feasible == plan.feasible


def test_referee_catches_a_conflict_between_samples() -> None:
    """Two UAVs over 1330 m apart at every step end, 0 m apart mid-step (head-on, passing through each other)."""
    p = sc.scale_case("tight", 18, 0).params
    from gcs.resolver import Problem, UavState

    v = 15.0
    leg = v * p.step_s
    a = UavState("A", (-leg / 2 - 10, 0.0), (40_000.0, 0.0), 0.0, v)
    b = UavState("B", (leg / 2 + 10, 0.0), (-40_000.0, 0.0), math.pi, v)
    pr = Problem((a, b), (), p)

    def fly(u: UavState, sign: float) -> dict[str, list]:
        pts = [(u.start_m[0] + sign * leg * k, 0.0) for k in range(p.steps + 1)]
        return {"path_m": pts, "speed_mps": [v] * p.steps}

    verdict = sc.referee(pr, [fly(a, 1.0), fly(b, -1.0)])
    assert not verdict.errors
    ends = [abs(fa[0] - fb[0]) for fa, fb in zip(fly(a, 1.0)["path_m"], fly(b, -1.0)["path_m"], strict=True)]
    assert min(ends) > 1000.0  # at every sample they are apart ...
    assert verdict.min_separation_m < 1e-6 and not verdict.feasible  # ... but they collide mid-step


def test_referee_catches_kinematic_faults() -> None:
    pr = sc.scale_case("live", 6, 0)
    plan = make_resolver("basic").solve(pr, seed=0, work_evals=2_000_000).to_dict()["uavs"]
    bent = json.loads(json.dumps(plan))
    bent[0]["path_m"][3][0] += 5.0  # a step that is no manoeuvre of the model
    assert sc.referee(pr, bent).errors
    fast = json.loads(json.dumps(plan))
    fast[1]["speed_mps"][0] = 12.0  # not one of the speeds
    assert sc.referee(pr, fast).errors


@pytest.mark.parametrize("path", sorted(REFS.glob("*.json")), ids=lambda q: q.stem)
def test_stored_references_recheck(path: Path) -> None:
    ref = json.loads(path.read_text())
    pr = sc.scale_case(ref["kind"], ref["size"], ref["seed"])
    assert (len(pr.uavs), len(pr.intruders)) == (ref["uavs"], ref["intruders"])
    if not ref["feasible"]:
        return
    verdict = sc.referee(pr, ref["plan"])
    assert verdict.feasible, verdict
    assert verdict.total_delay_m == pytest.approx(ref["total_delay_m"], abs=1e-6)
    assert verdict.min_separation_m == pytest.approx(ref["min_separation_m"], abs=1e-6)
    assert ref["cpu_s"] > 0 and ref["found_by"]


def test_references_exist_for_every_case() -> None:
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from bench_resolver_scale import CASES, case_id
    finally:
        sys.path.pop(0)
    assert {case_id(*c) for c in CASES} <= {q.stem for q in REFS.glob("*.json")}
