"""Seeded generator of hard, varied ``gcs resolve`` scenarios, each with a conflict-free witness.

``python -m sitl_fixtures.resolve_scenarios --seed N --out X.toml [--kind KIND]``

Kinds (:data:`KINDS`):

* ``crossing``: 2-12 UAVs at different speeds and headings whose routes all pass near
  one point at about the same time;
* ``circle``: 4-12 UAVs on a circle bound for the opposite point, or rotated (converging flows);
* ``converging``: 3-10 UAVs from all round with goals clustered inside a few separations;
* ``parallel``: lanes side by side, some opposite, some offset by less than the separation;
* ``overtaking``: fast UAVs behind slow ones in the same lane, plus opposite traffic;
* ``in_trail``: columns flying the same way just over the separation apart, crossed by another column;
* ``intruders``: a crossing plus 1-4 non-cooperative intruders aimed at it, up to ~3x the UAVs' top speed;
* ``capture``: a crossing where about half the goals lie within one or two steps of the start;
* ``mixed``: a crossing with every modifier switched on;
* ``box``: built differently, as an outsider might: 2-20 UAVs with random starts (1.5 separations
  apart) and random goals in a 10-40 km square, half of them with the seed's Table 1 parameters.

Every draw also varies the ``[resolver]`` parameters (``step_s`` 10-120 s, ``separation_m``
100-2000 m, 1-4 speeds, ``yaw_deg`` 15-45, 8-30 steps), and by chance: starting headings
NOT towards the goals, priorities, goals beyond reach within the horizon, and 1-2
intruders (on the kinds without them).

Solvable by construction: a draw is kept only if this module finds a conflict-free plan for
it (the *witness*), by a prioritised beam search with its own kinematics and exact
segment closest approach: independent of :mod:`gcs.resolver`.  The UAVs are planned one
at a time, each against the intruders and the UAVs already planned; a draw with no witness
in any of a few planning orders is discarded and redrawn.  Draws that are not conflicts
(every UAV flying straight at its goal at its own speed keeps separation) are redrawn
too.  No separation is lost at t = 0.

Conventions as in ``gcs resolve`` files: local metres, x east, y north; headings in
degrees counter-clockwise from +x (east), the seed's convention.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

KINDS = ("crossing", "circle", "converging", "parallel", "overtaking", "in_trail", "intruders", "capture", "mixed",
         "box")
_ATTEMPTS = 200
_BEAM = 300
_MARGIN = 1e-6  # the witness keeps separation_m * (1 + this): robustly conflict-free

Complex = npt.NDArray[np.complex128]
Floats = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Params:
    """The ``[resolver]`` table: only the model's keys (the rest stay the resolver's defaults)."""

    steps: int
    step_s: float
    speeds_mps: tuple[float, ...]
    yaw_deg: float
    separation_m: float

    @property
    def horizon_s(self) -> float:
        return self.steps * self.step_s


TABLE1 = Params(20, 90.0, (5.0, 10.0, 15.0), 30.0, 1000.0)  # the seed's Table 1 (gcs resolve's defaults)


@dataclass(frozen=True)
class Uav:
    id: str
    start_m: tuple[float, float]
    goal_m: tuple[float, float]
    speed_mps: float
    heading_deg: float  # seed convention
    priority: float = 1.0


@dataclass(frozen=True)
class Traffic:
    id: str
    start_m: tuple[float, float]
    velocity_mps: tuple[float, float]


@dataclass(frozen=True)
class WitnessPath:
    """One UAV's witness route, in the form of a plan's ``uavs`` entry (``gcs resolve --json``)."""

    path_m: tuple[tuple[float, float], ...]
    speed_mps: tuple[float, ...]
    heading_deg: tuple[float, ...]
    arrived_step: int | None
    delay_m: float

    def to_dict(self, uav_id: str) -> dict[str, object]:
        return {"id": uav_id, "delay_m": self.delay_m, "arrived_step": self.arrived_step,
                "path_m": [list(p) for p in self.path_m], "speed_mps": list(self.speed_mps),
                "heading_deg": list(self.heading_deg)}


@dataclass(frozen=True)
class ResolveScenario:
    kind: str
    seed: int
    params: Params
    uavs: tuple[Uav, ...]
    intruders: tuple[Traffic, ...]
    witness: tuple[WitnessPath, ...] | None  # None when drawn with certify=False
    attempts: int  # draws it took (the rejected ones had no witness, no conflict or lost separation at t = 0)

    @property
    def witness_delay_m(self) -> float:
        return math.nan if self.witness is None else sum(w.delay_m for w in self.witness)

    def to_toml(self) -> str:
        p = self.params
        known = "no witness sought" if self.witness is None else \
            f"a conflict-free witness plan exists (total delay {self.witness_delay_m:.0f} m)"
        lines = [f"# generated: python -m sitl_fixtures.resolve_scenarios --seed {self.seed} --kind {self.kind}"
                 f"{'' if self.witness is not None else ' --uncertified'}",
                 f"# {len(self.uavs)} UAVs, {len(self.intruders)} intruders; {known}.",
                 *scenario_body(p, self.uavs, self.intruders)]
        return "\n".join(lines) + "\n"


def scenario_body(p: Params, uavs: Sequence[Uav], intruders: Sequence[Traffic]) -> list[str]:
    """The lines of a ``gcs resolve`` scenario file after its header comment: the frame's comment, the
    model's ``[resolver]`` keys, then every ``[[uav]]`` and ``[[intruder]]``."""
    lines = ["# Local metres, x east, y north; headings in degrees counter-clockwise from +x (east).", "",
             "[resolver]", f"steps = {p.steps}", f"step_s = {p.step_s!r}",
             f"speeds_mps = [{', '.join(repr(v) for v in p.speeds_mps)}]", f"yaw_deg = {p.yaw_deg!r}",
             f"separation_m = {p.separation_m!r}"]
    for u in uavs:
        lines += ["", "[[uav]]", f'id = "{u.id}"', f"start_m = [{u.start_m[0]!r}, {u.start_m[1]!r}]",
                  f"goal_m = [{u.goal_m[0]!r}, {u.goal_m[1]!r}]", f"speed_mps = {u.speed_mps!r}",
                  f"heading_deg = {u.heading_deg!r}"]
        if u.priority != 1.0:
            lines.append(f"priority = {u.priority!r}")
    for x in intruders:
        lines += ["", "[[intruder]]", f'id = "{x.id}"', f"start_m = [{x.start_m[0]!r}, {x.start_m[1]!r}]",
                  f"velocity_mps = [{x.velocity_mps[0]!r}, {x.velocity_mps[1]!r}]"]
    return lines


# --- geometry: an exact closest approach of linear relative motion, and the step model --------------------

def closest_approach(rel_pos: Complex, rel_vel: Complex, t_end: Floats) -> Floats:
    """``min |rel_pos + rel_vel t|`` for ``t`` in ``[0, t_end]``, elementwise (complex x + 1j y)."""
    vv = np.abs(rel_vel) ** 2
    t = np.clip(-(rel_pos * np.conj(rel_vel)).real / np.where(vv > 0, vv, 1.0), 0.0, t_end)
    return np.asarray(np.abs(rel_pos + rel_vel * np.where(vv > 0, t, 0.0)), dtype=float)


@dataclass(frozen=True, eq=False)
class _Track:
    """Something to keep clear of, per step k: segment start ``pos[k]``, velocity ``vel[k]``, lasting ``t_end[k]``."""

    pos: Complex  # (steps,)
    vel: Complex
    t_end: Floats  # 0 once gone


def _intruder_track(p: Params, x: Traffic) -> _Track:
    v = complex(*x.velocity_mps)
    k = np.arange(p.steps)
    return _Track(np.asarray(complex(*x.start_m) + v * k * p.step_s, dtype=complex), np.full(p.steps, v),
                  np.full(p.steps, p.step_s))


def _plan_one(p: Params, u: Uav, others: list[_Track], rng: np.random.Generator, beam: int) -> WitnessPath | None:
    """A conflict-free route for one UAV among ``others`` by beam search (earliest arrival, else nearest end)."""
    speeds = np.array(p.speeds_mps)
    yaw = math.radians(p.yaw_deg)
    turn = np.repeat([-yaw, 0.0, yaw], speeds.size)
    speed = np.tile(speeds, 3)
    reach = speed * p.step_s
    start, goal = complex(*u.start_m), complex(*u.goal_m)
    need = p.separation_m * (1.0 + _MARGIN)
    cell = float(speeds.min()) * p.step_s / 2.0
    pos, hdg, turns = np.array([start]), np.array([math.radians(u.heading_deg)]), np.array([0])
    parents: list[npt.NDArray[np.int64]] = []  # per step: each new state's parent in the previous beam
    picks: list[npt.NDArray[np.int64]] = []  # per step: each new state's manoeuvre
    for k in range(p.steps):
        to_goal = goal - pos[:, None]
        dist = np.abs(to_goal)
        capture = dist <= reach
        new_h = np.where(capture, np.angle(to_goal), hdg[:, None] + turn)
        vel = speed * np.exp(1j * new_h)
        t_end = np.where(capture, dist / speed, p.step_s)
        ok = np.ones(capture.shape, dtype=bool)
        for o in others:
            if o.t_end[k] > 0:
                ok &= closest_approach(pos[:, None] - o.pos[k], vel - o.vel[k], np.minimum(t_end, o.t_end[k])) > need
        arrive = np.flatnonzero((capture & ok).ravel())
        if arrive.size:
            return _witness(p, u, parents, picks, (int(arrive[0] // speed.size), int(arrive[0] % speed.size)))
        flat = np.flatnonzero((ok & ~capture).ravel())
        if flat.size == 0:
            return None
        row, col = flat // speed.size, flat % speed.size
        nxt = pos[row] + vel[row, col] * p.step_s
        nturn = turns[row] + np.array([-1, 0, 1]).repeat(speeds.size)[col]
        order = np.argsort(np.abs(goal - nxt), kind="stable")
        key = np.stack([np.round(nxt.real / cell), np.round(nxt.imag / cell), nturn], axis=1)[order]
        _, first = np.unique(key, axis=0, return_index=True)
        keep = order[np.sort(first)]  # one state per cell and heading, nearest to the goal first
        if keep.size > beam:  # the nearest half, and a random half of the rest
            keep = np.concatenate([keep[:beam // 2], rng.choice(keep[beam // 2:], beam - beam // 2, replace=False)])
        parents.append(row[keep])
        picks.append(col[keep])
        pos, hdg, turns = nxt[keep], hdg[row[keep]] + turn[col[keep]], nturn[keep]
    return _witness(p, u, parents, picks, None, end=int(np.argmin(np.abs(goal - pos))))


def _witness(p: Params, u: Uav, parents: list[npt.NDArray[np.int64]], picks: list[npt.NDArray[np.int64]],
             arrival: tuple[int, int] | None, end: int = 0) -> WitnessPath:
    """Backtrack the beam from state ``end`` of the last beam (or from an ``arrival`` (parent, manoeuvre)) and fly it."""
    choices: list[int] = []
    idx = end
    if arrival is not None:
        idx, last = arrival
        choices.append(last)
    for k in range(len(picks) - 1, -1, -1):
        choices.append(int(picks[k][idx]))
        idx = int(parents[k][idx])
    choices = choices[::-1] + [0] * (p.steps - len(choices))  # after arrival: unused
    points, speeds, headings, arrived = fly(p, u, choices)
    delay = 0.0 if arrived is not None else abs(complex(*u.goal_m) - points[-1])
    return WitnessPath(tuple((z.real, z.imag) for z in points), tuple(speeds),
                       tuple(math.degrees(h) for h in headings), arrived, delay)


def fly(p: Params, u: Uav, choices: list[int]) -> tuple[list[complex], list[float], list[float], int | None]:
    """Fly manoeuvre indices (``turn * S + speed``) from the start: points, speeds, headings (rad), arrival step."""
    s_count = len(p.speeds_mps)
    yaw = math.radians(p.yaw_deg)
    pos, hdg, goal = complex(*u.start_m), math.radians(u.heading_deg), complex(*u.goal_m)
    points, speeds, headings, arrived = [pos], [], [], None
    for k in range(p.steps):
        if arrived is not None:
            points.append(goal)
            speeds.append(0.0)
            headings.append(hdg)
            continue
        c = choices[k]
        v = p.speeds_mps[c % s_count]
        if abs(goal - pos) <= v * p.step_s:  # the capture leg, straight onto the goal
            hdg += math.remainder(math.atan2((goal - pos).imag, (goal - pos).real) - hdg, 2 * math.pi)
            pos, arrived = goal, k
        else:
            hdg += (c // s_count - 1) * yaw
            pos += v * p.step_s * complex(math.cos(hdg), math.sin(hdg))
        points.append(pos)
        speeds.append(v)
        headings.append(hdg)
    return points, speeds, headings, arrived


def _track(w: WitnessPath) -> _Track:
    pts = np.array([complex(x, y) for x, y in w.path_m], dtype=complex)
    seg = np.diff(pts)
    v = np.array(w.speed_mps)
    t_end = np.where(v > 0, np.abs(seg) / np.where(v > 0, v, 1.0), 0.0)
    vel = np.where(t_end > 0, seg / np.where(t_end > 0, t_end, 1.0), 0.0)
    return _Track(pts[:-1], vel, t_end)


def find_witness(p: Params, uavs: tuple[Uav, ...], intruders: tuple[Traffic, ...], rng: np.random.Generator,
                 beam: int = _BEAM) -> tuple[WitnessPath, ...] | None:
    """A conflict-free plan by prioritised beam search over a few planning orders, or None."""
    n = len(uavs)
    length = [math.dist(u.start_m, u.goal_m) for u in uavs]
    orders = [list(range(n)), sorted(range(n), key=lambda i: length[i]), list(range(n))[::-1]]
    orders += [list(rng.permutation(n)) for _ in range(3)]
    for order in orders:
        tracks = [_intruder_track(p, x) for x in intruders]
        found: dict[int, WitnessPath] = {}
        for i in order:
            one = _plan_one(p, uavs[i], tracks, rng, beam)
            if one is None:
                break
            found[i] = one
            tracks.append(_track(one))
        else:
            return tuple(found[i] for i in range(n))
    return None


# --- drawing ---------------------------------------------------------------------------------------------

def _draw_params(rng: np.random.Generator) -> Params:
    while True:
        step_s = float(round(rng.uniform(10.0, 120.0)))
        steps = int(rng.integers(8, 31))
        separation = float(round(math.exp(rng.uniform(math.log(100.0), math.log(2000.0))), -1))
        ratio = math.exp(rng.uniform(math.log(0.4), math.log(2.5)))  # top speed's step length / separation
        v_max = round(ratio * separation / step_s, 1)
        if not 3.0 <= v_max <= 60.0 or v_max * step_s * steps < 6.0 * separation:
            continue
        count = int(rng.choice([1, 2, 3, 3, 3, 4]))
        v_min = v_max * rng.uniform(0.25, 0.7)
        speeds = (v_max,) if count == 1 else tuple(float(round(v, 1)) for v in np.linspace(v_min, v_max, count))
        yaw = float(rng.choice([15.0, 20.0, 22.5, 30.0, 30.0, 35.0, 45.0]))
        return Params(steps, step_s, speeds, yaw, separation)


def _polar(r: float, angle: float) -> complex:
    return r * complex(math.cos(angle), math.sin(angle))


@dataclass
class _Draft:
    """A draw in progress: starts, goals and current speeds as complex/float lists."""

    p: Params
    rng: np.random.Generator
    starts: list[complex]
    goals: list[complex]
    speeds: list[float]
    intruders: list[Traffic]

    def __init__(self, p: Params, rng: np.random.Generator) -> None:
        self.p, self.rng = p, rng
        self.starts, self.goals, self.speeds, self.intruders = [], [], [], []

    @property
    def reach_m(self) -> float:
        return max(self.p.speeds_mps) * self.p.horizon_s

    def speed(self) -> float:
        lo, hi = min(self.p.speeds_mps), max(self.p.speeds_mps)
        return float(round(self.rng.uniform(lo, hi), 1)) if self.rng.random() < 0.5 else \
            float(self.rng.choice(self.p.speeds_mps))

    def route(self, reachable: bool = True) -> float:
        lo, hi = (0.35, 0.95) if reachable else (1.05, 1.5)
        return float(self.rng.uniform(lo, hi)) * self.reach_m

    def add(self, start: complex, goal: complex, speed: float) -> None:
        self.starts.append(start)
        self.goals.append(goal)
        self.speeds.append(speed)

    def through(self, point: complex, heading: float, t_s: float, speed: float, length: float) -> None:
        """A UAV that would pass ``point`` at ``t_s`` flying ``heading`` at ``speed``, on a route of ``length``."""
        d = _polar(1.0, heading)
        before = min(speed * t_s, 0.8 * length)
        self.add(point - before * d, point + (length - before) * d, speed)

    def intruder(self, point: complex, t_s: float) -> None:
        """Non-cooperative traffic aimed to pass ``point`` at ``t_s``, at 0.5-3x the top UAV speed."""
        v = _polar(max(self.p.speeds_mps) * float(self.rng.uniform(0.5, 3.0)), float(self.rng.uniform(0, 2 * math.pi)))
        start = point - v * t_s
        self.intruders.append(Traffic(f"X{len(self.intruders) + 1}", (round(start.real), round(start.imag)),
                                      (round(v.real, 1), round(v.imag, 1))))


def _crossing(d: _Draft, n: int, spread: float = 1.0) -> None:
    rng, p = d.rng, d.p
    centre = complex(*rng.normal(0.0, p.separation_m * spread, 2))
    t_cross = float(rng.uniform(0.25, 0.5)) * p.horizon_s
    for _ in range(n):
        heading = float(rng.uniform(0, 2 * math.pi))
        point = centre + complex(*rng.normal(0.0, p.separation_m * spread, 2))
        d.through(point, heading, t_cross * float(rng.uniform(0.8, 1.2)), d.speed(), d.route())


def _circle(d: _Draft, n: int) -> None:
    rng, p = d.rng, d.p
    radius = max(float(rng.uniform(0.2, 0.45)) * d.reach_m, 1.6 * p.separation_m / (2 * math.sin(math.pi / n)))
    rotate = 0.0 if rng.random() < 0.5 else float(rng.uniform(-0.6, 0.6))  # converging flows, not all antipodal
    speed, phase = d.speed(), float(rng.uniform(0, 2 * math.pi))
    for i in range(n):
        a = phase + 2 * math.pi * i / n
        d.add(_polar(radius, a), _polar(radius, a + math.pi + rotate), speed)


def _converging(d: _Draft, n: int) -> None:
    rng, p = d.rng, d.p
    for _ in range(n):
        goal = complex(*rng.normal(0.0, 1.5 * p.separation_m, 2))
        d.add(goal - _polar(d.route(), float(rng.uniform(0, 2 * math.pi))), goal, d.speed())


def _lanes(d: _Draft, lanes: int, per_lane: int, spacing_sep: tuple[float, float], opposite: float) -> float:
    """Parallel lanes along a random heading; returns it.  Lateral spacing in separations, some lanes reversed."""
    rng, p = d.rng, d.p
    heading = float(rng.uniform(0, 2 * math.pi))
    along, across = _polar(1.0, heading), _polar(1.0, heading + math.pi / 2)
    offset = 0.0
    for lane in range(lanes):
        sign = -1.0 if lane and rng.random() < opposite else 1.0
        speed = d.speed()
        length = d.route(reachable=rng.random() < 0.8)
        gap = p.separation_m * float(rng.uniform(*spacing_sep))
        for j in range(per_lane):
            start = offset * across - sign * along * (0.5 * length - j * gap)
            d.add(start, start + sign * along * length * float(rng.uniform(0.6, 1.0)), speed)
        offset += p.separation_m * float(rng.uniform(0.3, 1.6))
    return heading


def _overtaking(d: _Draft, n: int) -> None:
    rng, p = d.rng, d.p
    heading = float(rng.uniform(0, 2 * math.pi))
    along = _polar(1.0, heading)
    lo, hi = min(p.speeds_mps), max(p.speeds_mps)
    at = 0.0
    for j in range(n):
        speed = lo if j == 0 else float(round(rng.uniform((lo + hi) / 2, hi), 1))
        start = -at * along + complex(*rng.normal(0.0, 0.2 * p.separation_m, 2))
        d.add(start, start + along * d.route(reachable=rng.random() < 0.7), speed)
        at += p.separation_m * float(rng.uniform(1.3, 3.0))
    if rng.random() < 0.6:  # opposite traffic in the same lane
        start = along * 0.6 * d.reach_m
        d.add(start, start - along * d.route(), d.speed())


def _in_trail(d: _Draft, n: int) -> None:
    rng, p = d.rng, d.p
    first = max(2, n // 2 + 1)
    heading = float(rng.uniform(0, 2 * math.pi))
    for column, count in ((heading, first), (heading + float(rng.uniform(0.5, 2.6)), n - first)):
        along = _polar(1.0, column)
        speed, gap = d.speed(), p.separation_m * float(rng.uniform(1.05, 1.5))
        base = -along * 0.3 * d.reach_m * float(rng.uniform(0.7, 1.3))
        for j in range(count):
            start = base - along * j * gap
            d.add(start, start + along * d.route(reachable=rng.random() < 0.7), speed)


def _capture(d: _Draft, n: int) -> None:
    rng, p = d.rng, d.p
    _crossing(d, n)
    for i in range(n):
        if rng.random() < 0.5:
            near = max(p.speeds_mps) * p.step_s * float(rng.uniform(0.2, 2.0))
            d.goals[i] = d.starts[i] + _polar(near, float(rng.uniform(0, 2 * math.pi)))


def _box(d: _Draft, n: int) -> None:
    rng, p = d.rng, d.p
    side = float(rng.uniform(10_000.0, 40_000.0))
    while len(d.starts) < n:
        start = complex(*rng.uniform(0.0, side, 2))
        if all(abs(start - s) > 1.5 * p.separation_m for s in d.starts):
            d.add(start, complex(*rng.uniform(0.0, side, 2)), float(round(rng.uniform(5.0, 15.0), 1)))


def _build(kind: str, d: _Draft) -> None:
    rng = d.rng
    if kind == "box":
        _box(d, int(rng.integers(2, 21)))
    elif kind in ("crossing", "intruders", "mixed"):
        _crossing(d, int(rng.integers(2, 13)))
    elif kind == "circle":
        _circle(d, int(rng.integers(4, 13)))
    elif kind == "converging":
        _converging(d, int(rng.integers(3, 11)))
    elif kind == "parallel":
        _lanes(d, int(rng.integers(2, 6)), int(rng.integers(1, 3)), (1.5, 3.0), opposite=0.5)
    elif kind == "overtaking":
        _overtaking(d, int(rng.integers(2, 6)))
    elif kind == "in_trail":
        _in_trail(d, int(rng.integers(3, 11)))
    elif kind == "capture":
        _capture(d, int(rng.integers(2, 11)))
    else:
        raise ValueError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
    every = kind == "mixed"
    if kind == "intruders" or (every or rng.random() < 0.25):
        t_hit = float(rng.uniform(0.2, 0.6)) * d.p.horizon_s
        centre = sum(d.starts, 0j) / len(d.starts) if kind != "intruders" else 0j
        for _ in range(int(rng.integers(1, 5 if kind in ("intruders", "mixed") else 3))):
            d.intruder(centre + complex(*rng.normal(0.0, d.p.separation_m, 2)), t_hit * float(rng.uniform(0.7, 1.3)))
    if every or rng.random() < 0.3:  # some goals beyond reach within the horizon
        for i in range(len(d.goals)):
            if rng.random() < 0.4:
                heading = d.goals[i] - d.starts[i]
                d.goals[i] = d.starts[i] + heading / abs(heading) * d.route(reachable=False)


def _uavs(d: _Draft, kind: str) -> tuple[Uav, ...]:
    rng = d.rng
    turned = kind == "mixed" or rng.random() < 0.35  # start headings NOT towards the goals
    weighted = kind == "mixed" or rng.random() < 0.4
    out = []
    for i, (s, g, v) in enumerate(zip(d.starts, d.goals, d.speeds, strict=True)):
        s, g = complex(round(s.real), round(s.imag)), complex(round(g.real), round(g.imag))
        towards = math.degrees(math.atan2((g - s).imag, (g - s).real))
        heading = towards + (float(rng.uniform(-180, 180)) if turned and rng.random() < 0.7 else 0.0)
        priority = float(rng.choice([0.5, 1.0, 1.0, 2.0, 3.0])) if weighted else 1.0
        out.append(Uav(f"U{i + 1}", (s.real, s.imag), (g.real, g.imag), v, round(heading, 1), priority))
    return tuple(out)


def _straight_conflict(p: Params, uavs: tuple[Uav, ...], intruders: tuple[Traffic, ...]) -> bool:
    """Would every UAV flying straight at its goal at its own speed (and stopping there) lose separation?"""
    t = np.linspace(0.0, p.horizon_s, 4 * p.steps * 25 + 1)
    tracks, present = [], []
    for u in uavs:
        s, g = complex(*u.start_m), complex(*u.goal_m)
        arrive = abs(g - s) / u.speed_mps
        tracks.append(s + (g - s) * np.minimum(t / arrive, 1.0))
        present.append(t <= arrive)
    tracks += [np.asarray(complex(*x.start_m) + complex(*x.velocity_mps) * t, dtype=complex) for x in intruders]
    present += [np.ones_like(t, dtype=bool)] * len(intruders)
    for i in range(len(uavs)):
        for j in range(i + 1, len(tracks)):
            both = present[i] & present[j]
            if both.any() and np.abs(tracks[i] - tracks[j])[both].min() <= p.separation_m:
                return True
    return False


def _first_step_segments(p: Params, u: Uav) -> tuple[complex, Complex, Floats]:
    """Start, and the velocity and duration of each of the K manoeuvres of step 0."""
    speed = np.tile(np.array(p.speeds_mps), 3)
    start, goal = complex(*u.start_m), complex(*u.goal_m)
    dist = abs(goal - start)
    capture = dist <= speed * p.step_s
    heading = np.where(capture, math.atan2((goal - start).imag, (goal - start).real),
                       math.radians(u.heading_deg) + np.repeat([-1.0, 0.0, 1.0], len(p.speeds_mps)) *
                       math.radians(p.yaw_deg))
    return start, speed * np.exp(1j * heading), np.where(capture, dist / speed, p.step_s)


def _escapes(p: Params, u: Uav, intruders: tuple[Traffic, ...], depth: int, cap: int) -> bool | None:
    """Can ``u`` alone keep clear of the intruders for ``depth`` steps (or arrive)?  Exhaustive, no merging.

    None when the enumeration outgrows ``cap`` states (no answer).
    """
    speeds = np.tile(np.array(p.speeds_mps), 3)
    turn = np.repeat([-1.0, 0.0, 1.0], len(p.speeds_mps)) * math.radians(p.yaw_deg)
    goal = complex(*u.goal_m)
    pos, hdg = np.array([complex(*u.start_m)]), np.array([math.radians(u.heading_deg)])
    for k in range(depth):
        to_goal = goal - pos[:, None]
        capture = np.abs(to_goal) <= speeds * p.step_s
        heading = np.where(capture, np.angle(to_goal), hdg[:, None] + turn)
        vel = speeds * np.exp(1j * heading)
        t_end = np.where(capture, np.abs(to_goal) / speeds, p.step_s)
        ok = np.ones(capture.shape, dtype=bool)
        for x in intruders:
            xv = complex(*x.velocity_mps)
            ok &= closest_approach(pos[:, None] - (complex(*x.start_m) + xv * k * p.step_s), vel - xv,
                                   t_end) > p.separation_m
        if (ok & capture).any():
            return True
        row, col = np.nonzero(ok & ~capture)
        if row.size == 0:
            return False
        if row.size > cap:
            return None
        pos, hdg = pos[row] + vel[row, col] * p.step_s, heading[row, col]
    return True


def _first_step_assignable(p: Params, uavs: tuple[Uav, ...], intruders: tuple[Traffic, ...],
                           nodes: int) -> bool | None:
    """Is there a joint first-step manoeuvre that keeps every pair apart during step 0?  None: ``nodes`` ran out.

    A constraint problem: each UAV's K manoeuvres minus those that meet an intruder, pairwise
    tables of the pairs that stay apart; backtracking with forward checking.
    """
    segs = [_first_step_segments(p, u) for u in uavs]
    options = []
    for s, v, t in segs:
        ok = np.ones(v.size, dtype=bool)
        for x in intruders:
            xv = complex(*x.velocity_mps)
            ok &= closest_approach(np.full(v.shape, s - complex(*x.start_m)), v - xv, t) > p.separation_m
        options.append(ok)
    n = len(uavs)
    apart = {(i, j): closest_approach(np.full((segs[i][1].size, segs[j][1].size), segs[i][0] - segs[j][0]),
                                      segs[i][1][:, None] - segs[j][1][None, :],
                                      np.minimum(segs[i][2][:, None], segs[j][2][None, :])) > p.separation_m
             for i in range(n) for j in range(n) if i != j}
    changed = True
    while changed:  # arc consistency first: drop every manoeuvre that some other UAV cannot live with
        changed = False
        for (i, j), table in apart.items():
            kept = options[i] & (table & options[j][None, :]).any(axis=1)
            if (kept != options[i]).any():
                options[i], changed = kept, True
        if not all(o.any() for o in options):
            return False
    budget = [nodes]

    def search(open_: dict[int, npt.NDArray[np.bool_]]) -> bool | None:
        if not open_:
            return True
        if budget[0] <= 0:
            return None
        i = min(open_, key=lambda w: int(open_[w].sum()))
        unknown = False
        for c in np.flatnonzero(open_[i]):
            budget[0] -= 1
            rest = {w: o & apart[i, w][c] for w, o in open_.items() if w != i}
            if all(o.any() for o in rest.values()):
                found = search(rest)
                if found:
                    return True
                unknown |= found is None
        return None if unknown else False

    return search(dict(enumerate(options)))


def unsolvable(p: Params, uavs: tuple[Uav, ...], intruders: tuple[Traffic, ...], depth: int = 5,
               cap: int = 200_000) -> str | None:
    """Why no conflict-free plan can exist, proven exactly, or None when these tests cannot tell.

    1. No joint first-step manoeuvre (of all the UAVs at once) keeps every pair apart during
       step 0 (a constraint problem, solved exactly within ``cap`` expansions).
    2. A UAV that, with only the intruders about, cannot keep clear of them for ``depth``
       steps whatever it does (all ``K ** depth`` routes enumerated, unless over ``cap``).
    """
    if _first_step_assignable(p, uavs, intruders, cap) is False:
        return "no joint first-step manoeuvre keeps every pair apart during the first step"
    for u in uavs if intruders else ():
        if _escapes(p, u, intruders, depth, cap) is False:
            return f"{u.id} cannot keep clear of the intruders for {depth} steps"
    return None


def _separated_at_start(p: Params, uavs: tuple[Uav, ...], intruders: tuple[Traffic, ...]) -> bool:
    points = [complex(*u.start_m) for u in uavs]
    for i, a in enumerate(points):
        if any(abs(a - b) <= 1.02 * p.separation_m for b in points[i + 1:]):
            return False
        if any(abs(a - complex(*x.start_m)) <= 1.5 * p.separation_m for x in intruders):
            return False
    return all(u.start_m != u.goal_m for u in uavs)


def generate(seed: int, kind: str | None = None, beam: int = _BEAM, certify: bool = True) -> ResolveScenario:
    """The scenario of ``seed`` (and ``kind``, default: one drawn from the seed).

    With ``certify`` False the first draw that is a conflict, keeps separation at t = 0 and
    is not proven :func:`unsolvable` is kept, without a witness: it may still be
    unsolvable (for stress tests that must not assume it is solvable).
    """
    rng = np.random.default_rng([seed, KINDS.index(kind) if kind in KINDS else len(KINDS)])
    if kind is None:
        kind = str(rng.choice(KINDS))
    elif kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
    for attempt in range(1, _ATTEMPTS + 1):
        p = TABLE1 if kind == "box" and rng.random() < 0.5 else _draw_params(rng)
        draft = _Draft(p, rng)
        _build(kind, draft)
        uavs, intruders = _uavs(draft, kind), tuple(draft.intruders)
        if not _separated_at_start(p, uavs, intruders) or not _straight_conflict(p, uavs, intruders):
            continue
        if not certify:
            if unsolvable(p, uavs, intruders) is None:
                return ResolveScenario(kind, seed, p, uavs, intruders, None, attempt)
            continue
        witness = find_witness(p, uavs, intruders, rng, beam)
        if witness is not None:
            return ResolveScenario(kind, seed, p, uavs, intruders, witness, attempt)
    raise RuntimeError(f"no solvable {kind} scenario in {_ATTEMPTS} draws (seed {seed})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True, help="scenario file to write (TOML)")
    parser.add_argument("--kind", choices=KINDS, default=None, help="geometry (default: drawn from the seed)")
    parser.add_argument("--uncertified", action="store_true",
                        help="keep the first conflict drawn without looking for a witness (it may be unsolvable)")
    args = parser.parse_args(argv)
    scenario = generate(args.seed, args.kind, certify=not args.uncertified)
    args.out.write_text(scenario.to_toml())
    print(f"{args.out}: {scenario.kind}, {len(scenario.uavs)} UAVs, {len(scenario.intruders)} intruders, "
          f"witness delay {scenario.witness_delay_m:.0f} m", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
