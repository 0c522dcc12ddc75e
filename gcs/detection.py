"""Pure conflict detection over numpy arrays (Section 1 of the seed).

One snapshot of N tracks goes in, the conflicting pairs come out, each with its
conflict interval ``[t_in, t_out]`` (relative to the snapshot time, within
``[0, T_A]``), its horizontal time of closest approach ``t_cpa`` and the horizontal
distance ``d_cpa`` at that time.  No I/O, no clock, no globals.

Frame and conventions: positions and velocities are east/north metres and m/s in
the local frame of the ground station; vertical separation is judged on altitude
(``alt_m``, climb rate ``vs_mps`` up positive), not on ENU up.  No angle appears here.

Geometry (linear extrapolation, Eq. 2-5).  For a pair (i, j) with
``dp = p_j - p_i``, ``dv = v_j - v_i``, ``dz = z_j - z_i``, ``dvz = w_j - w_i``:

* horizontal: ``|dp + dv t| < D_hor`` (open zone), a quadratic in t; when
  ``|dv|`` is zero (Step 2 of the seed) the pair is in conflict over all of
  ``[0, T_A]`` iff ``|dp| < D_hor``;
* vertical: ``|dz + dvz t| < D_ver`` (open); ``dvz = 0``: all time iff ``|dz| < D_ver``;
* conflict interval = horizontal ∩ vertical ∩ ``[0, T_A]``, a conflict iff it is
  non-empty with ``t_in < t_out``.  A pair exactly ``D_hor`` apart, or whose paths are
  tangent to the zone, is not in conflict.

This per-pair math lives in :func:`pair_intervals`, shared by :func:`detect` and by
the brute-force reference :func:`detect_all_pairs`.

The screen (Eq. 1 and altitude layering).  A pair whose speeds are bounded by
``s_i, s_j`` (horizontal) and ``w_i, w_j`` (vertical) can only conflict within
``T_A`` if ``|dp| < D_hor + T_A (s_i + s_j)`` and ``|dz| < D_ver + T_A (w_i + w_j)``.
With ``s <= v_mh`` this is Eq. 1, ``R_TA = 2 T_A v_mh + D_hor``; :func:`detect` tests
each candidate pair against the bound of its own speeds, which is never looser.

Candidates come from a uniform grid hash: "slow" tracks (horizontal speed
``<= v_mh`` and ``|vs| <= v_mv``) are binned into cells ``R_TA / 2`` wide and
``D_ver + 2 T_A v_mv`` high (the altitude layers), sorted by cell, and only pairs
within two cells horizontally and one layer vertically (each unordered pair once,
through a half neighbourhood) are screened.  "Fast" tracks break the Eq. 1
assumption, so each of them is screened against every track whose east coordinate
is within its reach ``D_hor + T_A (s_fast + max s)`` (a vectorised sweep over the
tracks sorted by east).

The screen bounds carry a small slack for rounding, so the screen never drops a
pair that :func:`pair_intervals` would report: :func:`detect` returns exactly the
pairs and intervals of :func:`detect_all_pairs` for any finite input.  The cost is
about ``N`` times the neighbourhood occupancy plus, per fast track, the tracks in
its x-window (at most ``N``): not ``N^2`` while fast tracks are few.  See
docs/detection.md.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from gcs.config import DetectionConfig

_EPS_SPEED2_M2PS2 = 1e-18  # |dv|² below this is zero relative horizontal velocity
_EPS_VSPEED_MPS = 1e-9  # |dvz| below this is zero relative vertical velocity
_SLACK_REL = 1e-9  # screen bounds grow by this fraction ...
_SLACK_M = 1e-3  # ... plus this, so that rounding never drops a real conflict
_CHUNK_PAIRS = 1 << 16  # pairs handled at once: bounds memory on clustered input
_MAX_KEY = 1 << 62
_SUBDIV = 2  # grid cells are R_TA / _SUBDIV wide; the neighbourhood spans +-_SUBDIV cells

IntArray = np.ndarray
FloatArray = np.ndarray


@dataclass(frozen=True)
class DetectionParams:
    """Protection zone, look-ahead and the speed bounds of the screen (SI)."""

    horizontal_separation_m: float  # D_hor
    vertical_separation_m: float  # D_ver
    lookahead_s: float  # T_A
    max_horizontal_speed_mps: float  # v_mh of Eq. 1
    max_vertical_speed_mps: float  # bound used for altitude layering

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"DetectionParams.{name} must be a finite number > 0, got {value!r}")

    @classmethod
    def from_config(cls, cfg: DetectionConfig) -> DetectionParams:
        return cls(
            horizontal_separation_m=cfg.horizontal_separation_m,
            vertical_separation_m=cfg.vertical_separation_m,
            lookahead_s=cfg.lookahead_s,
            max_horizontal_speed_mps=cfg.max_horizontal_speed_mps,
            max_vertical_speed_mps=cfg.max_vertical_speed_mps,
        )

    @property
    def screen_radius_m(self) -> float:
        """R_TA of Eq. 1."""
        return 2.0 * self.lookahead_s * self.max_horizontal_speed_mps + self.horizontal_separation_m

    @property
    def layer_height_m(self) -> float:
        """Vertical counterpart of R_TA: the height of an altitude layer."""
        return 2.0 * self.lookahead_s * self.max_vertical_speed_mps + self.vertical_separation_m


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Conflicts:
    """The conflicting pairs of one snapshot, sorted by (i, j), with i < j.

    Times are relative to the snapshot time: ``0 <= t_in_s < t_out_s <= T_A``;
    ``t_cpa_s`` is the horizontal time of closest approach of the extrapolated tracks
    (0 when they are already diverging; it may lie beyond T_A, as the conflict's CPA
    need not fall inside the look-ahead) and ``d_cpa_m`` the horizontal distance then.  ``candidates`` counts the pairs
    that passed the screen (all N(N-1)/2 for :func:`detect_all_pairs`).
    The arrays are read-only.
    """

    i: IntArray
    j: IntArray
    t_in_s: FloatArray
    t_out_s: FloatArray
    t_cpa_s: FloatArray
    d_cpa_m: FloatArray
    candidates: int

    def __len__(self) -> int:
        return int(self.i.shape[0])


@dataclass(frozen=True, eq=False)
class PairIntervals:
    """Result of :func:`pair_intervals`: the rows (``hit``) of the K input pairs that
    are in conflict, and per hit row its interval and closest approach."""

    hit: IntArray
    t_in_s: FloatArray
    t_out_s: FloatArray
    t_cpa_s: FloatArray
    d_cpa_m: FloatArray


def _empty_or_always(inside: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """(lo, hi) of a separation that does not change: always where inside, else never."""
    lo = np.where(inside, -np.inf, np.inf)
    return lo, -lo


def _horizontal(dx: FloatArray, dy: FloatArray, vx: FloatArray, vy: FloatArray, d_m: float
                ) -> tuple[FloatArray, FloatArray]:
    """Open interval (lo, hi) of ``|dp + dv t| < d_m`` per row; empty is (inf, -inf)."""
    a = vx * vx + vy * vy
    b = dx * vx + dy * vy
    c = dx * dx + dy * dy - d_m * d_m
    moving = a > _EPS_SPEED2_M2PS2
    lo, hi = _empty_or_always(~moving & (c < 0.0))  # Step 2 of the seed: |dv| = 0
    cross = dx * vy - dy * vx
    disc = a * (d_m * d_m) - cross * cross  # = b² - a c by Lagrange's identity, without its cancellation
    crossing = moving & (disc > 0.0)  # disc == 0: tangent to the open zone, no conflict
    if crossing.any():
        ac, bc, cc = a[crossing], b[crossing], c[crossing]
        q = -(bc + np.copysign(np.sqrt(disc[crossing]), bc))  # never 0: |q| >= sqrt(disc) > 0
        r1, r2 = q / ac, cc / q  # the stable pair of roots: no -b + sqrt(b²-ac) cancellation
        lo[crossing] = np.minimum(r1, r2)
        hi[crossing] = np.maximum(r1, r2)
    return lo, hi


def _vertical(dz: FloatArray, dvz: FloatArray, d_m: float) -> tuple[FloatArray, FloatArray]:
    """Open interval (lo, hi) of ``|dz + dvz t| < d_m`` per row; empty is (inf, -inf)."""
    moving = np.abs(dvz) > _EPS_VSPEED_MPS
    lo, hi = _empty_or_always(~moving & (np.abs(dz) < d_m))  # dvz = 0
    vz = dvz[moving]
    r1, r2 = (-d_m - dz[moving]) / vz, (d_m - dz[moving]) / vz
    lo[moving] = np.minimum(r1, r2)
    hi[moving] = np.maximum(r1, r2)
    return lo, hi


def pair_intervals(dp: ArrayLike, dv: ArrayLike, dz: ArrayLike, dvz: ArrayLike,
                   params: DetectionParams) -> PairIntervals:
    """Conflict intervals of K pairs given their relative states.

    ``dp`` (K, 2) relative east/north position (m), ``dv`` (K, 2) relative velocity
    (m/s), ``dz`` (K,) altitude difference (m), ``dvz`` (K,) climb-rate difference
    (m/s).  Rows with an empty ``horizontal ∩ vertical ∩ [0, T_A]`` are left out.
    """
    dp, dv, dz, dvz = (np.asarray(a, dtype=np.float64) for a in (dp, dv, dz, dvz))
    k = dz.shape[0] if dz.ndim == 1 else -1
    if dp.shape != (k, 2) or dv.shape != (k, 2) or dvz.shape != (k,):
        raise ValueError(f"pair_intervals: expected dp (K, 2), dv (K, 2), dz (K,), dvz (K,); got "
                         f"{dp.shape}, {dv.shape}, {dz.shape}, {dvz.shape}")
    return _intervals(dp[:, 0], dp[:, 1], dv[:, 0], dv[:, 1], dz, dvz, params)


def _intervals(dx: FloatArray, dy: FloatArray, vx: FloatArray, vy: FloatArray, dz: FloatArray,
               dvz: FloatArray, params: DetectionParams) -> PairIntervals:
    """The per-pair math of :func:`pair_intervals` (and of both detectors), on columns."""
    t_a = params.lookahead_s
    h_lo, h_hi = _horizontal(dx, dy, vx, vy, params.horizontal_separation_m)
    v_lo, v_hi = _vertical(dz, dvz, params.vertical_separation_m)
    t_in = np.maximum(np.maximum(h_lo, v_lo), 0.0)
    t_out = np.minimum(np.minimum(h_hi, v_hi), t_a)
    hit = np.flatnonzero(t_in < t_out)  # strict: an interval that only touches is no conflict
    dx, dy, vx, vy = dx[hit], dy[hit], vx[hit], vy[hit]
    a = vx * vx + vy * vy
    moving = a > _EPS_SPEED2_M2PS2
    # Not clipped to T_A: a distance at the horizon would read as a (wrong) miss distance.
    t_cpa = np.maximum(np.where(moving, -(dx * vx + dy * vy) / np.where(moving, a, 1.0), 0.0), 0.0)
    d_cpa = np.hypot(dx + vx * t_cpa, dy + vy * t_cpa)
    return PairIntervals(hit=hit, t_in_s=t_in[hit], t_out_s=t_out[hit], t_cpa_s=t_cpa, d_cpa_m=d_cpa)


@dataclass(frozen=True)
class _Tracks:
    """The validated snapshot as contiguous float64 columns."""

    x: FloatArray
    y: FloatArray
    vx: FloatArray
    vy: FloatArray
    z: FloatArray
    vz: FloatArray

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    def take(self, idx: IntArray) -> _Tracks:
        return _Tracks(*(np.ascontiguousarray(col[idx]) for col in vars(self).values()))

    def speed_mps(self) -> FloatArray:
        return np.hypot(self.vx, self.vy)


def _tracks(pos_m: ArrayLike, vel_mps: ArrayLike, alt_m: ArrayLike, vs_mps: ArrayLike) -> _Tracks:
    arrays = {name: np.asarray(value, dtype=np.float64) for name, value in
              (("pos_m", pos_m), ("vel_mps", vel_mps), ("alt_m", alt_m), ("vs_mps", vs_mps))}
    n = arrays["alt_m"].shape[0] if arrays["alt_m"].ndim == 1 else -1
    want = {"pos_m": (n, 2), "vel_mps": (n, 2), "alt_m": (n,), "vs_mps": (n,)}
    for name, shape in want.items():
        if arrays[name].shape != shape or n < 0:
            got = {k: v.shape for k, v in arrays.items()}
            raise ValueError(f"detect: expected pos_m (N, 2), vel_mps (N, 2), alt_m (N,), vs_mps (N,); got {got}")
        if not np.isfinite(arrays[name]).all():
            raise ValueError(f"detect: {name} contains non-finite values")
    pos, vel = arrays["pos_m"], arrays["vel_mps"]
    return _Tracks(*(np.ascontiguousarray(c) for c in
                     (pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1], arrays["alt_m"], arrays["vs_mps"])))


def _expand(owner: IntArray, lo: IntArray, cnt: IntArray) -> Iterator[tuple[IntArray, IntArray]]:
    """Yield pairs ``(owner[k], lo[k] + m)`` for ``m < cnt[k]``, about _CHUNK_PAIRS at a time."""
    keep = cnt > 0
    owner, lo, cnt = owner[keep], lo[keep], cnt[keep]
    ends = np.cumsum(cnt)
    start = 0
    while start < ends.shape[0]:
        done = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, done + _CHUNK_PAIRS, side="right")), start + 1)
        c = cnt[start:stop]
        first = np.cumsum(c) - c
        yield (np.repeat(owner[start:stop], c),
               np.repeat(lo[start:stop] - first, c) + np.arange(int(ends[stop - 1] - done)))
        start = stop


def _assemble(parts: list[tuple[IntArray, IntArray, PairIntervals]], n: int, candidates: int) -> Conflicts:
    """Concatenate per-chunk hits, sorted by (i, j)."""
    def cat(arrays: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(arrays).astype(dtype, copy=False) if arrays else np.empty(0, dtype)

    i = cat([p[0][p[2].hit] for p in parts], np.int64)
    j = cat([p[1][p[2].hit] for p in parts], np.int64)
    order = np.argsort(i * max(n, 1) + j, kind="stable")

    def col(name: str) -> np.ndarray:
        return _frozen(cat([getattr(p[2], name) for p in parts], np.float64)[order])

    return Conflicts(i=_frozen(i[order]), j=_frozen(j[order]), t_in_s=col("t_in_s"), t_out_s=col("t_out_s"),
                     t_cpa_s=col("t_cpa_s"), d_cpa_m=col("d_cpa_m"), candidates=candidates)


def _evaluate(i: IntArray, j: IntArray, tr: _Tracks, params: DetectionParams
              ) -> tuple[IntArray, IntArray, PairIntervals]:
    """Run the interval math on pairs (i, j), i < j, from the original arrays."""
    return i, j, _intervals(tr.x[j] - tr.x[i], tr.y[j] - tr.y[i], tr.vx[j] - tr.vx[i], tr.vy[j] - tr.vy[i],
                            tr.z[j] - tr.z[i], tr.vz[j] - tr.vz[i], params)


def detect_all_pairs(pos_m: ArrayLike, vel_mps: ArrayLike, alt_m: ArrayLike, vs_mps: ArrayLike,
                     params: DetectionParams) -> Conflicts:
    """Brute-force reference: :func:`pair_intervals` on all N(N-1)/2 pairs, no screen."""
    tr = _tracks(pos_m, vel_mps, alt_m, vs_mps)
    rows = np.arange(tr.n, dtype=np.int64)
    parts = [_evaluate(i, j, tr, params) for i, j in _expand(rows, rows + 1, tr.n - 1 - rows)]
    return _assemble(parts, tr.n, tr.n * (tr.n - 1) // 2)


class _Screen:
    """The per-pair speed bound of the module docstring, on one set of columns."""

    def __init__(self, tr: _Tracks, params: DetectionParams) -> None:
        grow = 1.0 + _SLACK_REL
        self.tr = tr
        self.speed = tr.speed_mps() * (params.lookahead_s * grow)
        self.vspeed = np.abs(tr.vz) * (params.lookahead_s * grow)
        self.d_hor = params.horizontal_separation_m * grow + _SLACK_M
        self.d_ver = params.vertical_separation_m * grow + _SLACK_M
        r_max = self.d_hor + 2.0 * float(self.speed.max(initial=0.0))
        self.r_max2 = r_max * r_max

    def passes(self, a: IntArray, b: IntArray) -> tuple[IntArray, IntArray]:
        """The pairs (a, b) that pass: first against the largest radius of any pair
        (R_TA for slow tracks), then against their own horizontal and vertical bounds."""
        tr = self.tr
        dx = tr.x[b]
        dx -= tr.x[a]
        dy = tr.y[b]
        dy -= tr.y[a]
        dx *= dx
        dy *= dy
        dx += dy
        near = np.flatnonzero(dx < self.r_max2)
        a, b, d2 = a[near], b[near], dx[near]
        r = self.speed[a] + self.speed[b]
        r += self.d_hor
        ok = d2 < r * r
        ok &= np.abs(tr.z[b] - tr.z[a]) < self.vspeed[a] + self.vspeed[b] + self.d_ver
        return a[ok], b[ok]


def _cell_index(coord: FloatArray, size: float, pad: int) -> IntArray:
    """Integer cell index of each value, >= pad; gaps wider than the number of
    values are compacted (by rank), which keeps neighbours neighbours."""
    cell = np.floor(coord / size)
    lo, hi = (float(cell.min()), float(cell.max())) if cell.size else (0.0, 0.0)
    if hi - lo <= cell.size:
        return (cell - lo).astype(np.int64) + pad
    return np.unique(cell, return_inverse=True)[1].reshape(-1).astype(np.int64) + pad


def _grid_pairs(tr: _Tracks, params: DetectionParams) -> tuple[Iterator[tuple[IntArray, IntArray]], IntArray]:
    """Candidate pairs of the grid hash, in sorted positions, and the sorting permutation.

    Cells are keyed (layer, column, row) with the row fastest, so the rows -k..+k of
    one neighbouring column are one contiguous range of the sorted tracks: the half
    neighbourhood of a track is its own column from the next track on, the k
    columns to its right in its layer, and the 2k+1 columns of the layer above.
    """
    k = _SUBDIV
    grow = 1.0 + 2.0 * _SLACK_REL
    cell_xy = (params.screen_radius_m * grow + 2.0 * _SLACK_M) / k
    cell_z = params.layer_height_m * grow + 2.0 * _SLACK_M
    iz, ix, iy = (_cell_index(c, size, pad) for c, size, pad in
                  ((tr.z, cell_z, 1), (tr.x, cell_xy, k), (tr.y, cell_xy, k)))
    nx, ny = int(ix.max(initial=0)) + k + 1, int(iy.max(initial=0)) + k + 1
    if (int(iz.max(initial=0)) + 2) * nx * ny >= _MAX_KEY:
        raise ValueError(f"detect: too many tracks for the grid hash ({tr.n})")
    key = (iz * nx + ix) * ny + iy
    order = np.argsort(key, kind="stable")
    sk = key[order]
    new_cell = np.r_[sk.size > 0, sk[1:] != sk[:-1]][: sk.size]
    ukey = sk[new_cell]
    cell_of = np.cumsum(new_cell) - 1
    columns = [(0, ox) for ox in range(k + 1)] + [(1, ox) for ox in range(-k, k + 1)]
    base = np.array([(oz * nx + ox) * ny for oz, ox in columns], dtype=np.int64)
    lo = np.searchsorted(sk, ukey[:, None] + (base - k)[None, :], side="left")[cell_of]
    hi = np.searchsorted(sk, ukey[:, None] + (base + k)[None, :], side="right")[cell_of]
    pos = np.arange(sk.size, dtype=np.int64)
    lo[:, 0] = pos + 1  # own column: only the tracks after this one
    owner = np.repeat(pos, base.size)
    return _expand(owner, lo.reshape(-1), (hi - lo).reshape(-1)), order


def detect(pos_m: ArrayLike, vel_mps: ArrayLike, alt_m: ArrayLike, vs_mps: ArrayLike,
           params: DetectionParams) -> Conflicts:
    """Conflicting pairs of one snapshot, through the screen of the module docstring.

    ``pos_m`` (N, 2) east/north m, local frame; ``vel_mps`` (N, 2) east/north m/s;
    ``alt_m`` (N,) altitude; ``vs_mps`` (N,) climb rate, up positive.  Returns the
    same pairs and intervals as :func:`detect_all_pairs`.  Raises ValueError on
    mismatched shapes or non-finite values.
    """
    tr = _tracks(pos_m, vel_mps, alt_m, vs_mps)
    fast = (tr.speed_mps() > params.max_horizontal_speed_mps) | (np.abs(tr.vz) > params.max_vertical_speed_mps)
    slow_idx = np.flatnonzero(~fast)
    parts: list[tuple[IntArray, IntArray, PairIntervals]] = []
    candidates = 0

    def keep(i: IntArray, j: IntArray) -> None:
        nonlocal candidates
        candidates += int(i.size)
        if i.size:
            parts.append(_evaluate(np.minimum(i, j), np.maximum(i, j), tr, params))

    slow = tr.take(slow_idx)
    chunks, order = _grid_pairs(slow, params)
    sorted_slow = slow.take(order)
    screen = _Screen(sorted_slow, params)
    orig = slow_idx[order]
    for a, b in chunks:
        a, b = screen.passes(a, b)
        keep(orig[a], orig[b])

    fast_idx = np.flatnonzero(fast)
    if fast_idx.size:  # each fast track against every track within its reach in x
        full = _Screen(tr, params)
        by_x = np.argsort(tr.x, kind="stable")
        x_sorted = tr.x[by_x]
        reach = full.d_hor + full.speed[fast_idx] + float(full.speed.max()) + _SLACK_M
        lo = np.searchsorted(x_sorted, tr.x[fast_idx] - reach, side="left")
        hi = np.searchsorted(x_sorted, tr.x[fast_idx] + reach, side="right")
        for f, at in _expand(fast_idx, lo, hi - lo):
            j = by_x[at]
            ok = ~fast[j] | (j > f)  # fast-fast pairs once, fast-slow pairs from the fast side
            keep(*full.passes(f[ok], j[ok]))
    return _assemble(parts, tr.n, candidates)
