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
import statistics
import sys
import time
from collections import Counter

from gcs.resolver import ImprovedPlusACO
from sitl_fixtures.resolve_scale import antipodal_circle, dense_box

CASES = {
    "box20": lambda s: dense_box(20, 4, s),
    "box30": lambda s: dense_box(30, 5, s),
    "box40": lambda s: dense_box(40, 6, s),
    "circle24": lambda s: antipodal_circle(24),
    "circle32": lambda s: antipodal_circle(32),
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
            resolver = ImprovedPlusACO()  # (its compiled search is loaded when it is made, untimed)
            t0 = time.perf_counter()
            plan = resolver.solve(problem, seed=seed, deadline_s=d, now_s=time.perf_counter)
            times.append(time.perf_counter() - t0)
            ok += plan.feasible
            reasons[plan.stop_reason] += 1
        print(f"{kind:<10} {size:>9} {statistics.median(times):>7.3f} {max(times):>7.3f} {max(times) / d:>6.2f} "
              f"{ok:>4}/{args.seeds:<3}  {dict(reasons)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
