"""Prioritised planning by beam search: ``improved+``'s warm start and fallback (ours, not the seed's).

The UAVs are planned one at a time, in priority order.  Each is planned against the
intruders and the UAVs already planned (fixed moving obstacles).  The UAVs still to
plan are ignored.  One UAV's plan is a beam search over the same step model as the
colony (:mod:`gcs.resolver.kinematics`): every state of the beam tries all K
manoeuvres, keeps those that stay strictly more than ``separation_m`` from every
obstacle during the step (exact closest approach), and the beam keeps one state per
cell (half the UAV's shortest step) and heading.  It keeps the ``beam`` states nearest the
goal, a share of them (the greed), and a random draw of the rest (states equally near: by a
tie rule, :func:`plan_many`).  The first manoeuvre that captures the goal ends the search (the UAV
arrives, delay 0, and leaves the airspace).  Without an arrival, the state nearest the goal
after the last step wins.  :func:`plan_many` runs several such searches (compiled:
:mod:`gcs.resolver.beam_kernel`; on several threads: :class:`Workers`); :func:`plan_pair` plans two
UAVs jointly.

When one UAV finds no conflict-free route, the plan is repaired, not restarted
(:func:`_prioritised`): the routes in its way are un-planned and queued again, and two UAVs
that block each other in either order are planned jointly.  The result is a joint choice
(steps, n) for the colony to fly and check, or None.  :func:`hinted_choice` flies the
problem's hints (the plan in flight) instead.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs.resolver import beam_kernel
from gcs.resolver.deadline import DeadlinePassedError
from gcs.resolver.kinematics import Geometry, State, advance, delays
from gcs.resolver.model import BoolArray, ComplexArray, FloatArray, IntArray, Problem
from gcs.resolver.separation import piece_min_distances, segment_min_distance
from gcs.resolver.work import charge

TIES = ("late", "early", "random")  # plan_many: how equally near states are ranked
_CELL_SHARE = 0.5  # a beam cell is this share of the UAV's shortest step
GREED = 0.75  # default share of a beam kept for the states nearest the goal (the rest: drawn at random)
_PAIR_CELLS = 1 << 12  # plan_pair: two cells and two turn counts in one key (12 + 12 + 12 + 12 + 6 + 6 bits)
_PAIR_TURNS = 1 << 6


@dataclass(frozen=True, eq=False)
class _Route:
    """One UAV's planned route: manoeuvres, and its segments per step (``t_end`` 0 once gone)."""

    choice: IntArray  # (steps,)
    pos_m: ComplexArray  # (steps,) segment starts
    vel_mps: ComplexArray  # (steps,)
    t_end_s: FloatArray  # (steps,)
    delay_m: float


def _obstacles(geom: Geometry,
               routes: list[_Route]) -> tuple[ComplexArray, ComplexArray, FloatArray, FloatArray | None]:
    """(steps, m) segment starts, velocities, ends and starts (s into the step) of the intruders and the
    routes planned so far.  The starts are None when every segment starts with its step (no intruder
    on a piecewise-linear path); otherwise each intruder contributes its pieces within the step
    (:attr:`~gcs.resolver.kinematics.Geometry.intruder_segments`)."""
    i_pos, i_vel, i_to, i_from = geom.intruder_segments
    if routes:
        r_pos = np.array([r.pos_m for r in routes])
        r_vel = np.array([r.vel_mps for r in routes])
        r_to = np.array([r.t_end_s for r in routes])
        i_pos, i_vel, i_to = np.concatenate([i_pos, r_pos]), np.concatenate([i_vel, r_vel]), \
            np.concatenate([i_to, r_to])
        if i_from is not None:
            i_from = np.concatenate([i_from, np.zeros(r_to.shape)])
    return i_pos.T, i_vel.T, i_to.T, None if i_from is None else i_from.T


def plan_one(geom: Geometry, uav: int, routes: list[_Route], beam: int, rng: np.random.Generator,
             check: Callable[[], None] | None = None, ties: str = "late", greed: float = GREED) -> _Route | None:
    """A conflict-free route for UAV ``uav`` among the intruders and ``routes``, or None (:func:`plan_many`)."""
    return plan_many(geom, [uav], [routes], beam, rng, check, [ties], [greed])[0]


def plan_many(geom: Geometry, uavs: list[int], route_sets: list[list[_Route]], beam: int, rng: np.random.Generator,
              check: Callable[[], None] | None = None, ties: list[str] | None = None,
              greed: list[float] | None = None, max_delay: list[float] | None = None,
              workers: Workers | None = None) -> list[_Route | None]:
    """Independent beam searches: for each ``t``, a conflict-free route for UAV ``uavs[t]`` among the intruders
    and ``route_sets[t]``, or None.

    Each search (the compiled :func:`gcs.resolver.beam_kernel.search`, see the module) has its own beam of
    ``beam`` states and its own seed, drawn from ``rng``, so its route depends neither on the other searches
    nor on which thread runs it.  After an arrival a route's segments have ``t_end`` 0 (gone from the airspace).

    ``ties`` (one per search, default all "late"): how states equally near the goal (to the mm) are
    ranked; they are common, since the same turns in another order reach the same point.  "late"
    prefers the state that made its turns latest (the sum of step x |turn|), "early" the earliest,
    "random" a random one.  The choice shapes the route a lot (and so its effect on the UAVs
    planned after it), so improved+ varies it between its warm starts and tries.  ``greed`` (one per
    search, in [0, 1], default :data:`GREED`): the share of the beam kept for the states nearest
    the goal; the rest is a random draw of the others.  ``max_delay`` (one per search, default none):
    states that cannot end within that distance of the goal are dropped.
    ``check`` (improved+'s deadline, :mod:`gcs.resolver.deadline`) is called before each search, or once
    before all of them when ``workers`` share them out: it may raise ``DeadlinePassedError``.
    ``workers`` (:class:`Workers`): run the searches on its threads too; the routes are the same.
    """
    n_try = len(uavs)
    if n_try < 1 or len(route_sets) != n_try:
        raise ValueError(f"plan_many: at least one search, one route set each (got {n_try}, {len(route_sets)})")
    modes = ["late"] * n_try if ties is None else list(ties)
    if len(modes) != n_try or not set(modes) <= set(TIES):
        raise ValueError(f"plan_many: ties must be one of {', '.join(TIES)} per search (got {modes!r})")
    shares = [GREED] * n_try if greed is None else list(greed)
    if len(shares) != n_try or not all(0.0 <= g <= 1.0 for g in shares):
        raise ValueError(f"plan_many: greed must be a share in [0, 1] per search (got {shares!r})")
    turn_step = np.repeat(np.array([-1, 0, 1], dtype=np.int64), geom.k // 3)
    seeds = rng.integers(0, 1 << 62, n_try)

    def job(t: int) -> tuple[Any, ...]:
        uav = uavs[t]
        o_pos, o_vel, o_to, o_from = _obstacles(geom, route_sets[t])
        speed = geom.speed_mps[uav]
        return (complex(geom.start_m[uav]), float(geom.heading0_rad[uav]), complex(geom.goal_m[uav]), speed,
                geom.turn_rad, turn_step, geom.step_s, geom.separation_m,
                float(speed.min()) * geom.step_s * _CELL_SHARE, beam, int(beam * shares[t]),
                {"late": -1, "early": 1, "random": 0}[modes[t]], int(seeds[t]),
                np.inf if max_delay is None else max_delay[t], o_pos, o_vel,
                np.zeros(o_to.shape) if o_from is None else o_from, o_to)

    if workers is None or workers.threads < 2 or n_try < 2:
        results = []
        for t in range(n_try):
            if check is not None:
                check()
            results.append(beam_kernel.search(*job(t)))
    else:
        if check is not None:
            check()
        results = workers.run(beam_kernel.search, [job(t) for t in range(n_try)])
    out: list[_Route | None] = []
    for status, choice, pos, vel, t_end, delay, evals in results:
        charge(evals)
        out.append(_Route(choice, pos, vel, t_end, delay) if status else None)
    return out


class Workers:
    """Threads for independent beam searches (the compiled search releases the GIL, so two run on two cores):
    ``threads - 1`` of them in ``pool``, and the caller's own.  Results come back in the order of the jobs,
    whichever thread ran each, so a plan does not depend on the thread count."""

    def __init__(self, pool: Executor | None, threads: int) -> None:
        self.pool, self.threads = pool, threads if pool is not None else 1

    def run(self, fn: Callable[..., Any], jobs: list[tuple[Any, ...]]) -> list[Any]:
        """``[fn(*j) for j in jobs]``, the jobs dealt round-robin to the threads."""
        if self.pool is None or self.threads < 2 or len(jobs) < 2:
            return [fn(*j) for j in jobs]
        share = min(self.threads, len(jobs))
        futures = [self.pool.submit(lambda part: [fn(*j) for j in part], jobs[s::share]) for s in range(1, share)]
        mine = [fn(*j) for j in jobs[0::share]]
        parts = [mine, *(f.result() for f in futures)]
        return [parts[i % share][i // share] for i in range(len(jobs))]


def plan_pair(geom: Geometry, a: int, b: int, routes: list[_Route], beam: int, rng: np.random.Generator,
              check: Callable[[], None] | None = None) -> tuple[_Route, _Route] | None:
    """Conflict-free routes for UAVs ``a`` and ``b`` planned jointly among the intruders and ``routes``, or None.

    A beam search over joint states: each step tries all K x K pairs of manoeuvres, keeps those
    where each UAV stays clear of the obstacles and the two of each other (exact closest
    approach), one joint state per pair of cells and headings, and the ``beam`` nearest their
    goals (the weighted sum of the two distances: a share :data:`GREED` of them, and a random draw of the rest).
    The first joint state in which both have arrived ends the search.  For the two that no
    sequential order can plan (each one's route blocks every route of the other).
    """
    k_count, step_s, sep = geom.k, geom.step_s, geom.separation_m
    o_pos, o_vel, o_to, o_from = _obstacles(geom, routes)
    o_from = np.zeros_like(o_to) if o_from is None else o_from
    o_live, o_run = o_to > o_from, o_vel * (o_to - o_from)
    turn_step = np.repeat([-1, 0, 1], k_count // 3)
    w = geom.weight[[a, b]]
    cell = float(min(geom.speed_mps[a].min(), geom.speed_mps[b].min())) * step_s / 2.0
    # per UAV x (0: a, 1: b): position, heading, turn count, still flying; (B,) each
    pos = [geom.start_m[[a]], geom.start_m[[b]]]
    hdg = [geom.heading0_rad[[a]], geom.heading0_rad[[b]]]
    turns = [np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)]
    flying = [np.ones(1, dtype=bool), np.ones(1, dtype=bool)]
    history: list[tuple[IntArray, IntArray, IntArray, list[ComplexArray], list[ComplexArray], list[FloatArray]]] = []
    end: int | None = None
    for k in range(geom.steps):
        if check is not None:
            check()
        vel, t_end, ok, capture = [], [], [], []
        for x, u in enumerate((a, b)):
            speed = geom.speed_mps[u]
            to_goal = geom.goal_m[u] - pos[x]
            dist = np.abs(to_goal)
            cap = (dist[:, None] <= speed * step_s) & flying[x][:, None]
            v = np.where(cap, speed * np.exp(1j * np.angle(to_goal))[:, None],
                         np.exp(1j * hdg[x])[:, None] * (speed * np.exp(1j * geom.turn_rad)))
            te = np.where(cap, dist[:, None] / speed, step_s)
            v, te = np.where(flying[x][:, None], v, 0.0), np.where(flying[x][:, None], te, 0.0)
            rows = pos[x].size
            clear = _clear(geom, pos[x], v, te, np.full(rows, float(speed.max()) * step_s),
                           np.broadcast_to(o_pos[k], (rows, o_pos.shape[1])),
                           np.broadcast_to(o_vel[k], (rows, o_vel.shape[1])),
                           np.broadcast_to(o_to[k], (rows, o_to.shape[1])),
                           np.broadcast_to(o_from[k], (rows, o_from.shape[1])),
                           np.broadcast_to(o_live[k], (rows, o_live.shape[1])),
                           np.broadcast_to(o_run[k], (rows, o_run.shape[1])))
            clear &= flying[x][:, None] | (np.arange(k_count) == 0)  # one gone: its manoeuvre 0 stands for "gone"
            vel.append(v)
            t_end.append(te)
            ok.append(clear)
            capture.append(cap)
        both = np.minimum(t_end[0][:, :, None], t_end[1][:, None, :])  # (B, K, K)
        d = segment_min_distance((pos[0] - pos[1])[:, None, None], vel[0][:, :, None] - vel[1][:, None, :], both)
        joint = ok[0][:, :, None] & ok[1][:, None, :] & ((d > sep) | (both <= 0.0))
        done = ((capture[0] | ~flying[0][:, None])[:, :, None] & (capture[1] | ~flying[1][:, None])[:, None, :])
        hit = np.flatnonzero((joint & done).ravel())
        flat = np.flatnonzero((joint & ~done).ravel())
        if hit.size:
            flat, end = hit[:1], 0
        if flat.size == 0:
            return None
        row, rest = flat // (k_count * k_count), flat % (k_count * k_count)
        col = [rest // k_count, rest % k_count]
        nxt, nh, nt, nf = [], [], [], []
        for x, u in enumerate((a, b)):
            c = col[x]
            moved = pos[x][row] + vel[x][row, c] * t_end[x][row, c]
            cap = capture[x][row, c]
            nxt.append(np.where(cap, geom.goal_m[u], moved))
            nh.append(hdg[x][row] + np.where(flying[x][row], geom.turn_rad[c], 0.0))
            nt.append(turns[x][row] + np.where(flying[x][row], turn_step[c], 0))
            nf.append(flying[x][row] & ~cap)
        if end is None:
            gap = (w[0] * np.where(nf[0], np.abs(geom.goal_m[a] - nxt[0]), 0.0)
                   + w[1] * np.where(nf[1], np.abs(geom.goal_m[b] - nxt[1]), 0.0))
            order = np.argsort(gap, kind="stable")
            cells = [(np.round(z.real / cell).astype(np.int64) % _PAIR_CELLS) * _PAIR_CELLS
                     + np.round(z.imag / cell).astype(np.int64) % _PAIR_CELLS for z in nxt]
            key = ((cells[0] * _PAIR_CELLS * _PAIR_CELLS + cells[1]) * _PAIR_TURNS
                   + nt[0] % _PAIR_TURNS) * _PAIR_TURNS + nt[1] % _PAIR_TURNS
            _, first = np.unique(key[order], return_index=True)
            keep = _beam(order[np.sort(first)], np.zeros(first.size, dtype=np.int64), beam, rng,
                         np.array([int(beam * GREED)]))
        else:
            keep = np.arange(1)
        history.append((row[keep], col[0][keep], col[1][keep],
                        [pos[0][row[keep]], pos[1][row[keep]]],
                        [vel[0][row[keep], col[0][keep]], vel[1][row[keep], col[1][keep]]],
                        [t_end[0][row[keep], col[0][keep]], t_end[1][row[keep], col[1][keep]]]))
        pos, hdg, turns, flying = ([z[keep] for z in nxt], [z[keep] for z in nh], [z[keep] for z in nt],
                                   [z[keep] for z in nf])
        if end is not None:
            break
    if end is None:
        gap = (w[0] * np.where(flying[0], np.abs(geom.goal_m[a] - pos[0]), 0.0)
               + w[1] * np.where(flying[1], np.abs(geom.goal_m[b] - pos[1]), 0.0))
        end = int(np.argmin(gap))
    out = []
    for x, u in enumerate((a, b)):
        choice = np.full(geom.steps, k_count // 2, dtype=np.int64)
        seg_pos = np.zeros(geom.steps, dtype=complex)
        seg_vel = np.zeros(geom.steps, dtype=complex)
        seg_t = np.zeros(geom.steps)
        idx = end
        for k in range(len(history) - 1, -1, -1):
            parent, ca, cb, p_, v_, t_ = history[k]
            if t_[x][idx] > 0.0:
                choice[k], seg_pos[k], seg_vel[k], seg_t[k] = (ca, cb)[x][idx], p_[x][idx], v_[x][idx], t_[x][idx]
            idx = int(parent[idx])
        delay = 0.0 if not flying[x][end] else float(np.abs(geom.goal_m[u] - pos[x][end]))
        out.append(_Route(choice, seg_pos, seg_vel, seg_t, delay))
    return out[0], out[1]


def _beam(keep: IntArray, group: IntArray, beam: int, rng: np.random.Generator, nearest: IntArray) -> IntArray:
    """Of ``keep`` (grouped by search, ``group`` ascending, nearest the goal first within each), each search's
    ``nearest[group]`` nearest and a random ``beam - nearest[group]`` of the rest, in the same order."""
    if keep.size <= beam:
        return keep
    starts = np.flatnonzero(np.concatenate([[True], group[1:] != group[:-1]]))
    rank = np.arange(keep.size) - np.repeat(starts, np.diff(np.append(starts, keep.size)))
    near = rank < nearest[group]
    rest = np.flatnonzero(~near)
    pick = rest[np.lexsort((rng.random(rest.size), group[rest]))]  # the rest of each search, shuffled
    g = group[pick]
    pstarts = np.flatnonzero(np.concatenate([[True], g[1:] != g[:-1]])) if pick.size else pick
    prank = np.arange(pick.size) - np.repeat(pstarts, np.diff(np.append(pstarts, pick.size)))
    chosen = np.concatenate([np.flatnonzero(near), pick[prank < beam - nearest[g]]])
    out: IntArray = keep[np.sort(chosen)]
    return out


def _clear(geom: Geometry, pos: ComplexArray, vel: ComplexArray, t_end: FloatArray, reach_m: FloatArray,
           o_pos: ComplexArray, o_vel: ComplexArray, o_to: FloatArray, o_from: FloatArray, o_live: BoolArray,
           o_run: ComplexArray) -> BoolArray:
    """(B, K) whether each state's manoeuvre (segment ``pos + vel t``, ``t`` in ``[0, t_end]``) keeps
    separation from every live obstacle segment of its own (row ``b`` of the (B, M) ``o_*``: at ``o_pos``
    at ``o_from`` s into the step, flying ``o_vel`` until ``o_to``; ``o_run`` = ``o_vel (o_to - o_from)``).

    Exact, with a screen: a state stays within ``reach_m`` (B,) of ``pos`` during the step and an
    obstacle on its segment, so a pair whose point-to-segment distance exceeds ``separation +
    reach`` keeps separation without being measured.  Only the other pairs are measured (exact
    closest approach), all of a state's K manoeuvres at once.
    """
    ok = np.ones(vel.shape, dtype=bool)
    if o_pos.shape[1] == 0:
        return ok
    w = pos[:, None] - o_pos  # (B, M) from each obstacle segment's start to the state
    run2 = o_run.real ** 2 + o_run.imag ** 2
    along = np.clip((w.real * o_run.real + w.imag * o_run.imag) / np.where(run2 > 0.0, run2, 1.0), 0.0, 1.0)
    near = o_live & (np.abs(w - along * o_run) <= geom.separation_m + reach_m[:, None])
    b, j = np.nonzero(near)  # row-major: b ascending
    if b.size == 0:
        return ok
    d = piece_min_distances(pos[b, None, None], vel[b][..., None], t_end[b][..., None], o_pos[b, j, None, None],
                            o_vel[b, j, None, None], o_from[b, j, None, None], o_to[b, j, None, None])  # (P, K)
    first = np.flatnonzero(np.concatenate([[True], b[1:] != b[:-1]]))
    ok[b[first]] = np.minimum.reduceat(d, first, axis=0) > geom.separation_m
    return ok


def _prioritised(geom: Geometry, order: list[int], beam: int, rng: np.random.Generator,
                 out_of_time: Callable[[], bool], check: Callable[[], None] | None, ties: str = "late",
                 greed: float = GREED) -> IntArray | None:
    """Plan the UAVs in ``order``, each against those planned so far.

    A UAV that finds no route among them is planned against the intruders and the UAVs it
    must yield to alone, and the other routes that its new route conflicts with are un-planned
    and queued again (at the end): a repair, not a restart.  A UAV bumped so yields to the one
    that bumped it from then on (so two seldom bump each other for ever); one that cannot keep
    clear even of those is planned against the intruders alone and yields to no one.  At most
    ``3 n + 2`` beam searches; None when they run out, or when a UAV cannot keep clear of the
    intruders.
    """
    routes: dict[int, _Route] = {}
    yields: dict[int, set[int]] = {i: set() for i in order}
    queue = list(order)
    searches = 3 * geom.n + 2
    while queue:
        if out_of_time() or searches <= 0:
            return None
        i = queue.pop(0)
        searches -= 1
        route = plan_one(geom, i, list(routes.values()), beam, rng, check, ties, greed)
        if route is None:
            searches -= 1
            route = plan_one(geom, i, [routes[u] for u in routes if u in yields[i]], beam, rng, check, ties, greed)
            placed: list[tuple[int, _Route]] = [(i, route)] if route is not None else []
            if route is None:  # not even among those: jointly with the one in its way, or alone
                searches -= 2
                placed = _with_partner(geom, i, routes, yields, beam, rng, check, ties, greed)
                if not placed:
                    searches -= 1
                    yields[i].clear()
                    route = plan_one(geom, i, [], beam, rng, check, ties, greed)
                    if route is None:
                        return None
                    placed = [(i, route)]
            for v, r in placed:
                routes[v] = r
                for u in _conflicting(geom, r, {u: x for u, x in routes.items()
                                               if u not in yields[i] and u not in (i, v)}):
                    del routes[u]
                    yields[u].add(v)
                    queue.append(u)
            continue
        routes[i] = route
    choice = np.empty((geom.steps, geom.n), dtype=np.int64)
    for i, r in routes.items():
        choice[:, i] = r.choice
    return choice


def _with_partner(geom: Geometry, i: int, routes: dict[int, _Route], yields: dict[int, set[int]], beam: int,
                  rng: np.random.Generator, check: Callable[[], None] | None,
                  ties: str = "late", greed: float = GREED) -> list[tuple[int, _Route]]:
    """UAV ``i`` planned jointly (:func:`plan_pair`) with the UAV ``j`` it yields to whose route blocks
    its route alone, against the others it yields to: ``[(i, route), (j, route)]``, or ``[]`` when there
    is no such UAV or no joint plan."""
    mine = [u for u in routes if u in yields[i]]
    alone = plan_one(geom, i, [], beam, rng, check, ties, greed)
    blocking = [] if alone is None else _conflicting(geom, alone, {u: routes[u] for u in mine})
    if not blocking:
        return []
    j = blocking[0]
    pair = plan_pair(geom, i, j, [routes[u] for u in mine if u != j], beam, rng, check)
    return [] if pair is None else [(i, pair[0]), (j, pair[1])]


def _conflicting(geom: Geometry, route: _Route, routes: dict[int, _Route]) -> list[int]:
    """The UAVs of ``routes`` whose route loses separation with ``route`` in some step (exact), in key order."""
    if not routes:
        return []
    keys = list(routes)
    hit = losing(route, np.array([routes[u].pos_m for u in keys]), np.array([routes[u].vel_mps for u in keys]),
                 np.array([routes[u].t_end_s for u in keys]), geom.separation_m)
    return [u for u, h in zip(keys, hit.tolist(), strict=True) if h]


def losing(route: _Route, pos_m: ComplexArray, vel_mps: ComplexArray, t_end_s: FloatArray,
           separation_m: float) -> BoolArray:
    """(r,): whether each of r routes, given as (r, steps) segment starts, velocities and ends, loses separation
    with ``route`` in some step (exact closest approach; a step in which either has gone does not count)."""
    t_end = np.minimum(t_end_s, route.t_end_s[None, :])
    d = segment_min_distance(route.pos_m[None, :] - pos_m, route.vel_mps[None, :] - vel_mps, t_end)
    return np.asarray(((d <= separation_m) & (t_end > 0)).any(axis=1), dtype=bool)


def sequential_plans(geom: Geometry, beam: int, rng: np.random.Generator, out_of_time: Callable[[], bool],
                     starts: int = 1, check: Callable[[], None] | None = None,
                     another: Callable[[], bool] | None = None) -> list[IntArray]:
    """Joint choices (steps, n) by prioritised planning from up to ``starts`` first orders (see the module).

    The starts are: highest priority first, and among equal priorities the given order, then the
    shortest trip first (ties "late", greed :data:`GREED`: :func:`plan_many`), then the longest
    first (ties "late", greed 0.5), then the given order again (ties "random", greed 0.5).  When ``check`` raises
    ``DeadlinePassedError`` (checked at every step of every beam search), the plans found so far.
    ``another``, when given, is asked before each order after the first: False ends the warm start
    there (improved+ under a deadline: a second order only while the first were cheap).  A plan
    with zero delay ends it too.
    """
    trip = np.abs(geom.goal_m - geom.start_m)
    plans = [(np.arange(geom.n), "late", GREED), (trip, "late", GREED), (-trip, "late", 0.5),
             (np.arange(geom.n), "random", 0.5)]
    found: list[IntArray] = []
    for m, (key, ties, greed) in enumerate(plans[:starts]):
        if m and found and another is not None and not another():
            break
        order = [int(i) for i in np.lexsort((np.arange(geom.n), key, -geom.weight))]
        try:
            choice = _prioritised(geom, order, beam, rng, out_of_time, check, ties, greed)
        except DeadlinePassedError:
            break
        if choice is not None:
            found.append(choice)
            if all(r.delay_m == 0.0 for r in routes_of(geom, choice)):
                break  # zero delay: no other start can beat it
    return found


def routes_of(geom: Geometry, choice: IntArray) -> list[_Route]:
    """Every UAV's route when the joint choice (steps, n) is flown, with its delay."""
    state = State.initial(geom, 1)
    pos, vel, t_end = [], [], []
    for k in range(geom.steps):
        move = advance(geom, state, choice[None, k])
        pos.append(move.start.pos_m[0])
        vel.append(move.vel_mps[0])
        t_end.append(move.t_end_s[0])
        state = move.end
    p, v, t = np.stack(pos), np.stack(vel), np.stack(t_end)
    late = delays(geom, state)[0]
    return [_Route(choice[:, i], p[:, i], v[:, i], t[:, i], float(late[i])) for i in range(geom.n)]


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


def hinted_choice(geom: Geometry, problem: Problem) -> IntArray | None:
    """The joint choice (steps, n) that flies ``problem.hints`` in the step model (see
    :class:`~gcs.resolver.model.Hint`), or None when no UAV of the problem has a hint.

    Each step's heading change is rounded to the nearest manoeuvre (-yaw, straight, +yaw: at
    most one yaw per step) and the speed to the UAV's nearest option; without a hint (or past
    its end), the UAV turns towards its goal at its top speed.
    """
    hints = {h.id: h for h in problem.hints}
    if not any(u.id in hints for u in problem.uavs):
        return None
    s_count = geom.k // 3
    yaw = float(geom.turn_rad[-1])
    state = State.initial(geom, 1)
    choice = np.empty((geom.steps, geom.n), dtype=np.int64)
    for k in range(geom.steps):
        for i, u in enumerate(problem.uavs):
            h = hints.get(u.id)
            if h is not None and k < len(h.heading_rad):
                want, speed = h.heading_rad[k], h.speed_mps[k]
            else:
                want, speed = float(np.angle(geom.goal_m[i] - state.pos_m[0, i])), float(geom.top_speed_mps[i])
            off = (want - float(state.heading_rad[0, i]) + np.pi) % (2 * np.pi) - np.pi
            turn = int(np.clip(np.round(off / yaw), -1, 1)) + 1
            choice[k, i] = turn * s_count + int(np.argmin(np.abs(geom.speed_mps[i, :s_count] - speed)))
        state = advance(geom, state, choice[None, k]).end
    return choice
