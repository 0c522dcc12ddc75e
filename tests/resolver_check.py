"""An independent referee for resolver plans, on plain data: the scenario's TOML and the plan's JSON object.

It imports nothing from ``gcs``: it reads the scenario with ``tomllib`` and the plan as
``gcs resolve --json`` prints it (``Plan.to_dict()``), and checks it against issue 3's
model from scratch:

* kinematics: every step of a UAV still flying is a speed of ``speeds_mps`` times
  ``step_s`` along ``heading_deg[k]``, which differs from the previous heading (the
  scenario's ``heading_deg``, default towards the goal) by exactly 0 or +-``yaw_deg``;
  except the capture leg, which flies straight onto the goal, and is taken exactly when
  the goal lies within that step's length.  After arrival the points stay on the goal.
* speed limits: a UAV with ``max_speed_mps`` never flies faster, on any step (the capture
  leg too); its speeds are those of ``speeds_mps`` at or below the limit, or the limit
  itself when none is;
* delays: ``delay_m`` is the distance left after the last step (0 once arrived), and
  ``total_delay_m`` / ``objective`` their plain and priority-weighted sums;
* separation, continuously, two ways: the exact closest approach of each pair's linear
  relative motion within each step, and positions sampled every ``step_s / samples``.
  Pairs are UAV-UAV and UAV-intruder, only while both are present (a UAV leaves the
  airspace the moment it arrives; intruders fly on at constant velocity throughout, or,
  with ``legs = [{t_s, velocity_mps}, ...]``, along that piecewise-linear path: the referee
  integrates it itself, and splits a step wherever the intruder's velocity changes in it).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

DEFAULTS = {"steps": 20, "step_s": 90.0, "speeds_mps": [5.0, 10.0, 15.0], "yaw_deg": 30.0, "separation_m": 1000.0}


@dataclass
class Verdict:
    """What the referee found: ``problems`` is empty for a valid plan."""

    problems: list[str] = field(default_factory=list)
    min_separation_m: float = math.inf  # exact
    sampled_min_separation_m: float = math.inf
    total_delay_m: float = 0.0
    objective: float = 0.0
    separation_m: float = 0.0

    @property
    def conflict_free(self) -> bool:
        return self.min_separation_m > self.separation_m and self.sampled_min_separation_m > self.separation_m


def _angle_diff_deg(a: float, b: float) -> float:
    """a - b wrapped to [-180, 180)."""
    return (a - b + 180.0) % 360.0 - 180.0


def _cpa(p: complex, v: complex, t_end: float) -> float:
    vv = abs(v) ** 2
    t = 0.0 if vv == 0 else min(max(-(p * v.conjugate()).real / vv, 0.0), t_end)
    return abs(p + v * t)


@dataclass(frozen=True)
class _Segment:
    """A UAV during one step: from ``start`` at velocity ``vel`` for ``t_end`` s (``None`` once gone)."""

    start: complex
    vel: complex
    t_end: float


def _uav_segments(scn: dict[str, Any], u: dict[str, Any], plan_u: dict[str, Any], verdict: Verdict) -> list[_Segment | None]:
    r = scn["resolver"]
    steps, step_s, yaw = r["steps"], r["step_s"], r["yaw_deg"]
    speeds = [float(v) for v in r["speeds_mps"]]
    limit = u.get("max_speed_mps")
    if limit is not None:
        speeds = [v for v in speeds if v <= limit] or [float(limit)]
    start, goal = complex(*u["start_m"]), complex(*u["goal_m"])
    path = [complex(*pt) for pt in plan_u["path_m"]]
    speed, heading = plan_u["speed_mps"], plan_u["heading_deg"]
    name = u["id"]
    bad = verdict.problems.append
    if plan_u["id"] != name:
        bad(f"{name}: plan has id {plan_u['id']!r}")
    if not (len(path) == steps + 1 and len(speed) == len(heading) == steps):
        bad(f"{name}: {len(path)} points, {len(speed)} speeds, {len(heading)} headings for {steps} steps")
        return [None] * steps
    if abs(path[0] - start) > 1e-9:
        bad(f"{name}: path starts at {path[0]}, not at the start {start}")
    towards = math.degrees(math.atan2((goal - start).imag, (goal - start).real))
    prev = float(u.get("heading_deg", towards))
    scale = 1e-9 * max(abs(start), abs(goal), 1.0) + 1e-9 * step_s * max(speeds)
    segments: list[_Segment | None] = []
    arrived: int | None = None
    for k in range(steps):
        p0, p1, v, h = path[k], path[k + 1], float(speed[k]), float(heading[k])
        if arrived is not None:
            if abs(p1 - goal) > scale or v != 0.0:
                bad(f"{name} step {k}: after arrival at step {arrived} it is at {p1} at {v} m/s, not still on the goal")
            segments.append(None)
            continue
        if not any(v == s for s in speeds):
            bad(f"{name} step {k}: speed {v} is not one of {speeds}")
        if limit is not None and v > limit:
            bad(f"{name} step {k}: speed {v} is above its limit max_speed_mps = {limit}")
        reach, to_goal = v * step_s, abs(goal - p0)
        if to_goal <= reach + scale:  # the capture leg: straight onto the goal, then gone
            if abs(p1 - goal) > scale:
                bad(f"{name} step {k}: the goal is {to_goal:.3f} m away, within the step's {reach:.3f} m, "
                    f"but it flies to {p1} instead of onto it")
            elif to_goal > 0 and abs(_angle_diff_deg(h, math.degrees(math.atan2((goal - p0).imag,
                                                                                  (goal - p0).real)))) > 1e-6:
                bad(f"{name} step {k}: capture leg heading {h} is not towards the goal")
            arrived = k
            segments.append(_Segment(p0, (goal - p0) / to_goal * v if to_goal > 0 else 0j, to_goal / v))
            continue
        step = p1 - p0
        if abs(abs(step) - reach) > scale:
            bad(f"{name} step {k}: flew {abs(step):.6f} m, not {v} m/s x {step_s} s = {reach:.6f} m")
        if abs(_angle_diff_deg(math.degrees(math.atan2(step.imag, step.real)), h)) > 1e-6:
            bad(f"{name} step {k}: flew along {math.degrees(math.atan2(step.imag, step.real)):.6f} deg, "
                f"not its heading {h}")
        turn = _angle_diff_deg(h, prev)
        if min(abs(turn), abs(abs(turn) - yaw)) > 1e-6:
            bad(f"{name} step {k}: turned {turn:.6f} deg, not 0 or +-{yaw}")
        prev = h
        segments.append(_Segment(p0, step / step_s, step_s))
    if plan_u.get("arrived_step", arrived) != arrived:
        bad(f"{name}: arrived_step {plan_u['arrived_step']} but it reaches the goal at step {arrived}")
    delay = 0.0 if arrived is not None else abs(goal - path[-1])
    if abs(float(plan_u["delay_m"]) - delay) > 1e-6 * max(1.0, delay):
        bad(f"{name}: delay_m {plan_u['delay_m']} but {delay} m are left")
    verdict.total_delay_m += delay
    verdict.objective += float(u.get("priority", 1.0)) * delay
    return segments


def load_scenario(text: str) -> dict[str, Any]:
    """The scenario's TOML with the ``[resolver]`` model keys defaulted as in issue 3."""
    doc = tomllib.loads(text)
    doc["resolver"] = {**DEFAULTS, **doc.get("resolver", {})}
    doc.setdefault("intruder", [])
    return doc


@dataclass(frozen=True)
class _Path:
    """An intruder's path: it flies ``vels[i]`` from ``times[i]`` (s after t0) on, from ``points[i]``."""

    times: list[float]
    points: list[complex]
    vels: list[complex]

    @classmethod
    def of(cls, x: dict[str, Any]) -> _Path:
        times, points, vels = [0.0], [complex(*x["start_m"])], [complex(*x["velocity_mps"])]
        for leg in x.get("legs", []):
            t = float(leg["t_s"])
            points.append(points[-1] + vels[-1] * (t - times[-1]))
            times.append(t)
            vels.append(complex(*leg["velocity_mps"]))
        return cls(times, points, vels)

    def _leg(self, t: float) -> int:
        i = 0
        while i + 1 < len(self.times) and self.times[i + 1] <= t:
            i += 1
        return i

    def at(self, t: float) -> complex:
        i = self._leg(t)
        return self.points[i] + self.vels[i] * (t - self.times[i])

    def velocity(self, t: float) -> complex:
        return self.vels[self._leg(t)]

    def turns(self, lo: float, hi: float) -> list[float]:
        return [t for t in self.times if lo < t < hi]

    def sample(self, t: np.ndarray) -> np.ndarray:
        return np.array([self.at(float(tk)) for tk in t])


def _sampled(scn: dict[str, Any], segs: list[list[_Segment | None]], samples: int) -> float:
    r = scn["resolver"]
    step_s = float(r["step_s"])
    tau = np.linspace(0.0, step_s, samples + 1)
    best = math.inf
    for k in range(r["steps"]):
        tracks = []
        for s in (row[k] for row in segs):
            tracks.append(None if s is None else (s.start + s.vel * np.minimum(tau, s.t_end), tau <= s.t_end))
        for x in scn["intruder"]:
            tracks.append((_Path.of(x).sample(k * step_s + tau), np.ones_like(tau, dtype=bool)))
        for i in range(len(segs)):
            a = tracks[i]
            for j in range(i + 1, len(tracks)):
                b = tracks[j]
                if a is None or b is None:
                    continue
                both = a[1] & b[1]
                if both.any():
                    best = min(best, float(np.abs(a[0] - b[0])[both].min()))
    return best


def check_plan(scenario_text: str, plan: dict[str, Any], samples: int = 400) -> Verdict:
    """Referee ``plan`` (a ``gcs resolve --json`` object) on the scenario ``scenario_text`` (TOML)."""
    scn = load_scenario(scenario_text)
    r = scn["resolver"]
    verdict = Verdict(separation_m=float(r["separation_m"]))
    if len(plan["uavs"]) != len(scn["uav"]):
        verdict.problems.append(f"{len(plan['uavs'])} UAVs planned, {len(scn['uav'])} in the scenario")
        return verdict
    segs = [_uav_segments(scn, u, pu, verdict) for u, pu in zip(scn["uav"], plan["uavs"], strict=True)]
    step_s = float(r["step_s"])
    paths = [_Path.of(x) for x in scn["intruder"]]
    for k in range(r["steps"]):
        now = [row[k] for row in segs]
        for i, a in enumerate(now):
            if a is None:
                continue
            for b in now[i + 1:]:
                if b is not None:
                    verdict.min_separation_m = min(verdict.min_separation_m,
                                                   _cpa(a.start - b.start, a.vel - b.vel, min(a.t_end, b.t_end)))
            t0 = k * step_s
            for x in paths:  # split where the intruder turns within the segment: linear between the cuts
                cuts = [0.0, *(t - t0 for t in x.turns(t0, t0 + a.t_end)), a.t_end]
                for lo, hi in itertools.pairwise(cuts):
                    rel = a.start + a.vel * lo - x.at(t0 + lo)
                    verdict.min_separation_m = min(verdict.min_separation_m,
                                                   _cpa(rel, a.vel - x.velocity(t0 + (lo + hi) / 2), hi - lo))
    verdict.sampled_min_separation_m = _sampled(scn, segs, samples)
    if verdict.sampled_min_separation_m < verdict.min_separation_m - 1e-6:
        verdict.problems.append(f"referee disagrees with itself: sampled {verdict.sampled_min_separation_m} < exact "
                                f"{verdict.min_separation_m}")
    exact = verdict.min_separation_m
    reported = plan.get("min_separation_m", exact if math.isfinite(exact) else None)
    if (reported is None) != (not math.isfinite(exact)) or (
            reported is not None and abs(float(reported) - exact) > 1e-6 * max(1.0, exact)):
        verdict.problems.append(f"min_separation_m {reported} reported, {exact} recomputed")
    for key, value in (("total_delay_m", verdict.total_delay_m), ("objective", verdict.objective)):
        if key in plan and abs(float(plan[key]) - value) > 1e-6 * max(1.0, value):
            verdict.problems.append(f"{key} {plan[key]} reported, {value} recomputed")
    # a resolver may keep a hair of margin (gcs: 1 um): "infeasible" just above separation_m is not wrong
    claimed = plan.get("feasible")
    if claimed is not None and ((claimed and exact <= verdict.separation_m)
                                or (not claimed and exact > verdict.separation_m + 1e-3)):
        verdict.problems.append(f"feasible {plan['feasible']} but the minimum separation is {exact} "
                                f"(needs > {verdict.separation_m})")
    return verdict
