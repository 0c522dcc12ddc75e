"""The ant colony (Sections 2.1-2.2 of the seed): one engine, three variants.

A colony of ``M = n x m`` ants is ``m`` batches, each one candidate joint plan (one ant
per UAV).  Pheromone ``tau[i, k, c]`` lives on (UAV, step, manoeuvre).  Every iteration:

1. Step by step, every batch draws each UAV's manoeuvre with probability proportional
   to ``tau * eta`` (Eq. 11; the heuristic ``eta`` = 1 for ``basic``).
2. Step 3 of the seed: a batch whose draw loses separation during the step (exact,
   continuous, :mod:`gcs.resolver.separation`) redraws the whole batch's joint choice,
   never the same combination twice, at most ``redraws`` times; a batch with no
   conflict-free draw keeps its least-violating one and is marked infeasible.
3. Objective f = sum w_i D_i (Eq. 7-9).  Batches are ranked feasible first, then by
   ``f + violation_weight * shortfall`` (the best-effort score; = f when feasible).
4. Evaporate and deposit (Eq. 12/17): ``basic`` lets every batch deposit Q / f on its
   choices (ant-cycle, Eq. 16), the improved variants only the best ``gamma`` (Eq. 18).
   f is floored by ``delay_floor_m`` so that a zero-delay plan deposits finitely.

Variants (see docs/resolver.md):

* ``basic``: the above with no heuristic, every batch depositing.
* ``improved``: the seed's algorithm.  Angle information of Fig. 4 (a candidate node
  whose direction from the START deviates less from the start-goal line is more likely:
  ``eta = 1 - alpha / pi``, to the power ``angle_weight``) and the ranked deposit.
* ``improved+``: ours.  The heuristic is the candidate's progress towards the goal from
  the CURRENT node, ``eta = (1 + (d_now - d_next) / L) / 2`` with ``L`` the longest step
  (it rewards heading at the goal and flying fast; power ``progress_weight``), the
  ranked deposit, and on top of the colony: a start from the problem's hints (the plan in
  flight, :class:`~gcs.resolver.model.Hint`) when they are conflict-free, else a prioritised
  beam-search warm start that repairs rather than restarts (:mod:`gcs.resolver.sequential`);
  a large-neighbourhood search (:mod:`gcs.resolver.lns`) from every conflict-free plan better
  than the last it started from; plans in conflict ranked by shortfall first; a local
  search (:func:`_polish`) on the best plan once it has stood ``polish_after`` iterations
  (and at the last iteration), with pair moves, single-UAV re-planning and an exact
  clearing of the first conflicting step (:func:`_clear_first_conflict`); when stuck in
  conflict, polishing the iteration's best and restarting the pheromone; at least
  ``min_batches`` joint plans per iteration.

Anytime: the best plan so far is always kept; the run stops at the iteration cap, when
the budget ``deadline_s`` (wall time) or ``work_evals`` (separation evaluations, counted:
:mod:`gcs.resolver.work`) is spent, when a conflict-free plan has zero delay (it cannot
be beaten), after ``patience`` iterations without improvement of a conflict-free plan,
or, in conflict, after ``patience`` iterations without the shortfall falling by 1 %.
``improved+`` is punctual (:mod:`gcs.resolver.deadline`): its long phases check the deadline
between bounded pieces of work, and a deadline that does not bind changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from gcs.resolver import beam_kernel
from gcs.resolver.deadline import Deadline, DeadlinePassedError
from gcs.resolver.kinematics import Geometry, Move, State, advance, candidate_positions, delays, to_xy
from gcs.resolver.lns import improve, kick
from gcs.resolver.model import (
    BoolArray,
    ComplexArray,
    FloatArray,
    IntArray,
    Plan,
    Problem,
    ResolverParams,
    UavPlan,
)
from gcs.resolver.separation import (
    move_min_distances,
    pair_columns,
    pair_min_distances,
    piece_min_distances,
    segment_min_distance,
)
from gcs.resolver.sequential import Workers, hinted_choice, replan, sequential_plans
from gcs.resolver.work import WorkMeter

_TAU_FLOOR = 1e-12  # keeps pheromone from underflowing to 0 over very long runs
_IMPROVEMENT = 1e-9  # relative improvement that counts (patience)
_STALL_GAIN = 0.99  # in conflict, the shortfall must fall by 1 % to count as progress (stop when stalled)
_RESTART_PATIENCE = 3  # a search from another start or a perturbation gets this share (1/x) of the patience
_KICKS = 64  # at most this many perturbations of the best plan to search again from, once the search stalls
_RESTART_BEAM = 2  # a search from another start or a perturbation re-plans with this many times lns_beam (wider
# re-planning leaves the basins that stalled the narrower one; measured on the zero-reference live cases, issue 10)
_WARM_SHARE = 0.3  # under a deadline, another warm-start order only while the warm start has used less than this
_SCORE_ROWS = 64  # with a deadline, rows are scored this many at a time, the deadline checked in between
_REDRAW_ROWS = 4  # with a deadline, a step's redraws are made for this many rows at a time


@dataclass(frozen=True)
class Variant:
    """Which of the seed's improvements (and ours) a colony uses."""

    name: str
    heuristic: str  # "none", "angle" (Fig. 4, from the start) or "progress" (towards the goal, from here)
    ranked: bool  # only the best gamma batches deposit (Eq. 17-18)
    local_search: bool = False  # polish the best plan once it stands (improved+)
    beam_search: bool = False  # improved+: a prioritised beam-search warm start, and single-UAV re-planning in
    # the local search (gcs.resolver.sequential)
    repair_first: bool = False  # rank plans in conflict by separation shortfall first, then objective (improved+)


BASIC = Variant("basic", heuristic="none", ranked=False)
IMPROVED = Variant("improved", heuristic="angle", ranked=True)
IMPROVED_PLUS = Variant("improved+", heuristic="progress", ranked=True, local_search=True, beam_search=True,
                        repair_first=True)


@dataclass(frozen=True, eq=False)
class _Rollout:
    """Joint plans flown over steps ``first_step .. steps - 1``, (R, ...) arrays."""

    choice: IntArray  # (R, steps, n) every step's manoeuvres (only those flown matter)
    pos_m: ComplexArray  # (R, T + 1, n) positions at the step boundaries
    heading_rad: FloatArray  # (R, T + 1, n)
    active: BoolArray  # (R, T + 1, n) still flying at the boundary
    step_min_m: FloatArray  # (R, T, P) pair minima per step
    vel_mps: ComplexArray  # (R, T, n) each step's segments: velocity
    t_end_s: FloatArray  # (R, T, n) and duration (0 once arrived)

    @property
    def final(self) -> State:
        return State(self.pos_m[:, -1], self.heading_rad[:, -1], self.active[:, -1])

    def state(self, row: int, t: int) -> State:
        return State(self.pos_m[row:row + 1, t], self.heading_rad[row:row + 1, t], self.active[row:row + 1, t])

    def scores(self, geom: Geometry, params: ResolverParams,
               check: Callable[[], None] | None = None) -> tuple[BoolArray, FloatArray, FloatArray, FloatArray]:
        """(conflict, objective, separation shortfall, best-effort score) per row.

        With ``check`` (a deadline), the rows are scored :data:`_SCORE_ROWS` at a time with a
        check in between; a row's sum does not depend on the rows beside it, so the figures are
        the same bits.
        """
        sep = geom.separation_m
        if check is None:
            shortfall = np.maximum(sep - self.step_min_m, 0.0).sum(axis=(1, 2))
            conflict = np.asarray((self.step_min_m <= sep).any(axis=(1, 2)), dtype=bool)
        else:
            parts_s, parts_c = [], []
            for i in range(0, self.step_min_m.shape[0], _SCORE_ROWS):
                check()
                block = self.step_min_m[i:i + _SCORE_ROWS]
                parts_s.append(np.maximum(sep - block, 0.0).sum(axis=(1, 2)))
                parts_c.append((block <= sep).any(axis=(1, 2)))
            shortfall = np.concatenate(parts_s)
            conflict = np.asarray(np.concatenate(parts_c), dtype=bool)
        objective = delays(geom, self.final) @ geom.weight
        return conflict, objective, shortfall, objective + params.violation_weight * shortfall


def _record(choice: IntArray, moves: list[Move], minima: list[FloatArray]) -> _Rollout:
    states = [moves[0].start] + [m.end for m in moves]
    return _Rollout(choice, np.stack([s.pos_m for s in states], axis=1),
                    np.stack([s.heading_rad for s in states], axis=1),
                    np.stack([s.active for s in states], axis=1), np.stack(minima, axis=1),
                    np.stack([m.vel_mps for m in moves], axis=1), np.stack([m.t_end_s for m in moves], axis=1))


def simulate(geom: Geometry, choice: IntArray, start: State | None = None, first_step: int = 0) -> _Rollout:
    """Fly fixed joint plans ``choice`` (R, steps, n) from ``start`` at step ``first_step`` (default: the start)."""
    state = State.initial(geom, choice.shape[0]) if start is None else start
    moves, minima = [], []
    for k in range(first_step, geom.steps):
        move = advance(geom, state, choice[:, k])
        minima.append(move_min_distances(geom, move, k))
        moves.append(move)
        state = move.end
    return _record(choice, moves, minima)


def _heuristic(geom: Geometry, params: ResolverParams, state: State, variant: Variant) -> FloatArray | None:
    """The heuristic factor per candidate manoeuvre, (R, n, K), or None without one (floored at 1e-3)."""
    if variant.heuristic == "none":
        return None
    cand = candidate_positions(geom, state)  # (R, n, K)
    if variant.heuristic == "angle":  # Fig. 4: the angle at the start between candidate node and goal
        alpha = np.angle((cand - geom.start_m[:, None]) / (geom.goal_m - geom.start_m)[:, None])
        eta, weight = 1.0 - np.abs(alpha) / np.pi, params.angle_weight
    else:  # progress: how much closer to the goal the candidate is, per the UAV's longest step
        gain = np.abs(geom.goal_m - state.pos_m)[..., None] - np.abs(geom.goal_m[:, None] - cand)
        eta, weight = (1.0 + gain / (geom.top_speed_mps[:, None] * geom.step_s)) / 2.0, params.progress_weight
    return np.maximum(eta, 1e-3) ** weight


def _sample(weights: FloatArray, u: FloatArray) -> IntArray:
    """Draw an index on the last axis of ``weights`` (unnormalised) with uniforms ``u``."""
    cdf = np.cumsum(weights, axis=-1)
    idx: IntArray = np.minimum((cdf <= u[..., None] * cdf[..., -1:]).sum(axis=-1), weights.shape[-1] - 1)
    return idx


def _first_distinct(cands: IntArray) -> BoolArray:
    """(r, B, n) joint choices -> (r, B) True where a row's combination was not drawn before."""
    same = (cands[:, :, None, :] == cands[:, None, :, :]).all(axis=-1)  # (r, B, B)
    earlier = np.tril(np.ones(same.shape[1:], dtype=bool), k=-1)
    return ~(same & earlier).any(axis=-1)


def _redraw(geom: Geometry, params: ResolverParams, state: State, weights: FloatArray, choice: IntArray,
            rows: IntArray, step: int, u: FloatArray) -> IntArray:
    """Step 3: new joint choices for the conflicting batches ``rows``, drawn with the uniforms ``u``
    (r, redraws, n); returns the choice to keep per row."""
    r, n = rows.size, geom.n
    fresh = _sample(np.repeat(weights[rows][:, None], params.redraws, axis=1), u)
    cands = np.concatenate([choice[rows][:, None], fresh], axis=1)  # (r, B + 1, n), the failed draw first
    b = cands.shape[1]
    move = advance(geom, state.take(np.repeat(rows, b)), cands.reshape(-1, n))
    d = move_min_distances(geom, move, step).reshape(r, b, -1)
    distinct = _first_distinct(cands)
    ok = (d > geom.separation_m).all(axis=-1) & distinct
    shortfall = np.where(distinct, np.maximum(geom.separation_m - d, 0.0).sum(axis=-1), np.inf)
    pick = np.where(ok.any(axis=1), ok.argmax(axis=1), shortfall.argmin(axis=1))
    return cands[np.arange(r), pick]


def _construct(geom: Geometry, params: ResolverParams, variant: Variant, tau: FloatArray, batches: int,
               rng: np.random.Generator, late: Callable[[], bool] | None = None, abandon: bool = False) -> _Rollout:
    """One iteration's colony: ``batches`` joint plans built step by step (Steps 2-3).

    ``late`` (improved+'s deadline) is asked before each step and before its redraws.  Once it says yes, the iteration
    is abandoned (``DeadlinePassedError``) with ``abandon``, else finished without redraws (cheap: the
    solve's only plan may be this one).
    """
    state = State.initial(geom, batches)
    choices, moves, minima = [], [], []
    redraws = params.redraws
    for k in range(geom.steps):
        if late is not None and late():
            if abandon:
                raise DeadlinePassedError
            redraws = 0
        weights = np.broadcast_to(tau[:, k, :], (batches, geom.n, geom.k))
        eta = _heuristic(geom, params, state, variant)
        if eta is not None:
            weights = weights * eta
        choice = _sample(weights, rng.random((batches, geom.n)))
        move = advance(geom, state, choice)
        d = move_min_distances(geom, move, k)
        bad = np.flatnonzero((d <= geom.separation_m).any(axis=1))
        if bad.size and redraws:  # a step's big work: with a deadline, a few rows at a time, checked between
            u = rng.random((bad.size, params.redraws, geom.n))  # drawn at once: the same plans however it is cut
            chunk = bad.size if late is None else _REDRAW_ROWS
            for c in range(0, bad.size, chunk):
                if late is not None and late():
                    if abandon:
                        raise DeadlinePassedError
                    break
                rows = bad[c:c + chunk]
                choice[rows] = _redraw(geom, params, state, weights, choice, rows, k, u[c:c + chunk])
            move = advance(geom, state, choice)
            d = move_min_distances(geom, move, k)
        choices.append(choice)
        minima.append(d)
        moves.append(move)
        state = move.end
    return _record(np.stack(choices, axis=1), moves, minima)


def _deposit(geom: Geometry, rollout: _Rollout, rows: IntArray, amount: FloatArray) -> FloatArray:
    """Pheromone laid by joint plans ``rows`` of ``rollout``, each ``amount``, on the choices of still-flying UAVs."""
    steps, n, k = geom.steps, geom.n, geom.k
    choice, active = rollout.choice[rows], rollout.active[rows, :-1]  # (r, steps, n)
    uav = np.arange(n)[None, None, :]
    step = np.arange(steps)[None, :, None]
    flat = (uav * steps + step) * k + choice
    w = np.broadcast_to(amount[:, None, None], choice.shape)
    laid = np.bincount(flat[active], weights=w[active], minlength=n * steps * k)
    return np.asarray(laid, dtype=float).reshape(n, steps, k)


@dataclass(frozen=True, eq=False)
class _Best:
    """A ranked joint plan: conflict-free first, then by best-effort score (or, to repair, by shortfall first)."""

    choice: IntArray  # (steps, n)
    conflict: bool
    objective: float
    shortfall: float  # sum over steps and pairs of the separation shortfall (0 when conflict-free)
    score: float

    def beats(self, other: _Best | None, repair: bool = False) -> bool:
        """Better than ``other``?  With ``repair``, among plans in conflict the smaller shortfall wins."""
        if other is None or self.conflict != other.conflict:
            return other is None or not self.conflict
        if repair and self.conflict and not _close(self.shortfall, other.shortfall):
            return self.shortfall < other.shortfall
        mine, theirs = (self.objective, other.objective) if repair else (self.score, other.score)
        return mine < theirs and not _close(mine, theirs)


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= _IMPROVEMENT * max(1.0, abs(b))


def _best_of(geom: Geometry, params: ResolverParams, rollout: _Rollout, repair: bool = False,
             check: Callable[[], None] | None = None) -> tuple[_Best, IntArray, FloatArray]:
    """The best row, the ranking of all rows (as :meth:`_Best.beats`) and their best-effort scores."""
    conflict, objective, shortfall, score = rollout.scores(geom, params, check)
    order = np.lexsort((objective, shortfall, conflict)) if repair else np.lexsort((score, conflict))
    i = int(order[0])
    return _Best(rollout.choice[i], bool(conflict[i]), float(objective[i]), float(shortfall[i]),
                 float(score[i])), order, score


def _neighbours(geom: Geometry, choice: IntArray, movable: BoolArray, window: int,
                check: Callable[[], None] | None = None) -> tuple[IntArray, IntArray, IntArray]:
    """Joint plans one local move away from ``choice`` (steps, n): (N, steps, n), each one's first changed
    step, and the UAVs it changes (N, 2) (the same one twice here).

    Moves, for one UAV on steps where ``movable`` (steps, n): any other manoeuvre at one step; a
    turn at step k shifted by one yaw and the opposite shift at a later step j <= k + window
    (the heading after j is unchanged: a jog); a speed one level up at step k and one down
    at step j (or the reverse: a time shift).
    """
    s_count = geom.k // 3
    turn, speed = choice // s_count, choice % s_count
    k, i = np.nonzero(movable)
    singles = (np.repeat(i, geom.k), np.repeat(k, geom.k), np.tile(np.arange(geom.k), k.size))
    moves = [(singles[0], singles[1], singles[2], singles[1], singles[2])]
    k1, k2 = np.triu_indices(geom.steps, 1)
    near = k2 - k1 <= window
    k1, k2 = k1[near], k2[near]
    for uav in range(geom.n):
        if check is not None:
            check()
        both = movable[k1, uav] & movable[k2, uav]
        a, b = k1[both], k2[both]
        for delta in (-1, 1):
            t1, t2 = turn[a, uav] + delta, turn[b, uav] - delta
            ok = (t1 >= 0) & (t1 <= 2) & (t2 >= 0) & (t2 <= 2)
            moves.append((np.full(ok.sum(), uav), a[ok], t1[ok] * s_count + speed[a[ok], uav],
                          b[ok], t2[ok] * s_count + speed[b[ok], uav]))
            v1, v2 = speed[a, uav] + delta, speed[b, uav] - delta
            ok = (v1 >= 0) & (v1 < s_count) & (v2 >= 0) & (v2 < s_count)
            moves.append((np.full(ok.sum(), uav), a[ok], turn[a[ok], uav] * s_count + v1[ok],
                          b[ok], turn[b[ok], uav] * s_count + v2[ok]))
    uav_i, ka, ca, kb, cb = (np.concatenate(parts) for parts in zip(*moves, strict=True))
    keep = (ca != choice[ka, uav_i]) | (cb != choice[kb, uav_i])
    uav_i, ka, ca, kb, cb = uav_i[keep], ka[keep], ca[keep], kb[keep], cb[keep]
    neigh = np.repeat(choice[None], uav_i.size, axis=0)
    rows = np.arange(uav_i.size)
    neigh[rows, ka, uav_i] = ca
    neigh[rows, kb, uav_i] = cb
    return neigh, np.minimum(ka, kb), np.stack([uav_i, uav_i], axis=1)


def _pair_moves(geom: Geometry, choice: IntArray, run: _Rollout,
                check: Callable[[], None] | None = None) -> list[tuple[int, int, list[int]]]:
    """Where both UAVs of a pair in conflict change manoeuvre at one step (any of K x K): which pairs, which steps.

    For every UAV-UAV pair of row 0 of ``run`` that loses separation, at every step up to its
    last conflicting one where both still fly.  Returns (a, b, steps) per pair (a < b, in order);
    :func:`_pair_rows` builds a pair's joint plans when the local search comes to it (built all
    at once, they would be pairs x steps x K^2 copies of the plan).
    """
    ia, ib = geom.pair_a, geom.pair_b
    hit = run.step_min_m[0, :, :ia.size] <= geom.separation_m  # (steps, UAV pairs)
    out = []
    for pair in np.flatnonzero(hit.any(axis=0)):
        if check is not None:
            check()
        a, b = int(ia[pair]), int(ib[pair])
        ks = [k for k in range(int(np.flatnonzero(hit[:, pair]).max()) + 1)
              if run.active[0, k, a] and run.active[0, k, b]]
        if ks:
            out.append((a, b, ks))
    return out


def _pair_rows(geom: Geometry, choice: IntArray, a: int, b: int, ks: list[int]) -> tuple[IntArray, IntArray]:
    """The joint plans of :func:`_pair_moves` for pair (a, b) at steps ``ks``: (N, steps, n) and each one's step."""
    kk = geom.k
    a_new, b_new = (g.ravel() for g in np.meshgrid(np.arange(kk), np.arange(kk), indexing="ij"))
    neigh = np.repeat(choice[None], kk * kk * len(ks), axis=0)
    for j, k in enumerate(ks):
        block = slice(j * kk * kk, (j + 1) * kk * kk)
        neigh[block, k, a], neigh[block, k, b] = a_new, b_new
    return neigh, np.repeat(np.array(ks, dtype=np.int64), kk * kk)


def _polish(geom: Geometry, params: ResolverParams, best: _Best, out_of_time: Callable[[], bool],
            repair: bool, rng: np.random.Generator | None, check: Callable[[], None] | None = None) -> _Best:
    """Local search: move to the best of :func:`_neighbours` while that improves.

    While the plan is not conflict-free only the UAVs of its conflicting pairs move (with
    two-step moves of any span); once it is, only the UAVs with a delay, with two-step moves
    spanning at most ``local_search_window`` steps.  With ``repair`` (improved+), plans in
    conflict are ranked by shortfall first, and also get :func:`_pair_moves` and, when
    nothing else improves, :func:`_clear_first_conflict`.  With ``rng`` (improved+'s beam
    search), a plan that no neighbour improves gets its UAVs re-planned one at a time
    (:func:`_replan_one`).  ``check`` (improved+'s deadline) is called between bounded pieces
    of the work; when it raises ``DeadlinePassedError``, the best plan found so far is returned.
    """
    cand = best
    try:
        for _ in range(params.local_search_rounds):
            if (not best.conflict and best.objective <= 0.0) or out_of_time():
                break
            base = simulate(geom, best.choice[None])
            movable = base.active[0, :-1].copy()  # (a move changes one UAV's delay only: a UAV on time stays put)
            movable &= (_in_conflict(geom, base) if best.conflict else delays(geom, base.final)[0] > 0)[None, :]
            window = geom.steps if best.conflict else params.local_search_window
            neigh, first, who = _neighbours(geom, best.choice, movable, window, check)
            pairs = _pair_moves(geom, best.choice, base, check) if best.conflict and repair else []
            cand = best
            groups, group = np.unique(who, axis=0, return_inverse=True)
            # the move groups in order of their UAVs: one UAV's moves (i, i), a pair's (a, b) built when reached
            keys = sorted([(int(u[0]), int(u[1]), g) for g, u in enumerate(groups)]
                          + [(a, b, -1 - j) for j, (a, b, _) in enumerate(pairs)])
            for a, b, g in keys:
                if out_of_time():
                    break
                if g >= 0:
                    mine = group.ravel() == g
                    rows, firsts, uavs = neigh[mine], first[mine], groups[g]
                else:
                    rows, firsts = _pair_rows(geom, best.choice, a, b, pairs[-1 - g][2])
                    uavs = np.array([a, b], dtype=np.int64)
                # a conflict-free plan improves only by a delay: moves that shorten none are not even checked
                below = None if cand.conflict else cand.objective - _IMPROVEMENT * max(1.0, cand.objective)
                run = _rollout_from(geom, base, rows, firsts, np.unique(uavs), below, check)
                if run is not None:
                    group_best, _, _ = _best_of(geom, params, run, repair, check)
                    if group_best.beats(cand, repair):
                        cand = group_best
            if cand is best and rng is not None:
                cand = _replan_one(geom, params, best, base, repair, rng, out_of_time, check)
            if cand is best and repair and best.conflict:
                cleared = _clear_first_conflict(geom, best.choice, base, check=check)
                run = None if cleared is None else _rollout_from(geom, base, *cleared, check=check)
                if run is not None:
                    group_best, _, _ = _best_of(geom, params, run, repair, check)
                    cand = group_best if group_best.beats(best, repair) else best
            if cand is best:
                break
            best = cand
    except DeadlinePassedError:
        return cand  # the best so far: ``best``, or a neighbour already found to beat it
    return best


def _rollout_from(geom: Geometry, base: _Rollout, rows: IntArray, first: IntArray, uavs: IntArray,
                  objective_below: float | None = None, check: Callable[[], None] | None = None) -> _Rollout | None:
    """Joint plans ``rows`` that differ from ``base`` (one row) only for ``uavs``, each from its step ``first``.

    Only ``uavs`` are flown, each row from its own first changed step, and only the pairs
    involving them are re-measured: everything else is the base's.  With ``objective_below``
    the rows whose objective is not below it are dropped before any separation is measured
    (None when none is left).  ``check`` (a deadline) is called before each step's work.
    """
    order = np.argsort(first, kind="stable")
    rows, first = rows[order], first[order]
    sub = geom.subset(uavs)
    out: dict[str, npt.NDArray[Any]] = {
        name: np.repeat(getattr(base, name), rows.shape[0], axis=0)
        for name in ("pos_m", "heading_rad", "active", "vel_mps", "t_end_s")}
    for j in range(int(first[0]), geom.steps):
        if check is not None:
            check()
        m = int(np.searchsorted(first, j, side="right"))  # rows [0, m) have changed by step j
        state = State(out["pos_m"][:m, j][:, uavs], out["heading_rad"][:m, j][:, uavs], out["active"][:m, j][:, uavs])
        move = advance(sub, state, rows[:m, j][:, uavs])
        done: list[tuple[str, int, npt.NDArray[Any]]] = [
            ("vel_mps", j, move.vel_mps), ("t_end_s", j, move.t_end_s), ("pos_m", j + 1, move.end.pos_m),
            ("heading_rad", j + 1, move.end.heading_rad), ("active", j + 1, move.end.active)]
        for name, at, value in done:
            out[name][:m, at, uavs] = value
    if objective_below is not None:
        final = State(out["pos_m"][:, -1], out["heading_rad"][:, -1], out["active"][:, -1])
        keep = delays(geom, final) @ geom.weight < objective_below
        if not keep.any():
            return None
        rows, first = rows[keep], first[keep]
        out = {name: value[keep] for name, value in out.items()}
    out["step_min_m"] = _repeat_rows(base.step_min_m, rows.shape[0], check)  # the big one: (R, steps, pairs)
    cols = pair_columns(geom, uavs)
    for j in range(int(first[0]), geom.steps):
        if check is not None:
            check()
        m = int(np.searchsorted(first, j, side="right"))
        out["step_min_m"][:m, j, cols] = pair_min_distances(geom, out["pos_m"][:m, j], out["vel_mps"][:m, j],
                                                            out["t_end_s"][:m, j], out["active"][:m, j], j, cols)
    return _Rollout(rows, **out)


def _repeat_rows(one: npt.NDArray[Any], count: int, check: Callable[[], None] | None) -> npt.NDArray[Any]:
    """``one`` (1, ...) repeated ``count`` times on axis 0; with ``check``, copied :data:`_SCORE_ROWS` rows at a
    time with a check in between (the same array)."""
    if check is None:
        return np.repeat(one, count, axis=0)
    out = np.empty((count, *one.shape[1:]), dtype=one.dtype)
    for i in range(0, count, _SCORE_ROWS):
        check()
        out[i:i + _SCORE_ROWS] = one
    return out


def _clear_first_conflict(geom: Geometry, choice: IntArray, base: _Rollout, solutions: int = 64,
                          nodes: int = 20_000,
                          check: Callable[[], None] | None = None) -> tuple[IntArray, IntArray, IntArray] | None:
    """Joint plans that clear the first step in conflict, found exactly, as a constraint problem.

    At the first step ``k`` that loses separation, the UAVs near the conflict (within the
    separation plus two longest steps of a UAV in conflict) get new manoeuvres at step ``k``,
    all at once: each must keep clear of the others (pairwise tables of K x K), of the UAVs
    not near and of the intruders.  A backtracking search (fewest options first, the current
    manoeuvre first) collects up to ``solutions`` assignments within ``nodes`` expansions.
    Returns the joint plans, their first changed step and the UAVs they change, for
    :func:`_rollout_from`, or None.  ``check`` (a deadline) is called at each round of arc
    consistency and each node of the search.
    """
    sep, kk = geom.separation_m, geom.k
    ia, ib = geom.pair_a, geom.pair_b
    hit = base.step_min_m[0] <= sep  # (steps, P)
    k = int(np.flatnonzero(hit.any(axis=1))[0])
    conflict = np.zeros(geom.n, dtype=bool)
    conflict[ia[hit[k, :ia.size]]] = conflict[ib[hit[k, :ia.size]]] = True
    conflict |= hit[k, ia.size:].reshape(geom.n, -1).any(axis=1)
    pos, active = base.pos_m[0, k], base.active[0, k]
    reach = sep + 2.0 * float(geom.top_speed_mps.max()) * geom.step_s
    near = active & (np.abs(pos[:, None] - pos[None, conflict]) < reach).any(axis=1)
    group = np.flatnonzero(near)
    every = np.broadcast_to(np.arange(kk)[:, None], (kk, group.size))
    state = State(np.broadcast_to(pos[group], (kk, group.size)).copy(),
                  np.broadcast_to(base.heading_rad[0, k, group], (kk, group.size)).copy(),
                  np.ones((kk, group.size), dtype=bool))
    move = advance(geom.subset(group), state, np.ascontiguousarray(every))  # row c: manoeuvre c
    p0, v, t = move.start.pos_m.T, move.vel_mps.T, move.t_end_s.T  # (s, K)
    others = np.flatnonzero(active & ~near)
    unary: BoolArray
    if geom.intruder_pieces is None:
        fixed_pos = np.concatenate([pos[others], geom.intruder_start_m + geom.intruder_velocity_mps * (k * geom.step_s)])
        fixed_vel = np.concatenate([base.vel_mps[0, k, others], geom.intruder_velocity_mps])
        fixed_t = np.concatenate([base.t_end_s[0, k, others], np.full(geom.intruder_start_m.shape, geom.step_s)])
        unary = np.asarray((segment_min_distance(p0[..., None] - fixed_pos, v[..., None] - fixed_vel,
                                                 np.minimum(t[..., None], fixed_t)) > sep).all(axis=-1),
                           dtype=bool)  # (s, K)
    else:  # an intruder's velocity may change inside the step: its pieces, each from its own start
        i_pos, i_vel, i_from, i_to = geom.intruder_pieces.at_step(k)
        cv = geom.intruder_pieces.constant
        fixed_pos = np.concatenate([pos[others], geom.intruder_start_m[cv] + geom.intruder_velocity_mps[cv]
                                    * (k * geom.step_s), i_pos])
        fixed_vel = np.concatenate([base.vel_mps[0, k, others], geom.intruder_velocity_mps[cv], i_vel])
        fixed_from = np.concatenate([np.zeros(others.size + cv.size), i_from])
        fixed_t = np.concatenate([base.t_end_s[0, k, others], np.full(cv.size, geom.step_s), i_to])
        unary = np.asarray(piece_min_distances(p0[..., None], v[..., None], t[..., None], fixed_pos, fixed_vel,
                                               fixed_from, fixed_t) > sep, dtype=bool)  # (s, K)
    compat: BoolArray = np.asarray(segment_min_distance(
        p0[:, None, :, None] - p0[None, :, None, :], v[:, None, :, None] - v[None, :, None, :],
        np.minimum(t[:, None, :, None], t[None, :, None, :])) > sep, dtype=bool)  # (s, s, K, K)
    for _ in range(group.size * kk):  # arc consistency: drop manoeuvres that another UAV cannot live with
        if check is not None:
            check()
        supported: BoolArray = np.asarray((compat & unary[None, :, None, :]).any(axis=-1), dtype=bool)  # (s, s, K)
        supported[np.arange(group.size), np.arange(group.size)] = True  # u's c has a partner among w's
        kept = unary & supported.all(axis=1)
        if (kept == unary).all():
            break
        unary = kept
    if not unary.any(axis=1).all():
        return None
    found: list[IntArray] = []
    budget = [nodes]

    def search(assigned: dict[int, int], options: dict[int, BoolArray]) -> None:
        if len(found) >= solutions or budget[0] <= 0:
            return
        if len(assigned) == group.size:
            found.append(np.array([assigned[u] for u in range(group.size)]))
            return
        u = min(options, key=lambda w: int(options[w].sum()))
        current = int(choice[k, group[u]])
        for c in sorted(np.flatnonzero(options[u]), key=lambda c: c != current):
            if check is not None:
                check()
            budget[0] -= 1
            rest = {w: o & compat[u, w, c] for w, o in options.items() if w != u}
            if all(o.any() for o in rest.values()):
                search({**assigned, u: int(c)}, rest)

    search({}, {u: unary[u] for u in range(group.size)})
    if not found:
        return None
    rows = np.repeat(choice[None], len(found), axis=0)
    rows[:, k, group] = np.stack(found)
    return rows, np.full(len(found), k), group


def _in_conflict(geom: Geometry, run: _Rollout) -> BoolArray:
    """(n,) the UAVs of row 0 of ``run`` in a pair that loses separation (with a UAV or an intruder)."""
    ia, ib = geom.pair_a, geom.pair_b
    hit = (run.step_min_m[0] <= geom.separation_m).any(axis=0)  # (P,)
    out = np.zeros(geom.n, dtype=bool)
    out[ia[hit[:ia.size]]] = out[ib[hit[:ia.size]]] = True
    out |= hit[ia.size:].reshape(geom.n, -1).any(axis=1)
    return out


def _replan_one(geom: Geometry, params: ResolverParams, best: _Best, base: _Rollout, repair: bool,
                rng: np.random.Generator, out_of_time: Callable[[], bool],
                check: Callable[[], None] | None = None) -> _Best:
    """The first improvement from re-planning one UAV by beam search against the others as they are.

    Candidates: the UAVs in conflict (while there is one), else those with a delay, largest
    weighted delay first.
    """
    d = delays(geom, base.final)[0] * geom.weight
    candidates = _in_conflict(geom, base) if best.conflict else d > 0
    for uav in np.flatnonzero(candidates)[np.argsort(-d[candidates], kind="stable")]:
        if out_of_time():
            break
        choice = replan(geom, best.choice, int(uav), params.beam_width, rng, check)
        if choice is not None:
            cand, _, _ = _best_of(geom, params, simulate(geom, choice[None]), repair)
            if cand.beats(best, repair):
                return cand
    return best


def _large_neighbourhood(geom: Geometry, params: ResolverParams, best: _Best, rng: np.random.Generator,
                         out_of_time: Callable[[], bool], check: Callable[[], None] | None,
                         repair: bool, workers: Workers | None = None) -> tuple[_Best, int]:
    """The large-neighbourhood search (:mod:`gcs.resolver.lns`) on the conflict-free ``best``, its result
    re-checked, and the tries it spent."""
    choice, tries = improve(geom, params, best.choice, rng, out_of_time, check, workers)
    if np.array_equal(choice, best.choice):
        return best, tries
    cand, _, _ = _best_of(geom, params, simulate(geom, choice[None]), repair)
    return (cand if cand.beats(best, repair) else best), tries


def _tau_update(geom: Geometry, params: ResolverParams, variant: Variant, tau: FloatArray, rollout: _Rollout,
                order: IntArray, score: FloatArray) -> FloatArray:
    """Evaporate and deposit (Eq. 12 + 16, or Eq. 17-18 for the ranked variants)."""
    rows = order[:params.gamma] if variant.ranked else order
    laid = _deposit(geom, rollout, rows, params.deposit / (score[rows] + params.delay_floor_m))
    return np.maximum((1.0 - params.evaporation) * tau + laid, _TAU_FLOOR)


def run_colony(problem: Problem, variant: Variant, *, seed: int, deadline_s: float | None = None,
               now_s: Callable[[], float] | None = None, work_evals: int | None = None) -> Plan:
    """Solve ``problem`` with ``variant`` (the engine behind every :class:`~gcs.resolver.model.Resolver`).

    ``work_evals``: a budget of separation evaluations (:mod:`gcs.resolver.work`), checked
    where the deadline is; the plan's ``work_evals`` is what the solve spent, its check included.
    """
    meter = WorkMeter(work_evals)
    threads = problem.params.search_threads if variant.beam_search else 1
    with ExitStack() as stack, meter.counting():
        # improved+'s independent beam searches also run on these threads (the plan is the same on any count)
        pool = stack.enter_context(ThreadPoolExecutor(threads - 1, "gcs-search")) if threads > 1 else None
        plan = _run_colony(problem, variant, seed, deadline_s, now_s, meter, Workers(pool, threads))
    return replace(plan, work_evals=meter.evals)


def _run_colony(problem: Problem, variant: Variant, seed: int, deadline_s: float | None,
                now_s: Callable[[], float] | None, meter: WorkMeter, workers: Workers) -> Plan:
    params = problem.params
    geom = Geometry.from_problem(problem)
    rng = np.random.default_rng(seed)
    batches = max(1, params.ants // geom.n, params.min_batches if variant.repair_first else 1)
    tau = np.full((geom.n, geom.steps, geom.k), params.initial_pheromone)
    t_start = now_s() if now_s is not None else 0.0

    cut = [False]  # whether the deadline ran out anywhere (warm start, polish, iterations): not reproducible
    cut_work = [False]  # whether the work budget ran out anywhere (reproducible: it counts, it does not time)
    # improved+ is punctual: its long phases check the deadline (less a reserve for the plan) between bounded
    # pieces of work (gcs.resolver.deadline); basic and improved check it as the seed's colony does
    timer = (Deadline(now_s, t_start, deadline_s) if variant.local_search and deadline_s is not None
             and now_s is not None else None)
    check = None if timer is None else timer.check
    late = None if timer is None else timer.due

    def out_of_time() -> bool:
        if timer is not None:
            cut[0] = timer.due()
        elif deadline_s is not None and now_s is not None and now_s() - t_start >= deadline_s:
            cut[0] = True
        if meter.spent():
            cut_work[0] = True
        return cut[0] or cut_work[0]

    best: _Best | None = None
    others: list[IntArray] = []  # the warm starts not taken
    repair = variant.repair_first
    beam_rng = np.random.default_rng([seed, 1]) if variant.beam_search and params.beam_width else None
    hinted = hinted_choice(geom, problem) if variant.beam_search and problem.hints else None
    if hinted is not None:  # e.g. the plan in flight: when it is conflict-free, the search starts from it
        best, _, _ = _best_of(geom, params, simulate(geom, hinted[None]), repair)
    if beam_rng is not None and (best is None or best.conflict):
        cheap = None if timer is None or deadline_s is None or now_s is None else \
            (lambda: now_s() - t_start < _WARM_SHARE * deadline_s)
        warm = sequential_plans(geom, params.beam_width, beam_rng, out_of_time, params.warm_starts, check, cheap)
        if warm:
            cand, order, _ = _best_of(geom, params, simulate(geom, np.stack(warm)), repair)
            best = cand if cand.beats(best, repair) else best
            others = [warm[int(i)] for i in order[1:]]  # the other starts, best first
    lns_rng = np.random.default_rng([seed, 2]) if variant.beam_search and params.lns_tries else None
    lns_at = [np.inf]  # the objective the large-neighbourhood search last started from
    lns_left = [params.lns_tries]  # its tries left: lns_tries is the whole solve's, restarts included

    def search_more(plan: _Best, patience: int = params.lns_patience, restart: bool = False) -> _Best:
        """The large-neighbourhood search from a conflict-free plan better than any it started from before
        (``restart``: from any conflict-free plan)."""
        if (lns_rng is None or plan.conflict or not (restart or plan.objective < lns_at[0]) or lns_left[0] <= 0
                or out_of_time()):
            return plan
        lns_at[0] = min(lns_at[0], plan.objective)
        budget = replace(params, lns_tries=lns_left[0], lns_patience=patience,
                         lns_beam=params.lns_beam * (_RESTART_BEAM if restart else 1))
        better, tries = _large_neighbourhood(geom, budget, plan, lns_rng, out_of_time, check, repair, workers)
        lns_left[0] -= tries
        lns_at[0] = min(lns_at[0], better.objective)
        return better

    if best is not None:
        best = search_more(best)
        # when that search stalls (it ends before the deadline and the work budget), the basin it started in
        # is spent: search again from each other warm start in turn (the best start is not always the best
        # basin), keeping the best plan found
        # (then, while time is left, from perturbations of the best plan: iterated local search)
        kicks = 0
        while (lns_rng is not None and not best.conflict and best.objective > 0.0 and lns_left[0] > 0
               and not out_of_time()):
            if others:
                start: IntArray | None = others.pop(0)
            else:
                kicks += 1
                if kicks > _KICKS:
                    break
                try:
                    start = kick(geom, params, best.choice, lns_rng, check, workers)
                except DeadlinePassedError:
                    break
            if start is None:
                continue
            plan, _, _ = _best_of(geom, params, simulate(geom, start[None]), repair)
            # (a shorter patience: most restarts lead nowhere, the rare good one fast)
            better = search_more(plan, max(1, params.lns_patience // _RESTART_PATIENCE), restart=True)
            best = better if better.beats(best, repair) else best
    history: list[float] = []
    stale, polished, reason = 0, False, "iterations"
    stalled, mark = 0, np.inf  # iterations in conflict since the shortfall last fell by 1 %, and its value then
    for iteration in range(params.iterations):
        # with a plan in hand, a late iteration is abandoned; without one, it is finished cheaply (no redraws),
        # and when it is late from the start, it is a single joint plan: the best effort that time allows
        rows = 1 if best is None and late is not None and late() else batches
        try:
            rollout = _construct(geom, params, variant, tau, rows, rng, late, abandon=best is not None)
        except DeadlinePassedError:
            break
        cand, order, score = _best_of(geom, params, rollout, repair)
        if cand.beats(best, repair):
            best, stale, polished = cand, 0, False
            best = search_more(best)
        else:
            stale += 1
        assert best is not None
        last = iteration == params.iterations - 1
        idle = stalled if best.conflict else stale  # in conflict, only a 1 % smaller shortfall is progress
        if variant.local_search and not polished and (idle >= params.polish_after or last):
            better = _polish(geom, params, best, out_of_time, repair, beam_rng, check)
            polished = better is best  # a plan that improved may improve again once it stands
            if not polished:
                best, stale = search_more(better), 0
        elif variant.local_search and best.conflict and idle and (idle % params.polish_after == 0 or last):
            # stuck in conflict: polish this iteration's best instead (the colony explores elsewhere),
            # and restart the colony when it has stood still for long
            better = _polish(geom, params, cand, out_of_time, repair, beam_rng, check)
            if better.beats(best, repair):
                best, stale, polished = better, 0, False
            elif idle % (3 * params.polish_after) == 0:
                tau = np.full_like(tau, params.initial_pheromone)
        history.append(best.objective)
        stalled = 0 if best.shortfall < _STALL_GAIN * mark else stalled + 1
        mark = best.shortfall if stalled == 0 else mark
        tau = _tau_update(geom, params, variant, tau, rollout, order, score)
        if not best.conflict and best.objective <= 0.0:
            reason = "zero_delay"
        elif not best.conflict and params.patience and stale >= params.patience:
            reason = "converged"
        elif best.conflict and params.patience and stalled >= params.patience:
            reason = "stalled"
        elif out_of_time():
            reason = "deadline" if cut[0] else "budget"
        else:
            continue
        break
    assert best is not None
    if cut[0] or (timer is not None and timer.passed):
        reason = "deadline"  # even if it then stopped for another reason: a part of the search was cut short
    elif cut_work[0]:
        reason = "budget"  # likewise, by the work budget
    return build_plan(problem, geom, variant.name, seed, best.choice, tuple(history), reason)


def build_plan(problem: Problem, geom: Geometry, algorithm: str, seed: int, choice: IntArray,
               history: tuple[float, ...], stop_reason: str) -> Plan:
    """Fly one joint plan ``choice`` (steps, n) and describe it as a :class:`Plan`."""
    run = simulate(geom, choice[None])
    flying = run.active[0, :-1]  # (steps, n)
    path, heading = to_xy(run.pos_m[0]), np.rad2deg(run.heading_rad[0, 1:])
    speed = np.where(flying, geom.speeds(choice), 0.0)
    d = delays(geom, run.final)[0]
    uavs = []
    for i, u in enumerate(problem.uavs):
        arrays = [np.array(a[:, i]) for a in (path, speed, heading)]
        for a in arrays:
            a.flags.writeable = False
        arrived = None if run.active[0, -1, i] else int(flying[:, i].sum()) - 1
        uavs.append(UavPlan(u.id, float(d[i]), arrays[0], arrays[1], arrays[2], arrived))
    min_sep = float(np.min(run.step_min_m, initial=np.inf))
    return Plan(algorithm=algorithm, seed=seed, feasible=bool(min_sep > geom.separation_m),
                total_delay_m=float(d.sum()), objective=float(d @ geom.weight), min_separation_m=min_sep,
                iterations_run=len(history), best_history=history, uavs=tuple(uavs), stop_reason=stop_reason)


@dataclass(frozen=True)
class ColonyResolver:
    """A :class:`~gcs.resolver.model.Resolver` running :func:`run_colony` with a fixed variant.

    ``params``, when given, replaces the problem's own parameters.
    """

    variant: Variant
    params: ResolverParams | None = None

    def solve(self, problem: Problem, *, seed: int, deadline_s: float | None = None,
              now_s: Callable[[], float] | None = None, work_evals: int | None = None) -> Plan:
        if self.params is not None:
            problem = replace(problem, params=self.params)
        return run_colony(problem, self.variant, seed=seed, deadline_s=deadline_s, now_s=now_s,
                          work_evals=work_evals)


class BasicACO(ColonyResolver):
    """The seed's basic ant colony (Eq. 11-12, 16)."""

    def __init__(self, params: ResolverParams | None = None) -> None:
        super().__init__(BASIC, params)


class ImprovedACO(ColonyResolver):
    """The seed's improved ant colony: angle information (Fig. 4) and ranked deposit (Eq. 17-18)."""

    def __init__(self, params: ResolverParams | None = None) -> None:
        super().__init__(IMPROVED, params)


class ImprovedPlusACO(ColonyResolver):
    """Ours: progress-to-goal heuristic, ranked deposit, local search on the standing best plan."""

    def __init__(self, params: ResolverParams | None = None) -> None:
        super().__init__(IMPROVED_PLUS, params)
        beam_kernel.ready()  # its beam search is compiled: built or loaded now, not under a solve's deadline


ALGORITHMS: dict[str, Callable[[ResolverParams | None], ColonyResolver]] = {
    "basic": BasicACO, "improved": ImprovedACO, "improved+": ImprovedPlusACO}


def make_resolver(algorithm: str, params: ResolverParams | None = None) -> ColonyResolver:
    """The resolver named ``algorithm`` (a key of :data:`ALGORITHMS`)."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r} (known: {', '.join(ALGORITHMS)})")
    return ALGORITHMS[algorithm](params)
