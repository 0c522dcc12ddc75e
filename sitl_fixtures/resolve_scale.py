"""Seeded generator of the resolver's hard cases at scale (issue 10), and an independent referee of plans.

``python -m sitl_fixtures.resolve_scale --kind K --size N --seed S --out X.toml`` writes a
``gcs resolve`` scenario file; :func:`scale_case` gives the same case as a
:class:`gcs.resolver.Problem`.  Deterministic per ``(kind, size, seed)``.

Kinds (:data:`KINDS`; ``size`` is what the issue varies, :data:`SIZES` its range):

* ``circle`` (size = N UAVs, 12..32): N UAVs on a circle, each flying to its antipode, with
  7.5 % time slack.  Parameters: 20 steps x 90 s, speeds 5/10/15 m/s, yaw 30 deg,
  separation 1000 m.  Radius R = 20 x 90 s x 15 m/s / (2 x 1.075) = 12 558 m, so that the
  straight flight of 2R at the top speed takes the horizon / 1.075.  The start angles are
  evenly spaced from a seeded phase, each jittered by up to +-15 % of the spacing (seeded);
  the goal is the exact antipode.  Start heading: at the goal; current speed 15 m/s.
* ``box`` (size = N UAVs, 20..40): a dense box.  Parameters: Table 1's (20 x 90 s, 5/10/15 m/s,
  30 deg, 1000 m).  Side = 3 km x sqrt(N) (13.4 km for 20, 19.0 km for 40).  Starts uniform in
  the box, pairwise more than 1.5 separations apart; goals uniform in the box, at least a
  third of the side from the start.  Start heading at the goal, current speed drawn from
  5/10/15.  Intruders: 4 + round((N - 20) / 10) (4 for 20, 5 for 30, 6 for 40), non-cooperative
  at constant velocity, at 1..3x the UAVs' top speed (15..45 m/s, uniform), heading uniform,
  aimed to pass a uniform point of the box's central 60 % at 0.2..0.6 of the horizon; kept
  only if it starts more than 3 separations from every UAV start and every UAV alone can keep
  clear of all intruders for 4 steps (exhaustive, :func:`resolve_scenarios._escapes`).
* ``live`` (size = N UAVs, 6..12): a live-style converging fleet as the closed loop sees it.
  Parameters: 20 steps x 6 s, speeds 5/10/15 m/s, yaw 30 deg, separation 120 m.  Each UAV
  starts 400..900 m from a common centre (bearings evenly spaced from a seeded phase, jittered
  by +-30 % of the spacing), aims at a point within 60 m (sigma) of the centre and has its goal
  on that line at a route length of 0.55..0.9 x the 1800 m the top speed covers in the horizon:
  every start and goal lies within 2 km of the centre.  Current speed drawn from 5/10/15,
  heading at the goal; starts more than 1.5 separations apart.
* ``tight`` (size = steps, 17..19): tight horizons of 90 s steps (speeds 5/10/15, yaw 30 deg,
  separation 1000 m).  Seed 0 is the seed's Table 1 exactly, with ``size`` steps instead of 20
  (its diagonal UAVs need 18.9 steps at 15 m/s).  Seeds >= 1: 4..6 UAVs (4 + seed % 3) converging on a
  common centre from evenly spaced bearings (seeded phase, jitter +-20 % of the spacing), each
  passing within 300 m (sigma) of the centre, with a route the top speed flies in 0.93..1.0 of the
  horizon (uniform): the horizon barely allows arrival.  Current speed drawn from 10/15.

Every kind is redrawn (same seed stream) until the starts keep separation and flying straight
at the goals at the current speeds loses it (a conflict).  Solvability is not certified here:
``bench/resolver_refs/`` holds each benchmark case's long-run reference plan.

The referee (:func:`referee`) re-checks a plan given as plain per-UAV path points and speeds
(the ``uavs`` entries of ``gcs resolve --json``): its kinematics (each step one of the model's
manoeuvres, or the capture leg onto the goal) and the exact continuous-time minimum separation
between the piecewise-linear tracks, with :func:`resolve_scenarios.closest_approach`; it does not
use :mod:`gcs.resolver.separation`.  A UAV that has arrived has left the airspace.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs.resolver import Intruder, Problem, ResolverParams, UavState
from sitl_fixtures import resolve_scenarios as rs

KINDS = ("circle", "box", "live", "tight")
SIZES = {"circle": (12, 32), "box": (20, 40), "live": (6, 12), "tight": (17, 19)}
CIRCLE_SLACK = 0.075
TABLE1_UAVS = (("U1", (0.0, 9000.0), (18000.0, 9000.0), 10.0, 0.0),
               ("U2", (9000.0, 18000.0), (9000.0, 0.0), 10.0, -90.0),
               ("U3", (18000.0, 18000.0), (0.0, 0.0), 15.0, -135.0),
               ("U4", (18000.0, 0.0), (0.0, 18000.0), 15.0, 135.0))
_ATTEMPTS = 500


def _polar(r: float, a: float) -> complex:
    return r * complex(math.cos(a), math.sin(a))


def _params(kind: str, size: int) -> ResolverParams:
    if kind == "live":
        return ResolverParams(steps=20, step_s=6.0, speeds_mps=(5.0, 10.0, 15.0), yaw_deg=30.0, separation_m=120.0)
    steps = size if kind == "tight" else 20
    return ResolverParams(steps=steps, step_s=90.0, speeds_mps=(5.0, 10.0, 15.0), yaw_deg=30.0, separation_m=1000.0)


def _uav(i: int, s: complex, g: complex, speed: float) -> UavState:
    s, g = complex(round(s.real, 3), round(s.imag, 3)), complex(round(g.real, 3), round(g.imag, 3))
    heading = math.radians(round(math.degrees(math.atan2((g - s).imag, (g - s).real)), 6))
    return UavState(f"U{i + 1}", (s.real, s.imag), (g.real, g.imag), heading, float(speed))


def _spread(rng: np.random.Generator, n: int, jitter: float) -> list[float]:
    phase = float(rng.uniform(0, 2 * math.pi))
    return [phase + 2 * math.pi * (i + float(rng.uniform(-jitter, jitter))) / n for i in range(n)]


def _circle(rng: np.random.Generator, size: int, p: ResolverParams) -> list[UavState]:
    radius = p.horizon_s * max(p.speeds_mps) / (2 * (1 + CIRCLE_SLACK))
    return [_uav(i, _polar(radius, a), _polar(radius, a + math.pi), max(p.speeds_mps))
            for i, a in enumerate(_spread(rng, size, 0.15))]


def _box(rng: np.random.Generator, size: int, p: ResolverParams) -> tuple[list[UavState], list[Intruder]]:
    side = 3000.0 * math.sqrt(size)
    starts: list[complex] = []
    while len(starts) < size:
        s = complex(*rng.uniform(0.0, side, 2))
        if all(abs(s - o) > 1.5 * p.separation_m for o in starts):
            starts.append(s)
    uavs = []
    for i, s in enumerate(starts):
        g = complex(*rng.uniform(0.0, side, 2))
        while abs(g - s) < side / 3:
            g = complex(*rng.uniform(0.0, side, 2))
        uavs.append(_uav(i, s, g, float(rng.choice(p.speeds_mps))))
    rsp = _rs_params(p)
    plain = tuple(_rs_uav(u) for u in uavs)
    intruders: list[Intruder] = []
    for _ in range(200 * (4 + round((size - 20) / 10))):
        if len(intruders) == 4 + round((size - 20) / 10):
            break
        v = _polar(max(p.speeds_mps) * float(rng.uniform(1.0, 3.0)), float(rng.uniform(0, 2 * math.pi)))
        point = complex(*rng.uniform(0.2 * side, 0.8 * side, 2))
        start = point - v * float(rng.uniform(0.2, 0.6)) * p.horizon_s
        x = Intruder(f"X{len(intruders) + 1}", (round(start.real, 3), round(start.imag, 3)),
                     (round(v.real, 3), round(v.imag, 3)))
        if any(abs(complex(*x.start_m) - s) <= 3 * p.separation_m for s in starts):
            continue
        traffic = tuple(_rs_traffic(t) for t in [*intruders, x])
        if all(rs._escapes(rsp, u, traffic, 4, 200_000) is not False for u in plain):
            intruders.append(x)
    return uavs, intruders


def _live(rng: np.random.Generator, size: int, p: ResolverParams) -> list[UavState]:
    reach = max(p.speeds_mps) * p.horizon_s
    out = []
    for i, a in enumerate(_spread(rng, size, 0.3)):
        s = _polar(float(rng.uniform(500.0, 1000.0)), a)
        aim = complex(*rng.normal(0.0, 60.0, 2))
        g = s + (aim - s) / abs(aim - s) * float(rng.uniform(0.8, 0.97)) * reach
        out.append(_uav(i, s, g, float(rng.choice(p.speeds_mps))))
    return out


def _tight(rng: np.random.Generator, seed: int, p: ResolverParams) -> list[UavState]:
    if seed == 0:
        return [UavState(uid, s, g, math.radians(h), v) for uid, s, g, v, h in TABLE1_UAVS]
    n = 4 + seed % 3
    out = []
    for i, a in enumerate(_spread(rng, n, 0.2)):
        length = float(rng.uniform(0.93, 1.0)) * max(p.speeds_mps) * p.horizon_s
        through = complex(*rng.normal(0.0, 300.0, 2))
        d = _polar(1.0, a + math.pi)
        out.append(_uav(i, through - d * length / 2, through + d * length / 2, float(rng.choice([10.0, 15.0]))))
    return out


def scale_case(kind: str, size: int, seed: int) -> Problem:
    """The case ``(kind, size, seed)`` (see the module docstring), as a :class:`gcs.resolver.Problem`."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
    lo, hi = SIZES[kind]
    if not lo <= size <= hi:
        raise ValueError(f"{kind}: size must be in {lo}..{hi} (got {size})")
    p = _params(kind, size)
    rng = np.random.default_rng([seed, size, KINDS.index(kind), 10])
    for _ in range(_ATTEMPTS):
        intruders: list[Intruder] = []
        if kind == "circle":
            uavs = _circle(rng, size, p)
        elif kind == "box":
            uavs, intruders = _box(rng, size, p)
        elif kind == "live":
            uavs = _live(rng, size, p)
        else:
            uavs = _tight(rng, seed, p)
        problem = Problem(tuple(uavs), tuple(intruders), p)
        plain = tuple(_rs_uav(u) for u in uavs)
        traffic = tuple(_rs_traffic(x) for x in intruders)
        starts = [complex(*u.start_m) for u in uavs]
        apart = all(abs(a - b) > 1.5 * p.separation_m for i, a in enumerate(starts) for b in starts[i + 1:])
        if apart and rs._straight_conflict(_rs_params(p), plain, traffic):
            return problem
    raise RuntimeError(f"no {kind} case of size {size} in {_ATTEMPTS} draws (seed {seed})")


# --- the deadline cases (bench/bench_resolver_deadline.py, tests/test_resolver_deadline.py) --------------

def box_uavs(rng: np.random.Generator, n: int, params: ResolverParams) -> tuple[list[UavState], float]:
    """``n`` UAVs at 10 m/s with random starts and goals in a square of side ``16 km + 400 m x n`` (returned):
    starts (and goals) 1.5 separations apart, each trip within 0.9 of the top speed's reach."""
    side_m = 16000.0 + 400.0 * n
    pts: list[complex] = []
    while len(pts) < 2 * n:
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
    return uavs, side_m


def dense_box(n: int, intruders: int, seed: int) -> Problem:
    """``n`` UAVs with random starts and goals in a square of about 1.6 separations per UAV, ``intruders``
    crossing it at 1-3x the top UAV speed (Table 1's parameters otherwise)."""
    rng = np.random.default_rng([seed, n, intruders])
    params = ResolverParams()
    uavs, side_m = box_uavs(rng, n, params)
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


def antipodal_circle(n: int, slack: float = 0.075) -> Problem:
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


# --- conversions to resolve_scenarios' plain types, and the scenario file ---------------------------------

def _rs_params(p: ResolverParams) -> rs.Params:
    return rs.Params(p.steps, p.step_s, tuple(p.speeds_mps), p.yaw_deg, p.separation_m)


def _rs_uav(u: UavState) -> rs.Uav:
    return rs.Uav(u.id, u.start_m, u.goal_m, u.speed_mps, math.degrees(u.heading_rad), u.priority)


def _rs_traffic(x: Intruder) -> rs.Traffic:
    if x.legs:
        raise ValueError(f"intruder {x.id}: legs are not supported here")
    return rs.Traffic(x.id, x.start_m, x.velocity_mps)


def to_toml(problem: Problem, header: str = "") -> str:
    """A ``gcs resolve`` scenario file of ``problem`` (the model's ``[resolver]`` keys only)."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"# {len(problem.uavs)} UAVs, {len(problem.intruders)} intruders.",
              *rs.scenario_body(_rs_params(problem.params), [_rs_uav(u) for u in problem.uavs],
                                [_rs_traffic(x) for x in problem.intruders])]
    return "\n".join(lines) + "\n"


# --- the referee ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Verdict:
    """The referee's findings on one plan."""

    min_separation_m: float  # exact, continuous, over UAV-UAV and UAV-intruder pairs (inf: nothing to separate)
    total_delay_m: float  # sum of the distances left to the goals after the last step
    errors: tuple[str, ...]  # kinematic faults (a step that is no manoeuvre of the model), empty when none
    separation_m: float

    @property
    def feasible(self) -> bool:
        return not self.errors and self.min_separation_m > self.separation_m


def _tracks(problem: Problem, uavs: Sequence[Mapping[str, Any]]) -> tuple[list[rs._Track], float, list[str]]:
    """Each UAV's per-step segments from its path points and speeds; the total delay; kinematic faults."""
    p = problem.params
    yaw = math.radians(p.yaw_deg)
    tol = 1e-6
    tracks, delay, errors = [], 0.0, []
    if len(uavs) != len(problem.uavs):
        errors.append(f"{len(uavs)} UAV plans for {len(problem.uavs)} UAVs")
    for u, plan in zip(problem.uavs, uavs, strict=False):
        pts = np.array([complex(x, y) for x, y in plan["path_m"]], dtype=complex)
        v = np.array(plan["speed_mps"], dtype=float)
        goal = complex(*u.goal_m)
        if pts.size != p.steps + 1 or v.size != p.steps or abs(pts[0] - complex(*u.start_m)) > tol:
            errors.append(f"{u.id}: {pts.size} points / {v.size} speeds, or not from its start")
            tracks.append(rs._Track(np.zeros(p.steps, complex), np.zeros(p.steps, complex), np.zeros(p.steps)))
            continue
        hdg, gone = u.heading_rad, False
        allowed = u.speed_options(tuple(p.speeds_mps))
        for k in range(p.steps):
            seg = pts[k + 1] - pts[k]
            if gone:
                if abs(seg) > tol or v[k] != 0:
                    errors.append(f"{u.id}: moves at step {k} after arriving")
                continue
            if not any(abs(v[k] - a) <= 1e-9 for a in allowed):
                errors.append(f"{u.id}: speed {v[k]} at step {k} is not an option")
                continue
            if abs(pts[k + 1] - goal) <= tol and abs(goal - pts[k]) <= v[k] * p.step_s + tol:  # the capture leg
                gone = True
                continue
            turn = math.remainder(math.atan2(seg.imag, seg.real) - hdg, 2 * math.pi)
            if abs(abs(seg) - v[k] * p.step_s) > 1e-6 * max(1.0, abs(seg)) or \
                    min(abs(turn - t) for t in (-yaw, 0.0, yaw)) > 1e-7:
                errors.append(f"{u.id}: step {k} is no manoeuvre (turn {math.degrees(turn):.3f} deg, "
                              f"length {abs(seg):.3f} m at {v[k]} m/s)")
            if abs(goal - pts[k]) <= v[k] * p.step_s - tol:
                errors.append(f"{u.id}: step {k} misses a capture of its goal")
            hdg += turn
        delay += 0.0 if gone else float(abs(goal - pts[-1]))
        tracks.append(rs._track(rs.WitnessPath(tuple((z.real, z.imag) for z in pts), tuple(v), (), None, 0.0)))
    return tracks, delay, errors


def referee(problem: Problem, uavs: Sequence[Mapping[str, Any]]) -> Verdict:
    """Re-check a plan given as per-UAV ``path_m`` ((steps + 1) points) and ``speed_mps`` (steps).

    Exact: within a step each UAV flies straight at constant velocity (a capture leg ends at its
    arrival, after which the UAV is gone) and each intruder at its constant velocity, so each
    pair's relative motion is linear and its closest approach is found in closed form.
    """
    p = problem.params
    tracks, delay, errors = _tracks(problem, uavs)
    others = [rs._intruder_track(_rs_params(p), _rs_traffic(x)) for x in problem.intruders]
    best = math.inf
    for i, a in enumerate(tracks):
        for b in tracks[i + 1:] + others:
            t_end = np.minimum(a.t_end, b.t_end)
            live = t_end > 0
            if live.any():
                d = rs.closest_approach(a.pos[live] - b.pos[live], a.vel[live] - b.vel[live], t_end[live])
                best = min(best, float(d.min()))
    return Verdict(best, delay, tuple(errors), p.separation_m)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=KINDS, required=True)
    parser.add_argument("--size", type=int, required=True, help="UAVs (circle, box, live) or steps (tight)")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True, help="scenario file to write (TOML)")
    args = parser.parse_args(argv)
    problem = scale_case(args.kind, args.size, args.seed)
    args.out.write_text(to_toml(problem, f"generated: python -m sitl_fixtures.resolve_scale --kind {args.kind} "
                                         f"--size {args.size} --seed {args.seed}"))
    print(f"{args.out}: {args.kind} {args.size}, {len(problem.uavs)} UAVs, {len(problem.intruders)} intruders",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
