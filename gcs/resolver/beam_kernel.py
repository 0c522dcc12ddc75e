"""The beam search's inner loop, compiled (numba): one UAV's route among fixed obstacle segments.

:func:`search` is the search of :func:`gcs.resolver.sequential.plan_many` for one UAV, with the
same model and rules (see that module): every state of the beam tries all K manoeuvres; a
manoeuvre is kept only when it stays strictly more than ``sep_m`` from every live obstacle
segment during the step (exact closest approach of straight segments, nothing sampled); the
first manoeuvre that captures the goal ends the search; the survivors are ranked by distance to
the goal (to the mm) and then by the tie rule, one state per cell and heading is kept, and the
beam keeps the ``nearest`` first and a random draw of the rest.

Why compiled: in numpy a step costs a fixed ~40 array calls whatever the beam (about 5 ms per
20-step search), so the large-neighbourhood search managed ~80 tries per second.  Here a step
is a few microseconds per state.  Separation is measured exactly as in
:func:`gcs.resolver.separation.segment_min_distance` (the time of closest approach clamped to
the interval); :func:`gcs.resolver.separation.segment_min_distance` stays the referee's and the
colony's.

Positions and velocities are complex ``x + 1j y`` (m, m/s), headings in radians counter-clockwise
from +x (the seed's convention).  Obstacles are ``(steps, M)`` arrays: segment ``j`` of step ``k``
is at ``o_pos`` at ``o_from`` s into the step and flies ``o_vel`` until ``o_to`` (``o_to <= o_from``:
not live, e.g. padding or a UAV that has arrived).  Nothing here reads a clock: the caller checks
its deadline between searches.  The random draws come from numba's generator, seeded per search
(``seed``), so a search is reproducible.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

CELL_RANGE = 1 << 18  # a state's cell indices wrap at this (its key: 18 + 18 bits of cell, 12 of turn count)
TURN_RANGE = 1 << 12
_TIE_BITS = 25  # the rank key: distance in mm (saturated), then the tie (offset to be >= 0) in these bits
_TIE_ZERO = 1 << 24
RANDOM_TIE = 1 << 24  # a "random" tie is an integer drawn below this ("late"/"early" ties stay below it too)
_DIST_CAP = (1 << (63 - _TIE_BITS)) - 1
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)
_FIRST_ROOM = 256  # a search first runs with room for this many states a step (a wider beam re-runs when it fills)

# the compiled search, built on first use (numba caches it on disk, next to this module): a process-wide cache of
# code, not of state
_search: Any = None


def ready() -> None:
    """Build the compiled search (or load it from numba's cache: ~0.3 s; building it takes ~15 s) and run it
    once, so that no solve pays for it under its deadline.  ``improved+``'s resolver calls this when made."""
    one = np.zeros((1, 0))
    search(0j, 0.0, 1j, np.ones(3), np.zeros(3), np.zeros(3, dtype=np.int64), 1.0, 1.0, 1.0, 2, 1, 0, 0, np.inf,
           one.astype(complex), one.astype(complex), one, one)


def _compiled() -> Any:
    global _search
    if _search is None:
        _search = njit(cache=True, nogil=True)(_search_py)
    return _search


def _c(array: np.ndarray, dtype: Any) -> np.ndarray:
    """``array`` as the compiled search takes it (C order, the one dtype): one compiled signature."""
    return np.ascontiguousarray(array, dtype=dtype)


def search(start_m: complex, heading0_rad: float, goal_m: complex, speed_mps: np.ndarray, turn_rad: np.ndarray,
           turn_step: np.ndarray, step_s: float, sep_m: float, cell_m: float, beam: int, nearest: int,
           tie_sign: int, seed: int, max_delay_m: float, o_pos: np.ndarray, o_vel: np.ndarray, o_from: np.ndarray,
           o_to: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    """One beam search (see the module): ``(status, choice, pos_m, vel_mps, t_end_s, delay_m, evals)``.

    ``status`` 0: blocked (no state survived some step); 1: a route, ``delay_m`` 0 when it
    arrives, else the distance left after the last step.  ``choice``/``pos_m``/``vel_mps``/
    ``t_end_s`` (steps,): each step's manoeuvre and segment (after an arrival: manoeuvre K // 2,
    ``t_end`` 0).  ``speed_mps``/``turn_rad``/``turn_step`` (K,): each manoeuvre's speed, turn and
    turn count (-1, 0, 1).  ``max_delay_m``: states that cannot end within this of the goal (even
    flying straight at top speed for the steps left) are dropped (``inf``: none).  ``tie_sign``: -1
    "late", 1 "early", 0 "random".  ``evals``: separation evaluations made (the work clock's unit,
    :mod:`gcs.resolver.work`).
    """
    args = (complex(start_m), float(heading0_rad), complex(goal_m), _c(speed_mps, np.float64), _c(turn_rad, np.float64),
            _c(turn_step, np.int64), float(step_s), float(sep_m), float(cell_m), int(beam), int(nearest),
            int(tie_sign), int(seed), float(max_delay_m))
    obstacles = (_c(o_pos, np.complex128), _c(o_vel, np.complex128), _c(o_from, np.float64), _c(o_to, np.float64))
    cap = min(beam, _FIRST_ROOM) * speed_mps.size
    evals = 0
    while True:  # room for the candidates of a beam of _FIRST_ROOM states, then more only when a search needs it
        result: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int] = _compiled()(
            *args, cap, *obstacles)
        evals += result[6]
        if result[0] != 2:
            return (*result[:6], evals)
        cap *= 4


def _search_py(start_m: Any, heading0_rad: Any, goal_m: Any, speed_mps: Any, turn_rad: Any, turn_step: Any,
               step_s: Any, sep_m: Any, cell_m: Any, beam: Any, nearest: Any, tie_sign: Any, seed: Any,
               max_delay_m: Any, cap: Any, o_pos: Any, o_vel: Any, o_from: Any, o_to: Any) -> Any:
    np.random.seed(seed)
    steps, m_count = o_pos.shape
    k_count = speed_mps.size
    reach = speed_mps * step_s
    top = reach.max()
    rot = speed_mps * np.exp(1j * turn_rad)
    reach_sep = sep_m + top
    screen2 = reach_sep ** 2
    sep_lo2, sep_hi2 = (sep_m * (1.0 - 1e-9)) ** 2, (sep_m * (1.0 + 1e-9)) ** 2
    # the layers, flat: layer k is [h_off[k], h_off[k + 1]); each kept state's parent (its index in the layer
    # before), manoeuvre and segment.  Room for ``cap`` candidates a step (so cap // K states)
    h_cap = steps * (cap // k_count) + 1
    h_parent = np.zeros(h_cap, np.int64)
    h_choice = np.zeros(h_cap, np.int64)
    h_pos = np.zeros(h_cap, np.complex128)
    h_vel = np.zeros(h_cap, np.complex128)
    h_t = np.zeros(h_cap)
    h_off = np.zeros(steps + 1, np.int64)
    # the beam, and the buffers of a step's candidates
    pos, pos2 = np.zeros(cap, np.complex128), np.zeros(cap, np.complex128)
    hdg, hdg2 = np.zeros(cap), np.zeros(cap)
    turns, turns2 = np.zeros(cap, np.int64), np.zeros(cap, np.int64)
    late, late2 = np.zeros(cap, np.int64), np.zeros(cap, np.int64)
    pos[0], hdg[0] = start_m, heading0_rad
    n_beam = 1
    c_parent, c_choice = np.empty(cap, np.int64), np.empty(cap, np.int64)
    c_next, c_vel = np.empty(cap, np.complex128), np.empty(cap, np.complex128)
    c_turns, c_late = np.empty(cap, np.int64), np.empty(cap, np.int64)
    c_rank, c_key, uniq = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
    sel, rest, chosen = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.bool_)
    kept = np.empty(cap, np.int64)
    bits = 1
    while (1 << bits) < 2 * cap:
        bits += 1
    table, owner, stamp = np.zeros(1 << bits, np.int64), np.empty(1 << bits, np.int64), np.full(1 << bits, -1, np.int64)
    shift, mask = np.uint64(64 - bits), np.uint64((1 << bits) - 1)
    vel = np.zeros(k_count, np.complex128)
    t_end = np.zeros(k_count)
    capture = np.zeros(k_count, np.bool_)
    ok = np.zeros(k_count, np.bool_)
    evals = 0
    last = steps - 1  # the layer the route ends in
    end = -1  # its state there
    arrived = False
    live = np.zeros(m_count, np.int64)
    runs = np.zeros(m_count, np.complex128)
    inv_run2 = np.zeros(m_count)
    for k in range(steps):
        n_cand = 0
        # this step's live obstacle segments near the beam's bounding box
        x_lo, x_hi, y_lo, y_hi = np.inf, -np.inf, np.inf, -np.inf
        for b in range(n_beam):
            x_lo, x_hi = min(x_lo, pos[b].real), max(x_hi, pos[b].real)
            y_lo, y_hi = min(y_lo, pos[b].imag), max(y_hi, pos[b].imag)
        n_live = 0
        for j in range(m_count):
            t_from, t_to = o_from[k, j], o_to[k, j]
            if not t_to > t_from:
                continue
            a0 = o_pos[k, j]
            run = o_vel[k, j] * (t_to - t_from)
            a1 = a0 + run
            if (min(a0.real, a1.real) > x_hi + reach_sep or max(a0.real, a1.real) < x_lo - reach_sep
                    or min(a0.imag, a1.imag) > y_hi + reach_sep or max(a0.imag, a1.imag) < y_lo - reach_sep):
                continue
            run2 = run.real * run.real + run.imag * run.imag
            live[n_live], runs[n_live], inv_run2[n_live] = j, run, 1.0 / run2 if run2 > 0.0 else 1.0
            n_live += 1
        if n_beam * k_count > cap:  # no room for this step's candidates: the caller runs it again with more
            return 2, np.zeros(steps, np.int64), np.zeros(steps, np.complex128), np.zeros(steps, np.complex128), \
                np.zeros(steps), 0.0, evals
        for b in range(n_beam):
            p = pos[b]
            to_goal = goal_m - p
            dist = abs(to_goal)
            ahead = np.exp(1j * hdg[b])
            onto = np.exp(1j * np.angle(to_goal)) if dist <= top else ahead  # (only a capture leg flies onto it)
            for c in range(k_count):
                capture[c] = dist <= top and dist <= reach[c]
                if capture[c]:  # the capture leg flies onto the goal and ends there
                    vel[c] = speed_mps[c] * onto
                    t_end[c] = dist / speed_mps[c]
                else:
                    vel[c] = ahead * rot[c]
                    t_end[c] = step_s
                ok[c] = True
            for jj in range(n_live):
                j = live[jj]
                t_from, t_to = o_from[k, j], o_to[k, j]
                w = p - o_pos[k, j]
                run = runs[jj]
                along = min(max((w.real * run.real + w.imag * run.imag) * inv_run2[jj], 0.0), 1.0)
                gx, gy = w.real - along * run.real, w.imag - along * run.imag
                if gx * gx + gy * gy > screen2:  # too far to meet within the step
                    continue
                for c in range(k_count):
                    if not ok[c]:
                        continue
                    dur = min(t_end[c], t_to) - t_from
                    if dur < 0.0:  # this piece starts after the manoeuvre has ended
                        continue
                    rp = p + vel[c] * t_from - o_pos[k, j]
                    rv = vel[c] - o_vel[k, j]
                    vv = rv.real * rv.real + rv.imag * rv.imag
                    t = 0.0
                    if vv > 0.0:
                        t = min(max(-(rp.real * rv.real + rp.imag * rv.imag) / vv, 0.0), dur)
                    evals += 1
                    dx, dy = rp.real + rv.real * t, rp.imag + rv.imag * t
                    d2 = dx * dx + dy * dy
                    # squared, with the exact distance only within a hair of the separation
                    if d2 <= sep_lo2 or (d2 <= sep_hi2 and abs(rp + rv * t) <= sep_m):
                        ok[c] = False
            for c in range(k_count):
                if capture[c] and ok[c]:  # the first capture ends the search: the UAV arrives, delay 0
                    h, leg = h_off[k], (b, c, p, vel[c], t_end[c])
                    h_parent[h], h_choice[h], h_pos[h], h_vel[h], h_t[h] = leg
                    h_off[k + 1] = h + 1
                    arrived, last, end = True, k, 0
                    break
            if arrived:
                break
            for c in range(k_count):
                if ok[c] and not capture[c]:
                    nxt = p + vel[c] * step_s
                    gx, gy = goal_m.real - nxt.real, goal_m.imag - nxt.imag
                    gap = np.sqrt(gx * gx + gy * gy)
                    if gap - (steps - 1 - k) * top > max_delay_m:  # cannot end within the delay allowed
                        continue
                    c_parent[n_cand], c_choice[n_cand], c_next[n_cand], c_vel[n_cand] = b, c, nxt, vel[c]
                    c_turns[n_cand] = turns[b] + turn_step[c]
                    c_late[n_cand] = late[b] + k * abs(turn_step[c])
                    tie = np.random.randint(0, RANDOM_TIE) if tie_sign == 0 else tie_sign * c_late[n_cand]
                    mm: Any = min(np.int64(np.rint(gap * 1000.0)), _DIST_CAP)
                    c_rank[n_cand] = (mm << _TIE_BITS) | (min(max(tie, -_TIE_ZERO), _TIE_ZERO - 1) + _TIE_ZERO)
                    cx = np.int64(np.rint(nxt.real / cell_m)) % CELL_RANGE
                    cy = np.int64(np.rint(nxt.imag / cell_m)) % CELL_RANGE
                    c_key[n_cand] = (cx * CELL_RANGE + cy) * TURN_RANGE + c_turns[n_cand] % TURN_RANGE
                    n_cand += 1
        if arrived:
            break
        if n_cand == 0:  # blocked: no manoeuvre of any state keeps separation
            return 0, np.zeros(steps, np.int64), np.zeros(steps, np.complex128), np.zeros(steps, np.complex128), \
                np.zeros(steps), 0.0, evals
        # one state per cell and heading, the best ranked of each key (an open-addressing map; ranks:
        # nearest the goal first, to the mm, then by the tie rule, then the first made)
        n_uniq = 0
        for i in range(n_cand):
            key = c_key[i]
            slot = (np.uint64(key) * _HASH_MUL) >> shift
            while stamp[slot] == k and table[slot] != key:  # (a slot is in use in this step when stamped so)
                slot = (slot + np.uint64(1)) & mask
            if stamp[slot] != k:
                stamp[slot], table[slot] = k, key
                owner[slot] = n_uniq
                uniq[n_uniq] = i
                n_uniq += 1
            elif c_rank[i] < c_rank[uniq[owner[slot]]]:
                uniq[owner[slot]] = i
        n_beam = 0
        if n_uniq > beam:  # the nearest, and a random draw of the rest (partial Fisher-Yates)
            n_in = 0
            chosen[:n_uniq] = False
            if nearest > 0:  # the nearest-th smallest rank (quickselect on a copy)
                for r in range(n_uniq):
                    sel[r] = c_rank[uniq[r]]
                lo, hi, kth = 0, n_uniq - 1, nearest - 1
                while lo < hi:
                    pivot = sel[(lo + hi) // 2]
                    i, j = lo, hi
                    while i <= j:
                        while sel[i] < pivot:
                            i += 1
                        while sel[j] > pivot:
                            j -= 1
                        if i <= j:
                            sel[i], sel[j] = sel[j], sel[i]
                            i += 1
                            j -= 1
                    if kth <= j:
                        hi = j
                    elif kth >= i:
                        lo = i
                    else:
                        break
                bar = sel[kth]
                for r in range(n_uniq):
                    if c_rank[uniq[r]] < bar:
                        chosen[r] = True
                        n_in += 1
                for r in range(n_uniq):
                    if n_in < nearest and not chosen[r] and c_rank[uniq[r]] == bar:
                        chosen[r] = True
                        n_in += 1
            n_rest = 0
            for r in range(n_uniq):
                if not chosen[r]:
                    rest[n_rest] = r
                    n_rest += 1
            for r in range(beam - n_in):
                x = r + np.random.randint(0, n_rest - r)
                rest[r], rest[x] = rest[x], rest[r]
                chosen[rest[r]] = True
            for r in range(n_uniq):
                if chosen[r]:
                    kept[n_beam] = uniq[r]
                    n_beam += 1
        else:
            for r in range(n_uniq):
                kept[r] = uniq[r]
            n_beam = n_uniq
        h = h_off[k]
        for r in range(n_beam):
            i = kept[r]
            b = c_parent[i]
            h_parent[h + r], h_choice[h + r], h_pos[h + r], h_vel[h + r], h_t[h + r] = \
                b, c_choice[i], pos[b], c_vel[i], step_s
            pos2[r], hdg2[r], turns2[r], late2[r] = c_next[i], hdg[b] + turn_rad[c_choice[i]], c_turns[i], c_late[i]
        h_off[k + 1] = h + n_beam
        pos[:n_beam], hdg[:n_beam], turns[:n_beam], late[:n_beam] = \
            pos2[:n_beam], hdg2[:n_beam], turns2[:n_beam], late2[:n_beam]
    delay = 0.0
    if not arrived:  # the state nearest the goal after the last step
        end = 0
        delay = abs(goal_m - pos[0])
        for b in range(1, n_beam):
            gap = abs(goal_m - pos[b])
            if gap < delay:
                end, delay = b, gap
    choice = np.full(steps, k_count // 2, np.int64)
    r_pos = np.zeros(steps, np.complex128)
    r_vel = np.zeros(steps, np.complex128)
    r_t = np.zeros(steps)
    idx = end
    for k in range(last, -1, -1):
        h = h_off[k] + idx
        choice[k], r_pos[k], r_vel[k], r_t[k] = h_choice[h], h_pos[h], h_vel[h], h_t[h]
        idx = h_parent[h]
    return 1, choice, r_pos, r_vel, r_t, delay, evals
