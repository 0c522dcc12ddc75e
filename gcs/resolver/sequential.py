"""Prioritised planning by beam search: ``improved+``'s warm start and fallback (ours, not the seed's).

The UAVs are planned one at a time, in priority order.  Each is planned against the
intruders and the UAVs already planned (fixed moving obstacles).  The UAVs still to
plan are ignored.  One UAV's plan is a beam search over the same step model as the
colony (:mod:`gcs.resolver.kinematics`): every state of the beam tries all K
manoeuvres, keeps those that stay strictly more than ``separation_m`` from every
obstacle during the step (exact closest approach), and the beam keeps one state per
cell (half the UAV's shortest step) and heading.  It keeps the ``beam`` states nearest the
goal, half of them, and a random half of the rest.  The first manoeuvre that captures
the goal ends the search (the UAV arrives, delay 0, and leaves the airspace).  Without
an arrival, the state nearest the goal after the last step wins.

When one UAV finds no conflict-free route, it moves to the front of the order, and the
planning starts again (at most ``n + 2`` orders).  The result is a joint choice
(steps, n) for the colony to fly and check, or None.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gcs.resolver.deadline import DeadlinePassedError
from gcs.resolver.kinematics import Geometry, State, advance
from gcs.resolver.model import ComplexArray, FloatArray, IntArray
from gcs.resolver.separation import piece_min_distances, segment_min_distance

_KEY_RANGE = 1 << 20  # cell indices and turn counts are packed into one int64 key


@dataclass(frozen=True, eq=False)
class _Route:
    """One UAV's planned route: manoeuvres, and its segments per step (``t_end`` 0 once gone)."""

    choice: IntArray  # (steps,)
    pos_m: ComplexArray  # (steps,) segment starts
    vel_mps: ComplexArray  # (steps,)
    t_end_s: FloatArray  # (steps,)
    delay_m: float


@dataclass(frozen=True, eq=False)
class _Layer:
    """The beam after one step: each state's parent (in the previous layer), manoeuvre and segment."""

    parent: IntArray
    choice: IntArray
    pos_m: ComplexArray
    vel_mps: ComplexArray
    t_end_s: FloatArray

    @classmethod
    def of(cls, row: IntArray, col: IntArray, pos: ComplexArray, vel: ComplexArray, t_end: FloatArray) -> _Layer:
        return cls(row, col, pos[row], vel[row, col], t_end[row, col])


def _obstacles(geom: Geometry,
               routes: list[_Route]) -> tuple[ComplexArray, ComplexArray, FloatArray, FloatArray | None]:
    """(steps, m) segment starts, velocities, ends and starts (s into the step) of the intruders and the
    routes planned so far.  The starts are None when every segment starts with its step (no intruder
    on a piecewise-linear path); otherwise each intruder contributes its pieces within the step."""
    k = np.arange(geom.steps)[:, None]
    q = geom.intruder_start_m.shape[0]
    pieces = geom.intruder_pieces
    pos = [geom.intruder_start_m[None, :] + geom.intruder_velocity_mps[None, :] * (k * geom.step_s)]
    vel = [np.broadcast_to(geom.intruder_velocity_mps, (geom.steps, q))]
    t_end = [np.full((geom.steps, q), geom.step_s)]
    t_from: list[FloatArray] | None = None
    if pieces is not None:  # the constant-velocity intruders as they are, those with legs by their pieces
        cv = pieces.constant
        pos, vel, t_end = [pos[0][:, cv], pieces.pos_m.reshape(geom.steps, -1)], \
            [vel[0][:, cv], pieces.vel_mps.reshape(geom.steps, -1)], \
            [t_end[0][:, cv], pieces.t_to_s.reshape(geom.steps, -1)]
        t_from = [np.zeros((geom.steps, cv.size)), pieces.t_from_s.reshape(geom.steps, -1)]
    for r in routes:
        pos.append(r.pos_m[:, None])
        vel.append(r.vel_mps[:, None])
        t_end.append(r.t_end_s[:, None])
        if t_from is not None:
            t_from.append(np.zeros((geom.steps, 1)))
    return (np.concatenate(pos, axis=1), np.concatenate(vel, axis=1), np.concatenate(t_end, axis=1),
            None if t_from is None else np.concatenate(t_from, axis=1))


def plan_one(geom: Geometry, uav: int, routes: list[_Route], beam: int, rng: np.random.Generator,
             check: Callable[[], None] | None = None) -> _Route | None:
    """A conflict-free route for UAV ``uav`` among the intruders and ``routes``, or None.

    After an arrival its segments have ``t_end`` 0 (gone from the airspace).  ``check`` (improved+'s
    deadline, :mod:`gcs.resolver.deadline`) is called before each step: it may raise ``DeadlinePassedError``.
    """
    obs_pos, obs_vel, obs_t, obs_from = _obstacles(geom, routes)
    goal, k_count = geom.goal_m[uav], geom.k
    speed = geom.speed_mps[uav]  # (K,) this UAV's options, within its limit
    reach = speed * geom.step_s
    s_count = k_count // 3
    turn_step = np.repeat([-1, 0, 1], s_count)
    cell = float(speed.min()) * geom.step_s / 2.0
    pos, hdg, turns = np.array([geom.start_m[uav]]), np.array([geom.heading0_rad[uav]]), np.array([0])
    history: list[_Layer] = []
    arrived = False
    for k in range(geom.steps):
        if check is not None:
            check()
        to_goal = goal - pos[:, None]  # (B, 1)
        dist = np.abs(to_goal)
        capture = dist <= reach  # (B, K)
        heading = np.where(capture, np.angle(to_goal), hdg[:, None] + geom.turn_rad)
        vel: ComplexArray = np.asarray(speed * np.exp(1j * heading), dtype=complex)
        t_end = np.where(capture, dist / speed, geom.step_s)
        if obs_from is None:
            live = obs_t[k] > 0
            d = segment_min_distance(pos[:, None, None] - obs_pos[k, live], vel[..., None] - obs_vel[k, live],
                                     np.minimum(t_end[..., None], obs_t[k, live]))
            ok = np.asarray((d > geom.separation_m).all(axis=-1), dtype=bool)
        else:  # obstacle segments that start inside the step (an intruder's velocity changes there)
            live = obs_t[k] > obs_from[k]
            d = piece_min_distances(pos[:, None, None], vel[..., None], t_end[..., None], obs_pos[k, live],
                                    obs_vel[k, live], obs_from[k, live], obs_t[k, live])
            ok = np.asarray(d > geom.separation_m, dtype=bool)
        arrive = np.flatnonzero((capture & ok).ravel())
        if arrive.size:
            history.append(_Layer.of(arrive[:1] // k_count, arrive[:1] % k_count, pos, vel, t_end))
            arrived = True
            break
        flat = np.flatnonzero((ok & ~capture).ravel())
        if flat.size == 0:
            return None
        row, col = flat // k_count, flat % k_count
        nxt = pos[row] + vel[row, col] * geom.step_s
        nturn = turns[row] + turn_step[col]
        order = np.argsort(np.abs(goal - nxt), kind="stable")
        key = ((np.round(nxt.real / cell).astype(np.int64) % _KEY_RANGE) * _KEY_RANGE
               + np.round(nxt.imag / cell).astype(np.int64) % _KEY_RANGE) * _KEY_RANGE + nturn % _KEY_RANGE
        _, first = np.unique(key[order], return_index=True)
        keep = order[np.sort(first)]  # one state per cell and heading, nearest the goal first
        if keep.size > beam:  # the nearest half, and a random half of the rest
            keep = np.concatenate([keep[:beam // 2], rng.choice(keep[beam // 2:], beam - beam // 2, replace=False)])
        history.append(_Layer.of(row[keep], col[keep], pos, vel, t_end))
        pos, hdg, turns = nxt[keep], heading[row[keep], col[keep]], nturn[keep]
    end = 0 if arrived else int(np.argmin(np.abs(goal - pos)))
    delay = 0.0 if arrived else float(np.abs(goal - pos[end]))
    return _backtrack(geom, history, end, delay)


def _backtrack(geom: Geometry, history: list[_Layer], end: int, delay: float) -> _Route:
    steps = geom.steps
    choice = np.full(steps, geom.k // 2, dtype=np.int64)  # after arrival: never flown
    pos = np.zeros(steps, dtype=complex)
    vel = np.zeros(steps, dtype=complex)
    t_end = np.zeros(steps)
    idx = end
    for k in range(len(history) - 1, -1, -1):
        layer = history[k]
        choice[k], pos[k], vel[k], t_end[k] = (layer.choice[idx], layer.pos_m[idx], layer.vel_mps[idx],
                                               layer.t_end_s[idx])
        idx = int(layer.parent[idx])
    return _Route(choice, pos, vel, t_end, delay)


def _prioritised(geom: Geometry, order: list[int], beam: int, rng: np.random.Generator,
                 out_of_time: Callable[[], bool], check: Callable[[], None] | None) -> IntArray | None:
    """Plan the UAVs in ``order``; a UAV that finds no route moves to the front (at most ``n + 2`` orders)."""
    for _ in range(geom.n + 2):
        routes: list[_Route] = []
        for i in order:
            if out_of_time():
                return None
            route = plan_one(geom, i, routes, beam, rng, check)
            if route is None:
                order = [i] + [j for j in order if j != i]
                break
            routes.append(route)
        else:
            choice = np.empty((geom.steps, geom.n), dtype=np.int64)
            for i, r in zip(order, routes, strict=True):
                choice[:, i] = r.choice
            return choice
    return None


def sequential_plans(geom: Geometry, beam: int, rng: np.random.Generator, out_of_time: Callable[[], bool],
                     starts: int = 1, check: Callable[[], None] | None = None) -> list[IntArray]:
    """Joint choices (steps, n) by prioritised planning from up to ``starts`` first orders (see the module).

    The orders are: highest priority first, and among equal priorities the given order,
    then the shortest trip first, then the longest first.  When ``check`` raises
    ``DeadlinePassedError`` (checked at every step of every beam search), the plans found so far.
    """
    trip = np.abs(geom.goal_m - geom.start_m)
    keys = [np.arange(geom.n), trip, -trip]
    found: list[IntArray] = []
    for key in keys[:starts]:
        order = [int(i) for i in np.lexsort((np.arange(geom.n), key, -geom.weight))]
        try:
            choice = _prioritised(geom, order, beam, rng, out_of_time, check)
        except DeadlinePassedError:
            break
        if choice is not None:
            found.append(choice)
    return found


def routes_of(geom: Geometry, choice: IntArray) -> list[_Route]:
    """Every UAV's route when the joint choice (steps, n) is flown."""
    state = State.initial(geom, 1)
    pos, vel, t_end = [], [], []
    for k in range(geom.steps):
        move = advance(geom, state, choice[None, k])
        pos.append(move.start.pos_m[0])
        vel.append(move.vel_mps[0])
        t_end.append(move.t_end_s[0])
        state = move.end
    p, v, t = np.stack(pos), np.stack(vel), np.stack(t_end)
    return [_Route(choice[:, i], p[:, i], v[:, i], t[:, i], 0.0) for i in range(geom.n)]


def replan(geom: Geometry, choice: IntArray, uav: int, beam: int, rng: np.random.Generator,
           check: Callable[[], None] | None = None) -> IntArray | None:
    """The joint choice with UAV ``uav`` re-planned by beam search against all the others as they are, or None.

    ``check`` as for :func:`plan_one` (``DeadlinePassedError`` propagates).
    """
    routes = routes_of(geom, choice)
    route = plan_one(geom, uav, routes[:uav] + routes[uav + 1:], beam, rng, check)
    if route is None:
        return None
    out = choice.copy()
    out[:, uav] = route.choice
    return out
