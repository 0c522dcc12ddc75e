"""Resolver benchmark: every algorithm 30 times (seeds 0..29) on the seed's Table 1 and its priority variant.

    python bench/bench_resolver.py [--runs N] [--write]

Figures per algorithm: wall-clock runtime (``time.perf_counter``, what ``gcs resolve``
reports) and CPU time (``time.process_time``: steadier on a shared machine), total
delay (sum D_i), minimum continuous separation, feasibility rate, iterations run;
the relative improvements of ``improved`` and ``improved+`` over ``basic`` beside the
seed's (time -43.9 %, delay -58.4 %, 27.8 s per improved run, ~11.8 km total delay).
Convergence curves (best objective vs iteration, mean +- one standard deviation over
the runs; a run that stopped early holds its last value) go to ``docs/img/``.
``--write`` replaces the ``## Resolver`` section of ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import datetime
import math
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from benchdoc import DOC, load, machine, write_section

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

ROOT = Path(__file__).resolve().parent.parent
IMG = ROOT / "docs" / "img"
SECTION = "## Resolver"
SCENARIOS = {"Table 1": "seed_table1_resolve.toml", "Table 1, priority (U1, U2 at 2.0)": "seed_table1_priority.toml"}
SEED_PAPER = {"time": -0.439, "delay": -0.584, "improved_s": 27.8, "basic_s": 49.6, "improved_delay_m": 11_800.0}


@dataclass(frozen=True)
class Run:
    plan: Plan
    wall_s: float
    cpu_s: float


def run_all(problem: Problem, algorithm: str, runs: int, params: ResolverParams | None = None) -> list[Run]:
    out = []
    for seed in range(runs):
        w0, c0 = time.perf_counter(), time.process_time()
        plan = make_resolver(algorithm, params).solve(problem, seed=seed)
        out.append(Run(plan, time.perf_counter() - w0, time.process_time() - c0))
        checked = plan_min_separation(problem, plan)  # the independent re-check agrees with the plan's own figure
        assert abs(checked - plan.min_separation_m) < 1e-6, (algorithm, seed, checked, plan.min_separation_m)
    return out


def spread(values: list[float], fmt: str = "{:.0f}") -> str:
    """mean +- std (min .. max)."""
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{fmt.format(statistics.mean(values))} ± {fmt.format(sd)} ({fmt.format(min(values))} .. " \
           f"{fmt.format(max(values))})"


def table(results: dict[str, list[Run]], sep_m: float) -> list[str]:
    rows = ["| algorithm | conflict-free | runtime s, wall: median; mean ± std (min .. max) | CPU s, median | "
            "total delay m: mean ± std (min .. max) | min separation m: mean ± std (min .. max) | iterations, mean |",
            "| --- | ---: | --- | ---: | --- | --- | ---: |"]
    for name, runs in results.items():
        wall = [r.wall_s for r in runs]
        rows.append(
            f"| `{name}` | {sum(r.plan.feasible for r in runs)}/{len(runs)} | "
            f"{statistics.median(wall):.2f}; {spread(wall, '{:.2f}')} | "
            f"{statistics.median([r.cpu_s for r in runs]):.2f} | {spread([r.plan.total_delay_m for r in runs])} | "
            f"{spread([r.plan.min_separation_m for r in runs])} | "
            f"{statistics.mean([r.plan.iterations_run for r in runs]):.0f} |")
    rows.append(f"\nSeparation required: > {sep_m:.0f} m at every moment (checked in continuous time).")
    return rows


def relative(results: dict[str, list[Run]]) -> list[str]:
    base = results["basic"]
    t_base = statistics.mean(r.cpu_s for r in base)
    d_base = statistics.mean(r.plan.total_delay_m for r in base)
    rows = ["| vs `basic` | CPU time (mean) | total delay (mean) |", "| --- | ---: | ---: |",
            f"| seed paper, improved vs basic | {SEED_PAPER['time']:+.1%} ({SEED_PAPER['basic_s']} s -> "
            f"{SEED_PAPER['improved_s']} s) | {SEED_PAPER['delay']:+.1%} (-> ~{SEED_PAPER['improved_delay_m'] / 1e3:.1f}"
            " km) |"]
    for name in results:
        if name == "basic":
            continue
        t = statistics.mean(r.cpu_s for r in results[name])
        d = statistics.mean(r.plan.total_delay_m for r in results[name])
        rows.append(f"| `{name}` here | {t / t_base - 1:+.1%} ({t_base:.2f} s -> {t:.2f} s) | "
                    f"{d / d_base - 1:+.1%} ({d_base / 1e3:.1f} km -> {d / 1e3:.2f} km) |")
    return rows


def per_uav(problem: Problem, results: dict[str, list[Run]], plain: dict[str, list[Run]] | None) -> list[str]:
    """Mean delay per UAV; with ``plain`` (the same algorithms without priorities) the change of total delay."""
    ids = [u.id for u in problem.uavs]
    rows = ["| algorithm | " + " | ".join(f"{i} (w {u.priority:g}), m" for i, u in zip(ids, problem.uavs, strict=True))
            + " | objective (weighted), mean | total delay vs no priority |", "| --- |" + " ---: |" * (len(ids) + 2)]
    if plain is not None:
        rows.append("| seed paper, improved | | | | | | 13.3 km, +13 % |")
    for name, runs in results.items():
        means = [statistics.mean(r.plan.uavs[i].delay_m for r in runs) for i in range(len(ids))]
        total = statistics.mean(r.plan.total_delay_m for r in runs)
        versus = "-"
        if plain is not None:
            before = statistics.mean(r.plan.total_delay_m for r in plain[name])
            versus = f"{total / 1e3:.2f} km" + (f", {total / before - 1:+.0%}" if before > 0 else "")
        rows.append(f"| `{name}` | " + " | ".join(f"{m:.0f}" for m in means)
                    + f" | {statistics.mean(r.plan.objective for r in runs):.0f} | {versus} |")
    return rows


def verdict(runs: list[Run]) -> str:
    """Issue 3's targets on Table 1, met or not."""
    checks = [(all(r.plan.feasible for r in runs), "conflict-free in every run"),
              (statistics.mean(r.plan.total_delay_m for r in runs) < 1000.0,
               "mean total delay under 1 km (BlueSky's MVP resolver leaves 1.06 km)"),
              (statistics.median(r.wall_s for r in runs) < 1.0, "median solve under 1 s (wall clock)")]
    return "issue 3's targets: " + "; ".join(f"{what}: {'met' if ok else 'MISSED'}" for ok, what in checks) + "."


def full_budget(problem: Problem, runs: int) -> list[str]:
    """Every algorithm for the whole C_max = 200 iterations (patience 0), as the seed times its runs."""
    params = replace(problem.params, patience=0)
    rows = ["| algorithm | CPU s per run: mean ± std (min .. max) | ms per iteration | total delay m, mean |"
            " time vs `basic` | delay vs `basic` |", "| --- | --- | ---: | ---: | ---: | ---: |",
            f"| seed paper (basic -> improved) | {SEED_PAPER['basic_s']} -> {SEED_PAPER['improved_s']} | | "
            f"~28.4 km -> ~11.8 km | {SEED_PAPER['time']:+.1%} | {SEED_PAPER['delay']:+.1%} |"]
    base: tuple[float, float] | None = None
    for name in ALGORITHMS:
        res = run_all(problem, name, runs, params)
        cpu = [r.cpu_s for r in res]
        per_it = statistics.mean(r.cpu_s / r.plan.iterations_run for r in res) * 1e3
        delay = statistics.mean(r.plan.total_delay_m for r in res)
        base = base or (statistics.mean(cpu), delay)
        vs_d = f"{delay / base[1] - 1:+.1%}" if base[1] > 0 else "-"
        rows.append(f"| `{name}` | {spread(cpu, '{:.2f}')} | {per_it:.1f} | {delay:.0f} | "
                    f"{statistics.mean(cpu) / base[0] - 1:+.1%} | {vs_d} |")
    rows.append("\n`improved+` still stops at the first zero-delay conflict-free plan (nothing can beat it); "
                "the others run all 200 iterations.")
    return rows


def _towards(start: tuple[float, float], goal: tuple[float, float]) -> float:
    return math.atan2(goal[1] - start[1], goal[0] - start[0])


def circle(n: int, radius_m: float = 9000.0) -> Problem:
    """n UAVs evenly on a circle, each bound for the opposite point: all meet at the centre together."""
    uavs = []
    for i in range(n):
        c, s = math.cos(2 * math.pi * i / n), math.sin(2 * math.pi * i / n)
        start, goal = (9000 + radius_m * c, 9000 + radius_m * s), (9000 - radius_m * c, 9000 - radius_m * s)
        uavs.append(UavState(f"C{i}", start, goal, _towards(start, goal), 10.0))
    return Problem(tuple(uavs))


def random_traffic(n: int, seed: int, box_m: float) -> Problem:
    """n UAVs with random starts (>= 2.5 km apart) and goals 8-24 km away in a box."""
    rng = np.random.default_rng(seed)
    uavs: list[UavState] = []
    while len(uavs) < n:
        start, goal = (float(rng.uniform(0, box_m)), float(rng.uniform(0, box_m))), \
            (float(rng.uniform(0, box_m)), float(rng.uniform(0, box_m)))
        if 8000 <= math.dist(start, goal) <= 24000 and all(math.dist(start, u.start_m) >= 2500 for u in uavs):
            uavs.append(UavState(f"R{len(uavs)}", start, goal, _towards(start, goal), 10.0))
    return Problem(tuple(uavs))


def harder(runs: int) -> list[str]:
    """improved+ on geometries beyond Table 1."""
    table1 = parse_scenario((ROOT / "sitl_fixtures" / "scenarios" / SCENARIOS["Table 1"]).read_text())
    intruders = (Intruder("X1", (0.0, 3000.0), (12.0, 6.0)), Intruder("X2", (18000.0, 12000.0), (-14.0, -2.0)))
    cases = [("Table 1 + 2 intruders crossing", Problem(table1.uavs, intruders, table1.params))]
    cases += [(f"circle of {n}, antipodal goals, 18 km", circle(n)) for n in (6, 8, 10, 12)]
    cases += [(f"random {n} in {box // 1000} km box (seed {s})", random_traffic(n, s, box))
              for n, s, box in ((10, 100, 20000), (16, 7, 30000), (20, 8, 30000))]
    rows = ["| geometry | UAVs | flying on: min sep m | conflict-free | CPU s, median (max) | total delay m, mean "
            "(max) | min separation m, min |", "| --- | ---: | ---: | ---: | --- | --- | ---: |"]
    for title, problem in cases:
        res = run_all(problem, "improved+", runs)
        cpu, delay = [r.cpu_s for r in res], [r.plan.total_delay_m for r in res]
        rows.append(f"| {title} | {len(problem.uavs)} | {flying_on_min_separation(problem):.0f} | "
                    f"{sum(r.plan.feasible for r in res)}/{runs} | {statistics.median(cpu):.2f} ({max(cpu):.2f}) | "
                    f"{statistics.mean(delay):.0f} ({max(delay):.0f}) | "
                    f"{min(r.plan.min_separation_m for r in res):.1f} |")
    return rows


def generated(per_kind: int) -> list[str]:
    """improved+ on scenarios from sitl_fixtures.resolve_scenarios: certified (a witness exists) and uncertified."""
    from sitl_fixtures.resolve_scenarios import KINDS, generate, unsolvable

    rows = ["| kind | scenarios | UAVs | intruders | conflict-free | total delay m, mean (witness's mean) | "
            "CPU s, median (max) | without the beam search (`beam_width = 0`): conflict-free | "
            "uncertified: conflict-free | CPU s, median (max) |",
            "| --- | ---: | ---: | ---: | ---: | --- | --- | ---: | ---: | --- |"]
    totals = [0, 0, 0, 0, 0]
    for kind in KINDS:
        cert = [generate(seed, kind) for seed in range(per_kind)]
        unc = [generate(seed, kind, certify=False) for seed in range(per_kind)]
        problems = [parse_scenario(s.to_toml()) for s in cert]
        res = [run_all(p, "improved+", 1)[0] for p in problems]
        ablated = sum(run_all(p, "improved+", 1, replace(p.params, beam_width=0))[0].plan.feasible for p in problems)
        res_u = [run_all(parse_scenario(s.to_toml()), "improved+", 1)[0] for s in unc]
        for s, r in zip(unc, res_u, strict=True):
            if not r.plan.feasible:  # say why, when it can be proven
                print(f"{kind} seed {s.seed} (uncertified): no conflict-free plan; "
                      f"{unsolvable(s.params, s.uavs, s.intruders) or 'not proven unsolvable'}", file=sys.stderr)
        ok, ok_u = sum(r.plan.feasible for r in res), sum(r.plan.feasible for r in res_u)
        totals = [totals[0] + ok, totals[1] + len(res), totals[2] + ok_u, totals[3] + len(res_u), totals[4] + ablated]
        cpu, cpu_u = [r.cpu_s for r in res], [r.cpu_s for r in res_u]
        n = [len(s.uavs) for s in cert]
        rows.append(f"| {kind} | {len(cert)} | {min(n)}-{max(n)} | {sum(len(s.intruders) for s in cert)} | "
                    f"{ok}/{len(res)} | {statistics.mean(r.plan.total_delay_m for r in res):.0f} "
                    f"({statistics.mean(s.witness_delay_m for s in cert):.0f}) | "
                    f"{statistics.median(cpu):.2f} ({max(cpu):.2f}) | {ablated}/{len(res)} | {ok_u}/{len(res_u)} | "
                    f"{statistics.median(cpu_u):.2f} ({max(cpu_u):.2f}) |")
    rows.append(f"| all | {totals[1]} | | | {totals[0]}/{totals[1]} | | | {totals[4]}/{totals[1]} | "
                f"{totals[2]}/{totals[3]} | |")
    return rows


def plot_convergence(results: dict[str, list[Run]], title: str, out: Path, iterations: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(1, iterations + 1)
    for name, runs in results.items():
        curves = np.array([list(r.plan.best_history) + [r.plan.best_history[-1]] * (iterations - len(r.plan.best_history))
                           for r in runs]) / 1e3
        mean, sd = curves.mean(axis=0), curves.std(axis=0)
        ax.plot(x, mean, label=f"{name} (mean of {len(runs)})")
        ax.fill_between(x, np.maximum(mean - sd, 0), mean + sd, alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("best objective so far, sum w_i D_i [km]")
    ax.set_xscale("log")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--harder-runs", type=int, default=5)
    parser.add_argument("--per-kind", type=int, default=20, help="generated scenarios per kind (and as many uncertified)")
    parser.add_argument("--write", action="store_true", help=f"update the '{SECTION}' section of {DOC} and the PNGs")
    args = parser.parse_args()
    load_before = load()
    lines = [SECTION, "",
             f"`python bench/bench_resolver.py --runs {args.runs} --harder-runs {args.harder_runs} "
             f"--per-kind {args.per_kind}"
             f"{' --write' if args.write else ''}`, "
             f"{datetime.date.today().isoformat()}, {machine('numpy')}; seeds 0..{args.runs - 1} per algorithm, "
             "the scenario's parameters (the seed's: M = 80 ants, rho = 0.3, Q = 100, C_max = 200, 20 steps of 90 s, "
             "yaw 30 deg, speeds 5/10/15 m/s, separation 1 km) and our defaults for the rest (docs/resolver.md).", ""]
    plain: dict[str, list[Run]] | None = None
    targets = ""
    for (title, file), tag in zip(SCENARIOS.items(), ("table1", "priority"), strict=True):
        problem = parse_scenario((ROOT / "sitl_fixtures" / "scenarios" / file).read_text(), file)
        results = {name: run_all(problem, name, args.runs) for name in ALGORITHMS}
        png = IMG / f"resolver_convergence_{tag}.png"
        lines += [f"### {title} (`sitl_fixtures/scenarios/{file}`)", "",
                  f"Flying on (no resolution, Fig. 5): minimum separation {flying_on_min_separation(problem):.0f} m.",
                  "", *table(results, problem.params.separation_m), ""]
        if plain is None:
            targets = verdict(results["improved+"])
            lines += [*relative(results), "", "Full C_max runs (no early stop), same seeds:", "",
                      *full_budget(problem, args.runs), ""]
        lines += [*per_uav(problem, results, plain), "", f"![convergence, {title}](img/{png.name})", ""]
        plain = results
        if args.write:
            IMG.mkdir(parents=True, exist_ok=True)
            plot_convergence(results, f"{title}: best objective per iteration, mean ± 1 std", png,
                             problem.params.iterations)
        print("\n".join(lines[-12:]), file=sys.stderr, flush=True)
    lines += ["Reading the Table 1 figures:", "",
              "* `improved` (the seed's algorithm, as we read it) cuts the delay against `basic` by about a third, "
              "where the seed reports 58 %. It does not save time here. Per iteration both cost the same (the "
              "angle information is a few array operations). With early stopping, `improved` runs longer because "
              "it keeps finding better plans, where `basic` stalls. The seed's time saving is not reproduced.",
              "* `improved+` (ours: a prioritised beam-search warm start, the progress heuristic and a local search "
              f"with single-UAV re-planning, docs/resolver.md): {targets} On Table 1 the warm start alone is a "
              "zero-delay conflict-free plan, so the colony stops after its first iteration.",
              "* Every plan's minimum separation is re-checked by `plan_min_separation`, which re-derives the "
              "segments from the plan's points and speeds.", ""]
    lines += ["### Harder geometries (`improved+`, default parameters, "
              f"seeds 0..{args.harder_runs - 1})", "", *harder(args.harder_runs), ""]
    lines += ["### Generated geometries (`improved+`, `gcs resolve`'s defaults: seed 0, no deadline)", "",
              "`sitl_fixtures/resolve_scenarios.py`, seeds 0.."
              f"{args.per_kind - 1} of every kind: each scenario draws its own `[resolver]` parameters (step 10-120 s, "
              "separation 100-2000 m, 1-4 speeds, yaw 15-45 deg, 8-30 steps), and by chance headings away from the "
              "goals, priorities, goals beyond reach and intruders up to 3x the top speed. *Certified*: kept only "
              "when the generator's own prioritised beam search (independent code) finds a conflict-free witness, "
              "so each is solvable. *Uncertified*: the first draw of the same seed that the generator cannot prove "
              "unsolvable (an exact joint first-step test, exhaustive escape from the intruders), no witness sought: these "
              "may be unsolvable. Every plan's separation is re-checked by `plan_min_separation`.", "",
              *generated(args.per_kind), ""]
    lines += [f"Load average {load_before} before, {load()} after (the machine is shared with other jobs: wall "
              "times are upper bounds; CPU time is the steadier figure and the one the relative time uses).", ""]
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_section(SECTION, text)
        print(f"updated {DOC}", file=sys.stderr)


if __name__ == "__main__":
    main()
