"""Sectors: one large airspace split over several daemons, each conflict reported once.

A daemon with ``[zenoh] sector_deg`` owns the tracks inside its sector (a lat/lon box or
polygon, turned once into a polygon in the station frame: straight edges between the
vertices there).  It detects among the tracks it *takes*: those it owns, those within a
border margin of the sector, and those of the conflicts it reports (sticky, until they
clear).  Each conflict is reported by exactly one daemon of a split: the owner of the
pair's lower track id (``a``, the pair being sorted) in the cycle the conflict starts.

Why the union of the daemons' conflicts equals one daemon's over the whole airspace
(``docs/zenoh.md``, "Sectors"):

* Detection is pairwise and every daemon of a split sees the same tracks in the same
  station frame, so a pair that a daemon takes gets exactly the prediction one whole
  daemon computes, and the same lifecycle history if the daemon took both tracks all
  along.
* A pair can only conflict within the look-ahead if ``|dp| < D_hor + T_A (s_a + s_b)``
  (the bound behind Eq. 1).  The automatic margin of a track of speed ``s`` is
  ``D_hor + (T_A + 2 cycle_s) (s + s_ref)``, 5 % more and 50 m, with ``s_ref`` the
  fastest track of the snapshot (at least ``v_mh``): for tracks no faster than
  ``v_mh`` that is R_TA of Eq. 1 plus two cycles of travel.  So when ``a`` lies in the
  sector, ``b`` is taken, and so were both one cycle earlier.
* A daemon claims a pair it did not detect (among the tracks it took) in the previous
  cycle only if ``a`` lies in its sector and both tracks were taken in the previous cycle
  (or were not tracks yet).  Then the pair really starts now: had it conflicted a cycle
  earlier, this daemon would have detected it then.  Only the pairs it owns or claims go
  on to the lifecycle (the choice is numpy work on pair numbers, so the pairs of the
  margin cost no Python objects).  The owner of ``a`` at the true start always passes this check, a
  daemon seeing a pair late never does, and sectors that tile the airspace give every
  point exactly one owner (a point on a shared edge belongs to one side: each edge's
  crossing test is computed in one canonical vertex order).

The partition is exact only when the daemons' sectors tile the airspace and they share
the station origin (``[station] lat_deg/lon_deg``); a track outside every sector is
nobody's.  Pure: no I/O, no clock.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs.detection import DetectionParams
from gcs.events import ConflictCleared
from gcs.geodesy import FloatArray, LocalFrame
from gcs.lifecycle import PairKey
from gcs.tracks import TrackSnapshot

MARGIN_GROWTH = 1.05  # the automatic margin: 5 % more ...
MARGIN_SLACK_M = 50.0  # ... and this, for position jumps between two cycles' extrapolations
MARGIN_CYCLES = 2.0  # cycles of travel added to the look-ahead


def sector_vertices_deg(sector_deg: Sequence[float]) -> list[tuple[float, float]]:
    """(lat, lon) vertices of a ``[zenoh] sector_deg``: a box's four corners, or the polygon's."""
    v = list(sector_deg)
    if len(v) == 4:
        lat0, lon0, lat1, lon1 = v
        return [(lat0, lon0), (lat0, lon1), (lat1, lon1), (lat1, lon0)]
    return [(v[k], v[k + 1]) for k in range(0, len(v), 2)]


@dataclass(frozen=True, eq=False)
class Sector:
    """A polygon in the station frame (east, north metres), closed implicitly."""

    vertices_m: FloatArray  # (K, 2), K >= 3

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_m, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.isfinite(v).all():
            raise ValueError(f"a sector needs 3 or more finite (east, north) vertices, got shape {v.shape}")
        v.setflags(write=False)
        object.__setattr__(self, "vertices_m", v)
        a = v
        b = np.roll(v, -1, axis=0)
        # Each edge in one canonical order (lower north first, then lower east), so that two sectors sharing
        # an edge compute exactly the same crossing abscissa for it.
        swap = (b[:, 1] < a[:, 1]) | ((b[:, 1] == a[:, 1]) & (b[:, 0] < a[:, 0]))
        lo = np.where(swap[:, None], b, a)
        hi = np.where(swap[:, None], a, b)
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_hi", hi)

    @classmethod
    def from_config(cls, sector_deg: Sequence[float], frame: LocalFrame) -> Sector:
        """The ``[zenoh] sector_deg`` box or polygon in ``frame``."""
        lat, lon = np.array(sector_vertices_deg(sector_deg), dtype=np.float64).T
        e, n, _ = frame.to_enu(lat, lon, np.full(lat.shape, frame.alt_m))
        return cls(np.column_stack([e, n]))

    def contains(self, xy_m: FloatArray) -> NDArray[np.bool_]:
        """Which points (N, 2) lie inside (crossing number; a point on an edge belongs to one side)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        x, y = xy[:, :1], xy[:, 1:]
        lo: FloatArray = self._lo  # type: ignore[attr-defined]
        hi: FloatArray = self._hi  # type: ignore[attr-defined]
        spans = (lo[:, 1] <= y) & (y < hi[:, 1])  # half-open in north: a vertex is counted once
        dy = hi[:, 1] - lo[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = lo[:, 0] + (y - lo[:, 1]) * ((hi[:, 0] - lo[:, 0]) / np.where(dy == 0.0, 1.0, dy))
        crossings = (spans & (x < x_cross)).sum(axis=1)
        return np.asarray(crossings % 2 == 1)

    def distance_m(self, xy_m: FloatArray) -> FloatArray:
        """Distance of each point (N, 2) to the sector: 0 inside, else to the nearest edge."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        a = self.vertices_m
        d = np.roll(a, -1, axis=0) - a  # (K, 2)
        rel = xy[:, None, :] - a[None, :, :]  # (N, K, 2)
        len2 = np.maximum((d * d).sum(axis=1), 1e-300)
        t = np.clip((rel * d[None]).sum(axis=2) / len2, 0.0, 1.0)
        near = rel - t[:, :, None] * d[None]
        out = np.sqrt((near * near).sum(axis=2).min(axis=1, initial=np.inf)) if len(a) else np.full(len(xy), np.inf)
        return np.where(self.contains(xy), 0.0, out)


RENUMBER_SLACK = 4096  # track numbers kept beyond twice the snapshot's tracks before renumbering


def _pair_keys(ni: NDArray[np.int64], nj: NDArray[np.int64]) -> NDArray[np.int64]:
    """One number per unordered pair of track numbers (each < 2**31)."""
    return np.asarray((np.minimum(ni, nj) << 32) | np.maximum(ni, nj), dtype=np.int64)


class SectorSplit:
    """One daemon's share of a split airspace: which tracks it takes, which conflicts it reports.

    Per cycle: :meth:`take` gives the snapshot rows to detect among; :meth:`reported` then picks,
    in numpy, the detected pairs this daemon reports (those it owns, and the new ones it claims),
    so that only they become Python objects and reach the lifecycle; :meth:`cleared` forgets the
    pairs the lifecycle cleared.  ``margin_m`` None: the automatic margin of the module docstring.
    """

    def __init__(self, sector: Sector, params: DetectionParams, cycle_s: float, margin_m: float | None = None) -> None:
        self.sector = sector
        self.params = params
        self.cycle_s = cycle_s
        self.margin_m = margin_m
        self.owned: dict[PairKey, int] = {}  # the pairs this daemon reports, until they clear -> their number
        self._owned_keys = np.zeros(0, dtype=np.int64)  # the same, sorted
        self._num: dict[str, int] = {}  # a number per track id ever taken (pair numbers are made of two)
        self._prev_keys = np.zeros(0, dtype=np.int64)  # the pairs detected among the tracks taken last cycle
        self._inside = np.zeros(0, dtype=bool)  # per snapshot row: in the sector
        self._was_taken = np.zeros(0, dtype=bool)  # per snapshot row: taken last cycle, or no track then
        self._taken: set[str] = set()
        self._ids: set[str] = set()

    def margins_m(self, snap: TrackSnapshot) -> FloatArray:
        """Each track's margin beyond the border (see the module docstring)."""
        if self.margin_m is not None:
            return np.full(len(snap), self.margin_m)
        p = self.params
        speed = np.hypot(snap.vel_mps[:, 0], snap.vel_mps[:, 1]) if len(snap) else np.zeros(0)
        s_ref = max(p.max_horizontal_speed_mps, float(speed.max(initial=0.0)))
        reach = p.horizontal_separation_m + (p.lookahead_s + MARGIN_CYCLES * self.cycle_s) * (speed + s_ref)
        return np.asarray(reach * MARGIN_GROWTH + MARGIN_SLACK_M)

    def take(self, snap: TrackSnapshot) -> NDArray[np.intp]:
        """Rows of ``snap`` to detect among (ascending): inside, within the margin, or in a reported pair."""
        ids = snap.ids
        prev_taken, prev_ids = self._taken, self._ids
        self._was_taken = np.fromiter((t in prev_taken or t not in prev_ids for t in ids), dtype=bool, count=len(ids))
        self._inside = self.sector.contains(snap.pos_m)
        near = self._inside | (self.sector.distance_m(snap.pos_m) < self.margins_m(snap))
        if self.owned:
            sticky = {t for pair in self.owned for t in pair}
            near |= np.fromiter((t in sticky for t in ids), dtype=bool, count=len(ids))
        rows = np.flatnonzero(near)
        self._taken = {ids[k] for k in rows}
        self._ids = set(ids)
        return rows

    def reported(self, snap: TrackSnapshot, i: NDArray[np.intp], j: NDArray[np.intp]) -> NDArray[np.bool_]:
        """Which of the pairs detected this cycle (rows ``i``, ``j`` of ``snap``) this daemon reports.

        Those it owns, and those it claims now: not detected among its tracks last cycle, the lower
        id ``a`` in its sector, both tracks taken last cycle (or no tracks then).
        """
        ids = snap.ids
        if len(self._num) > 2 * len(ids) + RENUMBER_SLACK:
            self._renumber(ids)
        num = self._num
        nums = np.fromiter((num.setdefault(t, len(num)) for t in ids), dtype=np.int64, count=len(ids))
        ni, nj = nums[i], nums[j]
        keys = _pair_keys(ni, nj)
        owned = np.isin(keys, self._owned_keys)
        seen = np.isin(keys, self._prev_keys)
        names = np.array(ids) if ids else np.zeros(0, dtype=str)
        lower = np.where(names[i] < names[j], i, j)  # the row of a: str order, as the pairs are keyed
        claim = ~seen & ~owned & self._inside[lower] & self._was_taken[i] & self._was_taken[j]
        self._prev_keys = np.unique(keys)
        for k in np.flatnonzero(claim).tolist():
            a, b = ids[int(i[k])], ids[int(j[k])]
            self.owned[(a, b) if a < b else (b, a)] = int(keys[k])
        if claim.any():
            self._owned_keys = np.union1d(self._owned_keys, keys[claim])
        return np.asarray(owned | claim)

    def _renumber(self, ids: Sequence[str]) -> None:
        """Number again only the tracks still here or in an owned pair (tracks come and go for ever)."""
        keep = set(ids) | {t for pair in self.owned for t in pair}
        old = self._num
        table = np.full(len(old), -1, dtype=np.int64)
        self._num = {}
        for t, n in old.items():
            if t in keep:
                table[n] = self._num[t] = len(self._num)

        def remap(keys: NDArray[np.int64]) -> NDArray[np.int64]:
            hi, lo = table[keys >> 32], table[keys & 0xFFFFFFFF]
            ok = (hi >= 0) & (lo >= 0)
            return np.unique(_pair_keys(hi[ok], lo[ok]))

        self._prev_keys = remap(self._prev_keys)
        self._owned_keys = remap(self._owned_keys)
        self.owned = {pair: int(_pair_keys(np.array([self._num[pair[0]]]), np.array([self._num[pair[1]]]))[0])
                      for pair in self.owned}

    def cleared(self, events: Iterable[object]) -> None:
        """Forget the pairs among ``events`` that were cleared (they are no longer this daemon's)."""
        gone = [self.owned.pop((ev.a, ev.b)) for ev in events
                if isinstance(ev, ConflictCleared) and (ev.a, ev.b) in self.owned]
        if gone:
            self._owned_keys = np.setdiff1d(self._owned_keys, np.array(gone, dtype=np.int64), assume_unique=True)


__all__ = ["Sector", "SectorSplit", "sector_vertices_deg"]
