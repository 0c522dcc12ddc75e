"""``gcs resolve SCENARIO.toml``: run the ant-colony resolver on a scenario file.

    gcs resolve SCENARIO.toml [--algorithm improved+|improved|basic] [--seed N]
                [--deadline-s S] [--json] [--plot OUT.png]

Reads the file (the parser in :mod:`gcs.resolver.scenario` is pure), solves with the
wall clock injected as ``time.perf_counter``, and prints a short table, or with
``--json`` one object.  Exit status: 0 with a conflict-free plan, 1 when no
conflict-free plan was found (the best-effort plan is still printed, ``feasible:
false``), 2 on a bad scenario or command line.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from gcs.errors import GcsError, ScenarioError
from gcs.resolver import ALGORITHMS, Plan, Problem, make_resolver, parse_scenario

_log = logging.getLogger("gcs.resolve")
DEFAULT_ALGORITHM = "improved+"


def add_resolve_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``resolve`` on the ``gcs`` command's subparsers."""
    p = subparsers.add_parser(
        "resolve", help="plan conflict-free routes for a scenario file (ant colony)",
        description="Resolve a multi-UAV conflict with the seed's ant colony: 9 manoeuvres per step (heading "
        "-yaw/0/+yaw x low/medium/high speed), continuous separation, minimum total delay.  Scenario: local "
        "metres (x east, y north), headings in degrees counter-clockwise from +x (east).")
    p.add_argument("scenario", metavar="SCENARIO.toml", help="scenario file ([resolver], [[uav]], [[intruder]])")
    p.add_argument("--algorithm", choices=list(ALGORITHMS), default=DEFAULT_ALGORITHM,
                   help=f"improved+ (ours, default), improved (the seed's) or basic (default {DEFAULT_ALGORITHM})")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same plan; default 0)")
    p.add_argument("--deadline-s", type=_positive, default=None, metavar="S",
                   help="time budget: return the best plan found after S seconds")
    p.add_argument("--json", action="store_true", help="print the plan as one JSON object")
    p.add_argument("--plot", metavar="OUT.png", help="draw the paths and separation circles to OUT.png")
    p.add_argument("--log-level", default=os.environ.get("GCS_LOG_LEVEL", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level (default INFO)")


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def plan_to_json(plan: Plan, runtime_s: float) -> dict[str, Any]:
    """The ``--json`` object: the plan's JSON form with the solve's wall time."""
    out = plan.to_dict()
    out["runtime_s"] = runtime_s
    return out


def _table(problem: Problem, plan: Plan, runtime_s: float) -> str:
    sep = problem.params.separation_m
    lines = [
        f"{plan.algorithm}, seed {plan.seed}: {'conflict-free' if plan.feasible else 'NOT CONFLICT-FREE (best effort)'}"
        f" after {plan.iterations_run} iterations ({plan.stop_reason}), {runtime_s:.2f} s",
        f"total delay {plan.total_delay_m:.0f} m, objective {plan.objective:.0f}, "
        f"min separation {plan.min_separation_m:.0f} m (needs > {sep:.0f} m)",
        f"{'id':<10} {'priority':>8} {'delay_m':>9} {'arrives':>8}",
    ]
    for u, state in zip(plan.uavs, problem.uavs, strict=True):
        arrives = "-" if u.arrived_step is None else f"step {u.arrived_step}"
        lines.append(f"{u.id:<10} {state.priority:>8.2f} {u.delay_m:>9.0f} {arrives:>8}")
    return "\n".join(lines) + "\n"


def plot_plan(problem: Problem, plan: Plan, out: str | Path) -> None:
    """Draw the planned paths, intruder tracks and a circle of half the separation at every step point.

    Two circles that overlap belong to two aircraft closer than the separation at that instant.
    """
    try:
        import matplotlib
    except ImportError:
        raise GcsError(f"plotting to {out}", "matplotlib is not installed: pip install -e '.[plot]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle

    params = problem.params
    fig, ax = plt.subplots(figsize=(7, 7))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (u, state) in enumerate(zip(plan.uavs, problem.uavs, strict=True)):
        c = colours[i % len(colours)]
        ax.plot(u.path_m[:, 0], u.path_m[:, 1], "-o", ms=2.5, color=c, label=f"{u.id} (delay {u.delay_m:.0f} m)")
        ax.plot(*state.goal_m, "x", ms=9, color=c)
        for p in u.path_m[:None if u.arrived_step is None else u.arrived_step + 2]:
            ax.add_patch(Circle((float(p[0]), float(p[1])), params.separation_m / 2, color=c, alpha=0.06, lw=0))
    t = np.arange(params.steps + 1) * params.step_s
    for x in problem.intruders:
        turns = [lt for lt, _ in x.legs if lt < t[-1]]  # along its legs, if it has any
        track = np.array([x.position_at(float(tk)) for tk in sorted({*t.tolist(), *turns})])
        ax.plot(track[:, 0], track[:, 1], "--", color="k", lw=1, label=f"{x.id} (intruder)")
        for p in track:
            ax.add_patch(Circle((float(p[0]), float(p[1])), params.separation_m / 2, color="k", alpha=0.05, lw=0))
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    status = "conflict-free" if plan.feasible else "NOT conflict-free"
    ax.set_title(f"{plan.algorithm}, seed {plan.seed}: {status}, total delay {plan.total_delay_m:.0f} m, "
                 f"min sep {plan.min_separation_m:.0f} m", fontsize=9)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def run_resolve(args: argparse.Namespace) -> int:
    """Run ``gcs resolve``; returns the exit status."""
    path = Path(args.scenario)
    try:
        problem = parse_scenario(path.read_text(), str(path))
    except OSError as exc:
        _log.error("loading scenario %s: cannot read it: %s", path, exc.strerror or exc)
        return 2
    except ScenarioError as exc:
        _log.error("%s", exc)
        return 2
    t0 = time.perf_counter()
    plan = make_resolver(args.algorithm).solve(problem, seed=args.seed, deadline_s=args.deadline_s,
                                               now_s=time.perf_counter)
    runtime_s = time.perf_counter() - t0
    if args.json:
        sys.stdout.write(json.dumps(plan_to_json(plan, runtime_s)) + "\n")
    else:
        sys.stdout.write(_table(problem, plan, runtime_s))
    if args.plot:
        plot_plan(problem, plan, args.plot)
    if not plan.feasible:
        _log.warning("no conflict-free plan found: printed the best-effort plan (min separation %.0f m)",
                     plan.min_separation_m)
    return 0 if plan.feasible else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gcs")
    add_resolve_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_resolve(args)


if __name__ == "__main__":
    sys.exit(main(["resolve", *sys.argv[1:]]))
