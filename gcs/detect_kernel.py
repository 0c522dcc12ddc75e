"""The compiled pair search of :func:`gcs.detection.detect` (issue 11): swept boxes on a grid, exact intervals.

Every track's path over the look-ahead, ``p`` to ``p + v T_A``, lies in an axis-aligned box;
grown by half the protection zone on each side (``D_hor / 2`` horizontally, ``D_ver / 2`` in
altitude, plus a rounding slack), two tracks can only conflict within ``T_A`` if their boxes
overlap: at the time they are within the zone, each is inside its own box and the two points
are less than a zone apart on every axis.  So the boxes are the screen, whatever the speeds:
unlike the speed bound of Eq. 1 (a circle of radius ``R_TA`` round every track), a box follows
the track's own course, and a fast track needs no separate path.

The boxes are binned on a uniform 3-D grid (:func:`gcs.detection._grid`: cells about the size of
a typical box, a few cells per track; a box reaching beyond the grid is clamped to its border
cells, which keeps every overlap: clamping is monotone).  Each track's cells hold it; a pair is looked at only in the
first cell both boxes cover (the greatest of their lowest cell indices on each axis), so it is
looked at once, and only by its lower-numbered track.  A box that would cover more than
:data:`BIG_CELLS` cells (a very fast track, or one far from the others on a sparse grid) is
kept out of the grid and tested against every other track directly.

A pair whose boxes overlap (a *candidate*) gets the exact interval math of
:func:`gcs.detection.pair_intervals`, operation for operation, so the result is the same as
the brute-force reference's.  Hits come out sorted by (i, j), i < j.  Compiled with numba
(``cache=True``: built once, about 5 s, then loaded); the GIL is released while it runs.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

BIG_CELLS = 512  # a box covering more cells than this is tested against every track instead
_INF = math.inf


@nb.njit(cache=True, nogil=True)
def _interval(dx: float, dy: float, vx: float, vy: float, dz: float, dvz: float, d_hor: float, d_ver: float,
              t_a: float, eps_speed2: float, eps_vspeed: float) -> tuple[float, float]:
    """(t_in, t_out) of one pair as :func:`gcs.detection._intervals` computes them (a conflict iff t_in < t_out)."""
    a = vx * vx + vy * vy
    if a > eps_speed2:
        cross = dx * vy - dy * vx
        disc = a * (d_hor * d_hor) - cross * cross
        if disc > 0.0:
            b = dx * vx + dy * vy
            c = dx * dx + dy * dy - d_hor * d_hor
            q = -(b + math.copysign(math.sqrt(disc), b))
            r1, r2 = q / a, c / q
            h_lo, h_hi = min(r1, r2), max(r1, r2)
        else:
            return _INF, -_INF
    else:
        c = dx * dx + dy * dy - d_hor * d_hor
        if c < 0.0:
            h_lo, h_hi = -_INF, _INF
        else:
            return _INF, -_INF
    if abs(dvz) > eps_vspeed:
        r1, r2 = (-d_ver - dz) / dvz, (d_ver - dz) / dvz
        v_lo, v_hi = min(r1, r2), max(r1, r2)
    elif abs(dz) < d_ver:
        v_lo, v_hi = -_INF, _INF
    else:
        return _INF, -_INF
    return max(max(h_lo, v_lo), 0.0), min(min(h_hi, v_hi), t_a)


@nb.njit(cache=True, nogil=True)
def _cells_of(c_lo: np.ndarray, c_hi: np.ndarray, k: int, nyz: int, nz: int, out: np.ndarray) -> int:
    """The cells of box ``k`` (not big: at most BIG_CELLS) into ``out``; how many."""
    m = 0
    for cx in range(c_lo[0, k], c_hi[0, k] + 1):
        for cy in range(c_lo[1, k], c_hi[1, k] + 1):
            for cz in range(c_lo[2, k], c_hi[2, k] + 1):
                out[m] = cx * nyz + cy * nz + cz
                m += 1
    return m


@nb.njit(cache=True, nogil=True)
def _overlap(lo: np.ndarray, hi: np.ndarray, a: int, b: int) -> bool:
    return not (lo[0, a] >= hi[0, b] or lo[0, b] >= hi[0, a] or lo[1, a] >= hi[1, b]
                or lo[1, b] >= hi[1, a] or lo[2, a] >= hi[2, b] or lo[2, b] >= hi[2, a])


@nb.njit(cache=True, nogil=True)
def detect_pairs(x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray, z: np.ndarray, vz: np.ndarray,
                 t_a: float, d_hor: float, d_ver: float, eps_speed2: float, eps_vspeed: float,
                 slack_rel: float, slack_m: float, origin: np.ndarray, size: np.ndarray, dims: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """The conflicting pairs (see the module): ``ij`` (2, K) sorted by (i, j), ``cols`` (4, K) of
    t_in, t_out, t_cpa, d_cpa; and the number of candidates (pairs whose boxes overlap)."""
    n = x.shape[0]
    grow = 1.0 + slack_rel
    half = (0.5 * d_hor * grow + slack_m, 0.5 * d_hor * grow + slack_m, 0.5 * d_ver * grow + slack_m)
    lo = np.empty((3, n))
    hi = np.empty((3, n))
    c_lo = np.empty((3, n), dtype=np.int64)
    c_hi = np.empty((3, n), dtype=np.int64)
    for axis in range(3):
        pos, vel = (x, vx) if axis == 0 else ((y, vy) if axis == 1 else (z, vz))
        for k in range(n):
            p = pos[k]
            q = p + vel[k] * t_a
            pad = half[axis] + slack_rel * (abs(p) + abs(q))
            lo[axis, k] = min(p, q) - pad
            hi[axis, k] = max(p, q) + pad
        top = dims[axis] - 1  # a box beyond the grid is clamped to its border cells: overlaps still share one
        for k in range(n):
            c_lo[axis, k] = min(max(math.floor((lo[axis, k] - origin[axis]) / size[axis]), 0), top)
            c_hi[axis, k] = min(max(math.floor((hi[axis, k] - origin[axis]) / size[axis]), 0), top)
    nz = dims[2]
    nyz = dims[1] * nz
    big = np.zeros(n, dtype=np.bool_)
    cells = np.empty(BIG_CELLS, dtype=np.int64)  # one box's cells
    count = np.zeros(dims[0] * nyz + 1, dtype=np.int64)
    n_big = 0
    for k in range(n):
        span = (c_hi[0, k] - c_lo[0, k] + 1) * (c_hi[1, k] - c_lo[1, k] + 1) * (c_hi[2, k] - c_lo[2, k] + 1)
        if span > BIG_CELLS:
            big[k] = True
            n_big += 1
            continue
        for r in range(_cells_of(c_lo, c_hi, k, nyz, nz, cells)):
            count[cells[r] + 1] += 1
    start = np.cumsum(count)  # cell c holds entries[start[c]:start[c + 1]], in track order
    fill = start.copy()
    entries = np.empty(start[-1], dtype=np.int64)
    bigs = np.empty(n_big, dtype=np.int64)
    n_big = 0
    for k in range(n):
        if big[k]:
            bigs[n_big] = k
            n_big += 1
            continue
        for r in range(_cells_of(c_lo, c_hi, k, nyz, nz, cells)):
            entries[fill[cells[r]]] = k
            fill[cells[r]] += 1
    # Each entry's box and lowest cell, in entry order: the inner loop below reads them in sequence.
    n_entries = entries.shape[0]
    e_box = np.empty((n_entries, 6))
    e_cell = np.empty((n_entries, 3), dtype=np.int64)
    for r in range(n_entries):
        b = entries[r]
        for axis in range(3):
            e_box[r, axis] = lo[axis, b]
            e_box[r, 3 + axis] = hi[axis, b]
            e_cell[r, axis] = c_lo[axis, b]
    cursor = start[:-1].copy()  # cell c's entry of the track being looked at (tracks come in order)
    cap = 1024 + 4 * n
    cols = np.empty((4, cap))
    ij = np.empty((2, cap), dtype=np.int64)
    buf = np.empty(max(n, 1), dtype=np.int64)  # one track's candidates
    m = 0
    candidates = 0
    for a in range(n):
        nc = 0
        if big[a]:
            for b in range(a + 1, n):
                if _overlap(lo, hi, a, b):
                    buf[nc] = b
                    nc += 1
        else:
            ax0, ay0, az0 = lo[0, a], lo[1, a], lo[2, a]
            ax1, ay1, az1 = hi[0, a], hi[1, a], hi[2, a]
            cx, cy, cz = c_lo[0, a], c_lo[1, a], c_lo[2, a]
            for q in range(_cells_of(c_lo, c_hi, a, nyz, nz, cells)):
                c = cells[q]
                here = cursor[c]  # a's own entry: the tracks after a in this cell follow it
                cursor[c] = here + 1
                for r in range(here + 1, start[c + 1]):
                    # only in the first cell both cover: each pair once
                    if (max(cx, e_cell[r, 0]) * nyz + max(cy, e_cell[r, 1]) * nz + max(cz, e_cell[r, 2])) != c:
                        continue
                    if not (ax0 >= e_box[r, 3] or e_box[r, 0] >= ax1 or ay0 >= e_box[r, 4] or e_box[r, 1] >= ay1
                            or az0 >= e_box[r, 5] or e_box[r, 2] >= az1):
                        buf[nc] = entries[r]
                        nc += 1
            for r in range(n_big):
                b = bigs[r]
                if b > a and _overlap(lo, hi, a, b):
                    buf[nc] = b
                    nc += 1
        candidates += nc
        if nc > 1:
            buf[:nc].sort()
        for r in range(nc):
            b = buf[r]
            dx, dy = x[b] - x[a], y[b] - y[a]
            dvx, dvy = vx[b] - vx[a], vy[b] - vy[a]
            t_in, t_out = _interval(dx, dy, dvx, dvy, z[b] - z[a], vz[b] - vz[a], d_hor, d_ver, t_a,
                                    eps_speed2, eps_vspeed)
            if not t_in < t_out:
                continue
            s2 = dvx * dvx + dvy * dvy
            t_cpa = max(-(dx * dvx + dy * dvy) / s2 if s2 > eps_speed2 else 0.0, 0.0)
            if m == cols.shape[1]:
                cols, ij = _grow(cols, ij, m)
            ij[0, m], ij[1, m] = a, b
            cols[0, m], cols[1, m], cols[2, m] = t_in, t_out, t_cpa
            cols[3, m] = math.hypot(dx + dvx * t_cpa, dy + dvy * t_cpa)
            m += 1
    return ij[:, :m].copy(), cols[:, :m].copy(), candidates


@nb.njit(cache=True, nogil=True)
def _grow(cols: np.ndarray, ij: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    cap = cols.shape[1] * 2
    c2 = np.empty((cols.shape[0], cap))
    i2 = np.empty((2, cap), dtype=np.int64)
    c2[:, :n] = cols[:, :n]
    i2[:, :n] = ij[:, :n]
    return c2, i2


@nb.njit(cache=True, nogil=True)
def component_roots(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The connected components of ``n`` nodes joined by the edges ``a[k]``-``b[k]``: each node's root
    (the least node of its component), by union-find with path halving."""
    parent = np.arange(n)
    for k in range(a.shape[0]):
        x, y = a[k], b[k]
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        while parent[y] != y:
            parent[y] = parent[parent[y]]
            y = parent[y]
        if x < y:
            parent[y] = x
        elif y < x:
            parent[x] = y
    for x in range(n):  # parents are never above their children: one pass in order flattens it
        parent[x] = parent[parent[x]]
    return parent


def ready() -> None:
    """Build (or load) the compiled code before anything is timed."""
    e = np.zeros(0)
    component_roots(1, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    detect_pairs(e, e, e, e, e, e, 1.0, 1.0, 1.0, 1e-18, 1e-9, 1e-9, 1e-3, np.zeros(3), np.ones(3),
                 np.ones(3, dtype=np.int64))
