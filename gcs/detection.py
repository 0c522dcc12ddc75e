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

The screen (issue 11): each track's path over the look-ahead lies in an axis-aligned box, and
two tracks can only conflict if their boxes, grown by half the zone, overlap.  The boxes are
binned on a grid and the overlapping pairs get the interval math of :func:`pair_intervals`
in compiled code (:mod:`gcs.detect_kernel`).  The screen assumes no speed bound, so Eq. 1's
``R_TA`` (:attr:`DetectionParams.screen_radius_m`) is no longer what limits it; the bounds
still size the sector split's margins.  Rounding slack keeps the screen from dropping a pair
that :func:`pair_intervals` would report: :func:`detect` returns exactly the pairs and
intervals of :func:`detect_all_pairs` for any finite input.  See docs/detection.md.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from gcs.config import DetectionConfig
from gcs.detect_kernel import detect_pairs

_EPS_SPEED2_M2PS2 = 1e-18  # |dv|² below this is zero relative horizontal velocity
_EPS_VSPEED_MPS = 1e-9  # |dvz| below this is zero relative vertical velocity
_SLACK_REL = 1e-9  # screen bounds grow by this fraction ...
_SLACK_M = 1e-3  # ... plus this, so that rounding never drops a real conflict
_CHUNK_PAIRS = 1 << 16  # pairs handled at once: bounds memory on clustered input
_CELLS_PER_TRACK = 4  # the grid has at most this many cells per track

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


def _grid(tr: _Tracks, params: DetectionParams) -> tuple[FloatArray, FloatArray, IntArray]:
    """The grid of the compiled search: origin, cell size and cells per axis (east, north, altitude).

    Cells are about a typical swept box (the median extent); the grid spans the boxes' corners
    from the 1st to the 99th percentile, so that a few far or very fast tracks do not coarsen it
    for all (a box beyond it is clamped to its border cells, which keeps every overlap); and it
    has at most ``_CELLS_PER_TRACK`` cells per track.
    """
    t_a = params.lookahead_s
    d = (params.horizontal_separation_m, params.horizontal_separation_m, params.vertical_separation_m)
    lo, hi, ext = [], [], []
    for p, v, dd in zip((tr.x, tr.y, tr.z), (tr.vx, tr.vy, tr.vz), d, strict=True):
        q = p + v * t_a
        lo.append(np.quantile(np.minimum(p, q), 0.01) - dd)
        hi.append(np.quantile(np.maximum(p, q), 0.99) + dd)
        ext.append(float(np.median(np.abs(v))) * t_a + dd)
    size = np.array([max(ext[0], ext[1]), max(ext[0], ext[1]), ext[2]])
    span = np.array(hi) - np.array(lo)
    limit = max(_CELLS_PER_TRACK * tr.n, 4096)
    dims = np.ones(3)
    for _ in range(64):  # coarsen until the grid is small enough
        dims = np.floor(span / size) + 1.0
        if float(np.prod(dims)) <= limit:
            break
        size *= max(float(np.prod(dims) / limit) ** (1.0 / 3.0), 1.1)
    return np.array(lo, dtype=np.float64), size, dims.astype(np.int64)


def detect(pos_m: ArrayLike, vel_mps: ArrayLike, alt_m: ArrayLike, vs_mps: ArrayLike,
           params: DetectionParams) -> Conflicts:
    """Conflicting pairs of one snapshot, through the screen of the module docstring.

    ``pos_m`` (N, 2) east/north m, local frame; ``vel_mps`` (N, 2) east/north m/s;
    ``alt_m`` (N,) altitude; ``vs_mps`` (N,) climb rate, up positive.  Returns the
    same pairs and intervals as :func:`detect_all_pairs`.  Raises ValueError on
    mismatched shapes or non-finite values.
    """
    tr = _tracks(pos_m, vel_mps, alt_m, vs_mps)
    if tr.n < 2:
        return _assemble([], tr.n, 0)
    origin, size, dims = _grid(tr, params)
    ij, cols, candidates = detect_pairs(tr.x, tr.y, tr.vx, tr.vy, tr.z, tr.vz, params.lookahead_s,
                                        params.horizontal_separation_m, params.vertical_separation_m,
                                        _EPS_SPEED2_M2PS2, _EPS_VSPEED_MPS, _SLACK_REL, _SLACK_M, origin, size, dims)
    return Conflicts(i=_frozen(ij[0]), j=_frozen(ij[1]), t_in_s=_frozen(cols[0]), t_out_s=_frozen(cols[1]),
                     t_cpa_s=_frozen(cols[2]), d_cpa_m=_frozen(cols[3]), candidates=int(candidates))
