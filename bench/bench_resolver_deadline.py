"""Punctuality of ``improved+`` under a wall-clock deadline (issue 10): runtime p50 / max over seeds.

    python bench/bench_resolver_deadline.py [--deadline-s 1.0] [--seeds 5] [--kinds box20,box30,...]

Cases (seeded, built here): dense boxes of 20, 30 and 40 UAVs with random starts and goals in a
square sized so that they conflict, and 4-6 intruders at 1-3x the top UAV speed; circles of 24
and 32 UAVs bound for the antipodes, the horizon 7.5 % longer than the diameter at top speed.
Every solve is ``ImprovedPlusACO().solve(problem, seed=s, deadline_s=D, now_s=time.perf_counter)``,
timed with ``time.perf_counter`` around the call.  Prints one row per case to stdout: runtime
p50 and max (and max / D), how many seeds found a conflict-free plan, and the stop reasons.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections import Counter

import numpy as np

from gcs.resolver import ImprovedPlusACO, Intruder, Problem, ResolverParams, UavState


def dense_box(n: int, intruders: int, seed: int) -> Problem:
    """``n`` UAVs with random starts and goals in a square of about 1.6 separations per UAV, ``intruders``
    crossing it at 1-3x the top UAV speed (Table 1's parameters otherwise)."""
    rng = np.random.default_rng([seed, n, intruders])
    params = ResolverParams()
    side_m = 16000.0 + 400.0 * n
    pts: list[complex] = []
    while len(pts) < 2 * n:  # starts (and goals) 1.5 separations apart, each trip within 0.9 of the reach
        p = complex(*rng.uniform(0.0, side_m, 2))
        if all(abs(p - q) > 1.5 * params.separation_m for q in pts[(len(pts) // n) * n:]):
            pts.append(p)
    reach_m = 0.9 * params.horizon_s * max(params.speeds_mps)
    uavs = []
    for i in range(n):
        s, g = pts[i], pts[n + i]
        if abs(g - s) > reach_m:
            g = s + (g - s) / abs(g - s) * reach_m
        uavs.append(UavState(f"U{i}", (s.real, s.imag), (g.real, g.imag), math.atan2(g.imag - s.imag, g.real - s.real),
                             10.0))
    centre = complex(side_m / 2, side_m / 2)
    xs = []
    for j in range(intruders):
        ang = rng.uniform(0, 2 * math.pi)
        speed = rng.uniform(1.0, 3.0) * max(params.speeds_mps)
        start = centre + 0.75 * side_m * np.exp(1j * ang) + complex(*rng.normal(0, 2000.0, 2))
        aim = centre + complex(*rng.normal(0, side_m / 6, 2))
        v = (aim - start) / abs(aim - start) * speed
        xs.append(Intruder(f"X{j}", (start.real, start.imag), (v.real, v.imag)))
    return Problem(tuple(uavs), tuple(xs), params)


def circle(n: int, slack: float = 0.075) -> Problem:
    """``n`` UAVs evenly on a circle bound for the antipodes; the horizon at top speed is ``1 + slack`` diameters."""
    params = ResolverParams()
    top = max(params.speeds_mps)
    radius_m = max(params.horizon_s * top / (2 * (1 + slack)), 1.2 * n * params.separation_m / math.pi)
    params = ResolverParams(step_s=2 * radius_m * (1 + slack) / (top * params.steps))
    uavs = []
    for i in range(n):
        a = 2 * math.pi * i / n
        s, g = radius_m * np.exp(1j * a), -radius_m * np.exp(1j * a)
        uavs.append(UavState(f"U{i}", (s.real, s.imag), (g.real, g.imag), a + math.pi, top))
    return Problem(tuple(uavs), (), params)


CASES = {
    "box20": lambda s: dense_box(20, 4, s),
    "box30": lambda s: dense_box(30, 5, s),
    "box40": lambda s: dense_box(40, 6, s),
    "circle24": lambda s: circle(24),
    "circle32": lambda s: circle(32),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--deadline-s", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--kinds", default=",".join(CASES))
    args = ap.parse_args(argv)
    d = args.deadline_s
    print(f"improved+, deadline {d:g} s, seeds 0..{args.seeds - 1} (wall clock, time.perf_counter around solve)")
    print(f"{'case':<10} {'UAVs+intr':>9} {'p50 s':>7} {'max s':>7} {'max/D':>6} {'feasible':>8}  stop reasons")
    for kind in args.kinds.split(","):
        times, ok, reasons, size = [], 0, Counter[str](), ""
        for seed in range(args.seeds):
            problem = CASES[kind](seed)
            size = f"{len(problem.uavs)}+{len(problem.intruders)}"
            t0 = time.perf_counter()
            plan = ImprovedPlusACO().solve(problem, seed=seed, deadline_s=d, now_s=time.perf_counter)
            times.append(time.perf_counter() - t0)
            ok += plan.feasible
            reasons[plan.stop_reason] += 1
        print(f"{kind:<10} {size:>9} {statistics.median(times):>7.3f} {max(times):>7.3f} {max(times) / d:>6.2f} "
              f"{ok:>4}/{args.seeds:<3}  {dict(reasons)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
