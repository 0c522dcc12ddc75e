"""``improved+``'s large-neighbourhood search on a conflict-free joint plan (issue 10; ours, not the seed's).

Each try frees a few UAVs (at most ``lns_free``) and re-plans them one at a time, in a random
order, by the beam search of :mod:`gcs.resolver.sequential` (beam ``lns_beam``, a tie rule drawn
per try: "late" or "random") against the intruders, the routes of the UAVs not freed and those of
the freed ones re-planned so far.  A try stops as soon as its partial objective (the fixed UAVs'
delays plus the re-planned ones') exceeds the current one, since delays only add.

``lns_batch`` tries run together: the r-th re-planning of every try is one
:func:`~gcs.resolver.sequential.plan_many` call, whose searches the threads share
(:class:`~gcs.resolver.sequential.Workers`).  Of a batch, the best joint plan whose
objective (sum w_i D_i, Eq. 7) is no worse than the current one is kept; equal plans are kept
too, so the search drifts across plateaus.

Which UAVs are freed, per try (seeded):

* with probability 0.6, when some UAV is delayed: a delayed UAV (drawn in proportion to its
  weighted delay) and then, half of the time, the UAVs that its route alone (among the
  intruders only, planned once per UAV) conflicts with, re-planned after it so that they make
  way (at most ``k - 1`` of them; in fleets of at most 16, a quarter of the time all of them,
  so that a UAV blocked by several can have its whole way cleared at once); otherwise those
  that come nearest to it at a common step (drawn among its ``2 k`` nearest), in a random order;
* otherwise ``k`` UAVs drawn uniformly.

``k`` is drawn uniformly from ``1..lns_free``.  Every route is conflict-free against the fixed
ones by construction (exact closest approach per step), so every kept plan is conflict-free;
the caller re-checks the result all the same.

The search ends at zero objective, after ``lns_tries`` tries, after ``lns_patience`` tries
without a strict improvement, when ``out_of_time`` says so (deadline or work budget, asked
before each batch), or when ``check`` raises :class:`~gcs.resolver.deadline.DeadlinePassedError`
inside a beam search (the batch is dropped).  The best plan so far is returned in every case.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gcs.resolver.deadline import DeadlinePassedError
from gcs.resolver.kinematics import Geometry
from gcs.resolver.model import BoolArray, ComplexArray, FloatArray, IntArray, ResolverParams
from gcs.resolver.sequential import GREED, Workers, _Route, losing, plan_many, routes_of

_NEAR_SHARE = 0.6  # share of tries built around a delayed UAV
_BLOCKER_SHARE = 0.5  # of those, the share that frees the UAVs in the way of its route alone
_MAKE_WAY_SHARE = 0.25  # of those, the share that frees all of them (small fleets only)
_MAKE_WAY_MAX_N = 16
_TIE = 1e-9  # objectives this close (relative) are equal


def improve(geom: Geometry, params: ResolverParams, choice: IntArray, rng: np.random.Generator,
            out_of_time: Callable[[], bool], check: Callable[[], None] | None = None,
            workers: Workers | None = None) -> tuple[IntArray, int]:
    """A joint choice (steps, n) no worse than the conflict-free ``choice``, and the tries spent (see the module)."""
    routes = routes_of(geom, choice)
    n, w = geom.n, geom.weight
    current = _objective(routes, w)
    fleet = _Fleet.of(geom, routes)
    stale = tries = 0
    alone: list[_Route | None] = [None] * n  # each UAV's route among the intruders alone, once it is delayed
    try:
        while (current > 0.0 and tries < params.lns_tries and stale < params.lns_patience
               and not out_of_time()):
            todo = [i for i, r in enumerate(routes) if r.delay_m > 0 and alone[i] is None]
            if todo:
                found = plan_many(geom, todo, [[] for _ in todo], params.lns_beam, rng, check, workers=workers)
                for i, r in zip(todo, found, strict=True):
                    alone[i] = r
            batch = min(params.lns_batch, params.lns_tries - tries)
            tries += batch
            best = _round(geom, params, routes, current, [_pick(geom, fleet, rng, min(params.lns_free, n), alone)
                                                          for _ in range(batch)], rng, check, workers=workers)
            if best is None:
                stale += batch
                continue
            trial, new = best
            if new > current + _TIE * max(1.0, current):  # cannot happen (a try is dropped once over): a guard
                stale += batch
                continue
            stale = 0 if new < current - _TIE * max(1.0, current) else stale + batch
            fleet = _Fleet.of(geom, trial)
            routes, current = trial, new
    except DeadlinePassedError:
        pass
    return _choice(routes, choice), tries


def kick(geom: Geometry, params: ResolverParams, choice: IntArray, rng: np.random.Generator,
         check: Callable[[], None] | None = None, workers: Workers | None = None) -> IntArray | None:
    """A perturbed copy of the conflict-free ``choice``, to search again from (iterated local search): a third of
    the UAVs (at least 2), a delayed one and those nearest it, re-planned one at a time in a random order with
    random ties and no bound on their delay; conflict-free like every plan here, but usually worse.  None when
    some freed UAV finds no route."""
    routes = routes_of(geom, choice)
    fleet = _Fleet.of(geom, routes)
    size = min(geom.n, max(2, geom.n // 3))
    first = _pick(geom, fleet, rng, 1, [None] * geom.n)[0]
    free = [int(j) for j in rng.permutation([first, *fleet.nearest(first)[:size - 1]])]
    found = _round(geom, params, routes, np.inf, [free], rng, check, ties=["random"], workers=workers)
    return None if found is None else _choice(found[0], choice)


def _round(geom: Geometry, params: ResolverParams, routes: list[_Route], current: float, frees: list[list[int]],
           rng: np.random.Generator, check: Callable[[], None] | None,
           ties: list[str] | None = None, workers: Workers | None = None) -> tuple[list[_Route], float] | None:
    """Tries ``frees`` on ``routes`` (the r-th freed UAV of every try is re-planned by one
    :func:`~gcs.resolver.sequential.plan_many` call, a search per try): the best joint plan no worse than
    ``current`` and its objective, or None (the first such, on ties)."""
    n, w = geom.n, geom.weight
    trials = [list(routes) for _ in frees]
    cost = [current - sum(float(w[i]) * routes[i].delay_m for i in free) for free in frees]
    alive = list(range(len(frees)))
    ties = ties or [str(m) for m in rng.choice(["late", "random"], len(frees))]  # each try ranks ties its own way,
    greed = [float(g) for g in rng.choice([0.5, GREED], len(frees))]  # and keeps its own share of the nearest
    limit = current + _TIE * max(1.0, current)
    for r in range(max(len(f) for f in frees)):
        now = [t for t in alive if len(frees[t]) > r]
        if not now:
            break
        sets = []
        for t in now:
            pending = set(frees[t][r:])  # the freed UAVs not yet re-planned are no obstacles
            sets.append([trials[t][j] for j in range(n) if j not in pending])
        found = plan_many(geom, [frees[t][r] for t in now], sets, params.lns_beam, rng, check,
                          [ties[t] for t in now], [greed[t] for t in now],
                          [(limit - cost[t]) / float(w[frees[t][r]]) if np.isfinite(limit) else np.inf
                           for t in now], workers)
        for t, route in zip(now, found, strict=True):
            i = frees[t][r]
            if route is not None:
                trials[t][i] = route
                cost[t] += float(w[i]) * route.delay_m
            if route is None or cost[t] > limit:
                alive.remove(t)
    if not alive:
        return None
    t = min(alive, key=lambda a: (_objective(trials[a], w), a))
    return trials[t], _objective(trials[t], w)


def _objective(routes: list[_Route], weight: np.ndarray) -> float:
    return float(sum(float(wi) * r.delay_m for wi, r in zip(weight, routes, strict=True)))


def _choice(routes: list[_Route], like: IntArray) -> IntArray:
    """The joint choice (steps, n) that flies ``routes``."""
    out = np.empty_like(like)
    for i, r in enumerate(routes):
        out[:, i] = r.choice
    return out


@dataclass(frozen=True, eq=False)
class _Fleet:
    """A joint plan's routes as (n, steps) arrays, to choose whom to free: built once per plan, not per try."""

    pos_m: ComplexArray  # segment starts
    vel_mps: ComplexArray
    t_end_s: FloatArray
    flying: BoolArray
    late_m: FloatArray  # (n,) weighted delays, w_i D_i
    separation_m: float

    @classmethod
    def of(cls, geom: Geometry, routes: list[_Route]) -> _Fleet:
        t_end = np.array([r.t_end_s for r in routes])
        return cls(np.array([r.pos_m for r in routes]), np.array([r.vel_mps for r in routes]), t_end, t_end > 0,
                   np.array([geom.weight[i] * r.delay_m for i, r in enumerate(routes)]), geom.separation_m)

    def nearest(self, i: int) -> list[int]:
        """The other UAVs, nearest to ``i`` first (their least distance to it at the start of a common step)."""
        gap = np.where(self.flying & self.flying[i], np.abs(self.pos_m - self.pos_m[i]), np.inf).min(axis=1)
        return [int(j) for j in np.argsort(gap, kind="stable") if j != i]

    def blocking(self, route: _Route, i: int) -> list[int]:
        """The UAVs other than ``i`` whose route loses separation with ``route`` in some step (exact), in order."""
        hit = losing(route, self.pos_m, self.vel_mps, self.t_end_s, self.separation_m)
        return [int(j) for j in np.flatnonzero(hit) if j != i]


def _pick(geom: Geometry, fleet: _Fleet, rng: np.random.Generator, most: int,
          alone: list[_Route | None]) -> list[int]:
    """The UAVs to free in one try, in the order they are re-planned (see the module)."""
    n = geom.n
    k = int(rng.integers(1, most + 1))
    late = fleet.late_m
    draw = rng.random()
    if late.sum() > 0.0 and draw < _NEAR_SHARE:
        i0 = int(rng.choice(n, p=late / late.sum()))
        own = alone[i0]
        blockers = [] if own is None else fleet.blocking(own, i0)
        if blockers and draw < _NEAR_SHARE * _BLOCKER_SHARE * _MAKE_WAY_SHARE and n <= _MAKE_WAY_MAX_N:
            return [i0, *(int(j) for j in rng.permutation(blockers))]  # make way: every UAV in its way, whatever k
        if blockers and draw < _NEAR_SHARE * _BLOCKER_SHARE:  # i0 first, on its own route if it can, then those in its way
            return [i0, *(int(j) for j in rng.permutation(blockers)[:max(k, 2) - 1])]
        near = np.array(fleet.nearest(i0)[:2 * k], dtype=np.int64)
        free = [i0, *(int(j) for j in rng.permutation(near)[:k - 1])]
    else:
        free = [int(j) for j in rng.permutation(n)[:k]]
    return [int(j) for j in rng.permutation(free)]
