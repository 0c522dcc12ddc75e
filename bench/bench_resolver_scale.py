"""Resolver at scale (issue 10): every algorithm under the live 1 s deadline on the generated hard cases.

    python bench/bench_resolver_scale.py [--seeds 5] [--write]      # the benchmark
    python bench/bench_resolver_scale.py --build-refs [--minutes M]  # rebuild bench/resolver_refs/
    python bench/bench_resolver_scale.py --unseen [--write]          # never-tuned cases, no references

Cases (:data:`CASES`) come from :func:`sitl_fixtures.resolve_scale.scale_case`.  Each has a
long-run reference in ``bench/resolver_refs/<case>.json``: the best plan of a slow seeded search
(``improved+`` without a deadline from a few seeds, the independent prioritised beam search of
:mod:`sitl_fixtures.resolve_scenarios`, then a large-neighbourhood search that frees 1-4 UAVs
at a time, the most delayed or random ones, and re-plans them one by one by beam search
against the others' fixed tracks), re-checked by the independent referee
(:func:`sitl_fixtures.resolve_scale.referee`: exact continuous-time separation).

The benchmark runs ``basic``, ``improved`` and ``improved+`` with ``deadline_s = 1.0``
(``time.perf_counter``) at seeds 0..N-1, re-checks every plan with the referee, and reports per
case: conflict-free runs, total delay against the reference's, wall-clock runtime (median, max).
``--write`` replaces the ``## Resolver at scale`` section of ``docs/benchmarks.md``.

To measure another commit's resolver from this tree (the baseline of 2026-12-21 was taken so)::

    git archive <commit> gcs | tar -x -C /tmp/gcs_at && PYTHONPATH=/tmp/gcs_at python bench/bench_resolver_scale.py \
        --resolver-note "gcs/resolver of <commit>"
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from benchdoc import DOC, load, machine, write_section

import gcs.resolver
from gcs.resolver import ALGORITHMS, Problem, make_resolver
from sitl_fixtures import resolve_scenarios as rs
from sitl_fixtures.resolve_scale import _rs_params, _rs_traffic, _rs_uav, referee, scale_case

ROOT = Path(__file__).resolve().parent.parent
REFS = ROOT / "bench" / "resolver_refs"
SECTION = "## Resolver at scale"
DEADLINE_S = 1.0
CASES: tuple[tuple[str, int, int], ...] = (
    *(("circle", n, 0) for n in (12, 16, 24, 32)),
    *(("box", n, 0) for n in (20, 30, 40)),
    *(("live", n, s) for s in (0, 1) for n in (6, 9, 12)),
    *(("tight", n, s) for s in (0, 1) for n in (17, 18, 19)),
)
WEIGHT = {"circle": 3.0, "box": 3.0, "live": 1.0, "tight": 1.0}  # share of the reference-building time
# Cases never used to tune the resolver (issue 10's "cases that you have never seen"): other sizes and seeds.
UNSEEN: tuple[tuple[str, int, int], ...] = (
    ("circle", 14, 21), ("circle", 20, 22), ("circle", 28, 23), ("box", 25, 24), ("box", 35, 25), ("box", 40, 26),
    ("live", 7, 27), ("live", 10, 28), ("live", 12, 29), ("tight", 17, 30), ("tight", 18, 31), ("tight", 19, 32),
)
UNSEEN_SECTION = "## Resolver at scale: unseen cases"


def case_id(kind: str, size: int, seed: int) -> str:
    return f"{kind}{size}_s{seed}"


# --- the reference search ---------------------------------------------------------------------------------

Paths = list[rs.WitnessPath]


def _from_plan(plan_uavs: list[dict[str, Any]]) -> Paths:
    return [rs.WitnessPath(tuple((float(x), float(y)) for x, y in u["path_m"]), tuple(map(float, u["speed_mps"])),
                           tuple(map(float, u["heading_deg"])), u["arrived_step"], float(u["delay_m"]))
            for u in plan_uavs]


def _as_dicts(paths: Paths, problem: Problem) -> list[dict[str, Any]]:
    return [w.to_dict(u.id) for w, u in zip(paths, problem.uavs, strict=True)]


def _lns(problem: Problem, paths: Paths, rng: np.random.Generator, until_cpu_s: float, beam: int = 300) -> Paths:
    """Large-neighbourhood search: free a few UAVs, re-plan them one by one against the rest; keep improvements."""
    p = _rs_params(problem.params)
    uavs = [_rs_uav(u) for u in problem.uavs]
    intruders = [rs._intruder_track(p, _rs_traffic(x)) for x in problem.intruders]
    n = len(uavs)
    best = list(paths)
    total = sum(w.delay_m for w in best)
    while total > 1e-9 and time.process_time() < until_cpu_s:
        k = int(rng.integers(1, min(4, n) + 1))
        delayed = [i for i in range(n) if best[i].delay_m > 0]
        if delayed and rng.random() < 0.6:  # one delayed UAV and the UAVs nearest to it at some step
            i0 = int(rng.choice(delayed))
            near = sorted(range(n), key=lambda j: min(math.dist(a, b) for a, b in
                                                      zip(best[i0].path_m, best[j].path_m, strict=True)))
            free = [i0, *rng.permutation([j for j in near[1:2 * k + 1]])[:k - 1]]
        else:
            free = list(rng.permutation(n)[:k])
        free = [int(i) for i in rng.permutation(free)]
        fixed = [rs._track(best[j]) for j in range(n) if j not in free]
        trial = list(best)
        for i in free:
            one = rs._plan_one(p, uavs[i], intruders + fixed, rng, beam)
            if one is None:
                break
            trial[i] = one
            fixed.append(rs._track(one))
        else:
            new = sum(w.delay_m for w in trial)
            if new <= total + 1e-9:
                best, total = trial, new
    return best


def build_ref(kind: str, size: int, seed: int, budget_cpu_s: float) -> dict[str, Any]:
    """The long-run reference of one case: the best verified plan found within ``budget_cpu_s``."""
    problem = scale_case(kind, size, seed)
    c0 = time.process_time()
    found: list[tuple[float, str, Paths]] = []
    aco_best = math.inf
    for s in range(4):  # improved+ without a deadline, while half the budget lasts
        if s and time.process_time() - c0 > budget_cpu_s / 2:
            break
        plan = make_resolver("improved+").solve(problem, seed=1000 + s)
        if plan.feasible:
            aco_best = min(aco_best, plan.total_delay_m)
            found.append((plan.total_delay_m, f"improved+ seed {1000 + s} (no deadline)",
                          _from_plan(plan.to_dict()["uavs"])))
    rng = np.random.default_rng([seed, size, 4242])
    p = _rs_params(problem.params)
    witness = rs.find_witness(p, tuple(_rs_uav(u) for u in problem.uavs),
                              tuple(_rs_traffic(x) for x in problem.intruders), rng)
    if witness is not None:
        found.append((sum(w.delay_m for w in witness), "prioritised beam search (resolve_scenarios)", list(witness)))
    record: dict[str, Any] = {"case": case_id(kind, size, seed), "kind": kind, "size": size, "seed": seed,
                              "uavs": len(problem.uavs), "intruders": len(problem.intruders),
                              "separation_m": problem.params.separation_m, "improved_plus_long_run_delay_m":
                              None if math.isinf(aco_best) else aco_best}
    if not found:
        record.update(feasible=False, total_delay_m=None, min_separation_m=None, found_by="nothing feasible found",
                      cpu_s=round(time.process_time() - c0, 1), plan=None)
        return record
    found.sort(key=lambda f: f[0])
    start_delay, how, paths = found[0]
    paths = _lns(problem, paths, rng, c0 + budget_cpu_s)
    plan_dicts = _as_dicts(paths, problem)
    verdict = referee(problem, plan_dicts)
    assert verdict.feasible, (record["case"], verdict)
    lns_gain = start_delay - verdict.total_delay_m
    record.update(feasible=True, total_delay_m=verdict.total_delay_m, min_separation_m=verdict.min_separation_m,
                  found_by=f"{how} ({start_delay:.1f} m), then large-neighbourhood search (-{lns_gain:.1f} m)",
                  cpu_s=round(time.process_time() - c0, 1),
                  plan=[{"id": d["id"], "path_m": d["path_m"], "speed_mps": d["speed_mps"],
                         "heading_deg": d["heading_deg"]} for d in plan_dicts])
    return record


def build_refs(minutes: float, only: str | None, of: tuple[tuple[str, int, int], ...] = CASES) -> None:
    REFS.mkdir(parents=True, exist_ok=True)
    cases = [c for c in of if only is None or case_id(*c).startswith(only)]
    unit = minutes * 60.0 / sum(WEIGHT[k] for k, _, _ in cases)
    for kind, size, seed in cases:
        rec = build_ref(kind, size, seed, unit * WEIGHT[kind])
        (REFS / f"{rec['case']}.json").write_text(json.dumps(rec, indent=1) + "\n")
        print(f"{rec['case']}: {rec['total_delay_m']} m, {rec['found_by']}, {rec['cpu_s']} s CPU", file=sys.stderr)


def load_ref(kind: str, size: int, seed: int) -> dict[str, Any]:
    result: dict[str, Any] = json.loads((REFS / f"{case_id(kind, size, seed)}.json").read_text())
    return result


# --- the benchmark ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Run:
    feasible: bool  # by the referee
    delay_m: float
    wall_s: float


def run_case(problem: Problem, algorithm: str, seeds: int) -> list[Run]:
    out = []
    for seed in range(seeds):
        resolver = make_resolver(algorithm)  # (improved+'s compiled search is loaded when it is made, untimed)
        w0 = time.perf_counter()
        plan = resolver.solve(problem, seed=seed, deadline_s=DEADLINE_S, now_s=time.perf_counter)
        wall = time.perf_counter() - w0
        verdict = referee(problem, plan.to_dict(history=False)["uavs"])
        out.append(Run(verdict.feasible, verdict.total_delay_m, wall))
    return out


def row(kind: str, size: int, seed: int, ref: dict[str, Any], algorithm: str, runs: list[Run]) -> str:
    ok = [r for r in runs if r.feasible]
    ref_m = ref["total_delay_m"]
    if not ok:
        delay, ratio = "-", "-"
    else:
        delays = [r.delay_m for r in ok]
        delay = f"{statistics.mean(delays):.0f} ({max(delays):.0f})"
        if ref_m is None:
            ratio = "-"
        elif ref_m > 1e-6:
            ratio = f"{statistics.mean(delays) / ref_m:.2f} ({max(delays) / ref_m:.2f})"
        else:
            ratio = "= 0" if max(delays) <= 1e-6 else "> 0"
    walls = [r.wall_s for r in runs]
    ref_text = "none found" if ref_m is None else f"{ref_m:.0f}"
    return (f"| {kind} {size} (seed {seed}) | `{algorithm}` | {len(ok)}/{len(runs)} | {ref_text} | {delay} | {ratio} | "
            f"{statistics.median(walls):.2f} | {max(walls):.2f} |")


def resolver_code() -> str:
    """Which ``gcs/resolver`` was measured: this tree's (at which commit, with or without local changes) or another."""
    where = Path(gcs.resolver.__file__).resolve().parent
    if where != ROOT / "gcs" / "resolver":
        return f"`gcs/resolver` imported from `{where}`"
    git = ["git", "-C", str(ROOT)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run([*git, "status", "--porcelain", "gcs/resolver"], capture_output=True, text=True).stdout
    return f"`gcs/resolver` of commit {head}" + (" with uncommitted changes" if dirty.strip() else "")


def unseen(seeds: int, write: bool, section: str = UNSEEN_SECTION) -> int:
    """Every algorithm on :data:`UNSEEN`: conflict-free runs (by the referee), delay, wall time."""
    algorithms = ("improved+", "improved", "basic")
    lines = [section, "",
             f"`python bench/bench_resolver_scale.py --unseen --seeds {seeds} --write"
             + ("" if section == UNSEEN_SECTION else f" --section '{section}'") + "`, "
             f"{datetime.date.today().isoformat()}, {machine('numpy')}; `deadline_s = {DEADLINE_S}`, resolver seeds "
             f"0..{seeds - 1}; {resolver_code()}. Cases of the same kinds and sizes as the benchmark's, at seeds never "
             "used while the resolver was tuned (`UNSEEN` in the script). Their long-run references were built "
             "after the resolver was frozen (`--build-refs --unseen`, the same slow search as the benchmark's, "
             "with less time: their 'found by' and CPU are in each `bench/resolver_refs/<case>.json`).", "",
             "| case | UAVs + intruders | algorithm | conflict-free | reference delay m | total delay m, conflict-free "
             "runs: mean (max) | delay / reference: mean (max) | wall s, median | wall s, max |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    totals = {a: [0, 0, 0, 0, 0] for a in algorithms}  # conflict-free, runs, over 1.1 s, over 1.25x, with a ref
    for kind, size, seed in UNSEEN:
        problem = scale_case(kind, size, seed)
        path = REFS / f"{case_id(kind, size, seed)}.json"
        ref_m = json.loads(path.read_text())["total_delay_m"] if path.exists() else None
        for a in algorithms:
            runs = run_case(problem, a, seeds)
            ok = [r.delay_m for r in runs if r.feasible]
            walls = [r.wall_s for r in runs]
            delay = "-" if not ok else f"{statistics.mean(ok):.0f} ({max(ok):.0f})"
            if not ok or ref_m is None:
                ratio = "-"
            elif ref_m > 1e-6:
                ratio = f"{statistics.mean(ok) / ref_m:.2f} ({max(ok) / ref_m:.2f})"
            else:
                ratio = "= 0" if max(ok) <= 1e-6 else "> 0"
            ref_text = "-" if ref_m is None else f"{ref_m:.0f}"
            lines.append(f"| {kind} {size} (seed {seed}) | {len(problem.uavs)} + {len(problem.intruders)} | `{a}` | "
                         f"{len(ok)}/{len(runs)} | {ref_text} | {delay} | {ratio} | {statistics.median(walls):.2f} | "
                         f"{max(walls):.2f} |")
            print(lines[-1], file=sys.stderr)
            t = totals[a]
            t[0], t[1], t[2] = t[0] + len(ok), t[1] + len(runs), t[2] + sum(w > 1.1 * DEADLINE_S for w in walls)
            if ref_m is not None:
                t[3] += sum(d > 1.25 * ref_m + 1e-6 for d in ok)
                t[4] += len(ok)
    lines += ["", "| algorithm | conflict-free runs | runs over 1.25x reference (of the conflict-free with one) | "
              "runs over 1.1 s |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| `{a}` | {t[0]}/{t[1]} | {t[3]}/{t[4]} | {t[2]}/{t[1]} |" for a, t in totals.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    if write:
        write_section(section, text)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="resolver seeds per algorithm and case")
    parser.add_argument("--build-refs", action="store_true", help="rebuild bench/resolver_refs/ (slow)")
    parser.add_argument("--minutes", type=float, default=15.0, help="CPU minutes for all the references")
    parser.add_argument("--only", default=None, help="case ids starting with this only (e.g. circle32)")
    parser.add_argument("--write", action="store_true", help=f"update the '{SECTION}' section of {DOC}")
    parser.add_argument("--resolver-note", default=None, help="what resolver code this is (default: from git)")
    parser.add_argument("--section", default=None, help=f"the heading to write (default: '{SECTION}', with "
                        f"--unseen '{UNSEEN_SECTION}')")
    parser.add_argument("--unseen", action="store_true", help="run the never-tuned cases (no references: "
                        f"conflict-free runs, delay and runtime), '{UNSEEN_SECTION}'")
    args = parser.parse_args(argv)
    if args.build_refs:
        build_refs(args.minutes, args.only, UNSEEN if args.unseen else CASES)
        return 0
    if args.unseen:
        return unseen(args.seeds, args.write, args.section or UNSEEN_SECTION)
    args.section = args.section or SECTION
    load_before = load()
    algorithms = ("improved+", "improved", "basic")
    assert set(algorithms) == set(ALGORITHMS)
    rows: dict[str, list[str]] = {a: [] for a in algorithms}
    totals: dict[str, dict[str, float]] = {
        a: {"ok": 0, "runs": 0, "over_125": 0, "late": 0, "worst_ratio": 0.0, "max_wall": 0.0} for a in algorithms}
    for kind, size, seed in CASES:
        if args.only and not case_id(kind, size, seed).startswith(args.only):
            continue
        problem = scale_case(kind, size, seed)
        ref = load_ref(kind, size, seed)
        for a in algorithms:
            runs = run_case(problem, a, args.seeds)
            rows[a].append(row(kind, size, seed, ref, a, runs))
            print(rows[a][-1], file=sys.stderr)
            t = totals[a]
            t["ok"] += sum(r.feasible for r in runs)
            t["runs"] += len(runs)
            t["late"] += sum(r.wall_s > 1.1 * DEADLINE_S for r in runs)
            t["max_wall"] = max(t["max_wall"], max(r.wall_s for r in runs))
            ref_m = ref["total_delay_m"]
            for r in runs:
                if r.feasible and ref_m is not None:
                    over = r.delay_m > 1.25 * ref_m + 1e-6
                    t["over_125"] += over
                    if ref_m > 1e-6:
                        t["worst_ratio"] = max(t["worst_ratio"], r.delay_m / ref_m)
    header = ["| case | algorithm | conflict-free | reference delay m | total delay m, conflict-free runs: mean (max) |"
              " delay / reference: mean (max) | wall s, median | wall s, max |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines = [args.section, "",
             f"`python bench/bench_resolver_scale.py --seeds {args.seeds} --write"
             + ("" if args.section == SECTION else f" --section '{args.section}'") + "`, "
             f"{datetime.date.today().isoformat()}, {machine('numpy')}; `deadline_s = {DEADLINE_S}` "
             f"(`time.perf_counter`), resolver seeds 0..{args.seeds - 1}; {args.resolver_note or resolver_code()}; "
             "each plan re-checked by the independent "
             "referee (`sitl_fixtures.resolve_scale.referee`: kinematics and exact continuous-time separation). "
             "Cases from `sitl_fixtures/resolve_scale.py` (parameters in its docstring); each reference delay is "
             "the best verified plan of a long seeded search (`bench/resolver_refs/`, built by "
             "`python bench/bench_resolver_scale.py --build-refs`). Issue 10's targets: conflict-free 100 %, "
             "delay <= 1.25x the reference, runtime never over 1.1 s. `= 0`: the reference and every run have "
             "zero delay; `> 0`: zero-delay reference, some run has delay.", "",
             "| algorithm | conflict-free runs | runs over 1.25x reference (of the conflict-free) | worst delay / "
             "reference (reference > 0) | runs over 1.1 s | max wall s |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for a in algorithms:
        t = totals[a]
        lines.append(f"| `{a}` | {t['ok']:.0f}/{t['runs']:.0f} | {t['over_125']:.0f} | {t['worst_ratio']:.2f} | "
                     f"{t['late']:.0f}/{t['runs']:.0f} | {t['max_wall']:.2f} |")
    lines += ["", "### References", "",
              "| case | UAVs + intruders | reference delay m | its min separation m | CPU s | found by |",
              "| --- | ---: | ---: | ---: | ---: | --- |"]
    for kind, size, seed in CASES:
        if args.only and not case_id(kind, size, seed).startswith(args.only):
            continue
        ref = load_ref(kind, size, seed)
        found = "none" if ref["total_delay_m"] is None else f"{ref['total_delay_m']:.0f}"
        sep = "-" if ref["min_separation_m"] is None else f"{ref['min_separation_m']:.1f}"
        lines.append(f"| {kind} {size} (seed {seed}) | {ref['uavs']} + {ref['intruders']} | {found} | {sep} | "
                     f"{ref['cpu_s']:.0f} | {ref['found_by']} |")
    for a in algorithms:
        lines += ["", f"### `{a}`", "", *header, *rows[a]]
    lines += ["", f"Load average {load_before} before, {load()} after (the machine is shared: wall times include "
              "other jobs' interference)."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_section(args.section, text)
        print(f"updated {DOC}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
