"""The conflict lifecycle: new, updated, confirmed, cleared.

A pair detected in a cycle is *new* the first time; it is *confirmed* once detected in
``confirm_cycles`` consecutive cycles (the moment resolution starts); it is re-reported when
its prediction changes materially (entry time or CPA distance); and it is *cleared* at the
first cycle it is no longer detected, or when one of its tracks is dropped.  Pure and
deterministic: it sees only what each cycle hands it.

At airspace scale (issue 11) a cycle holds hundreds of thousands of conflicts, nearly all of
them unchanged since the last, so the state lives in columns (:class:`ConflictTable`, one
row per pair, sorted by an integer pair key) and a cycle is a vectorised join of the pairs
detected against the previous table on those keys.  Only the changes become Python objects:
the events (new, confirmed, materially updated, cleared) and the newly confirmed pairs.
The cost grows with the changes in Python and with the conflicts only in numpy.

Pair keys: each track id gets a serial number the first time the lifecycle sees it (never
reused); a pair's key is ``lo << 32 | hi`` of its two serials.  Events and materialised
conflicts name the pair ``(a, b)`` with ``a < b`` as strings, and come in that order (clears
first, then the rest), as before.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import overload

import numpy as np

from gcs import detect_kernel
from gcs.detection import _frozen
from gcs.events import ConflictCleared, ConflictEvent, collector_paused

PairKey = tuple[str, str]
IntArray = np.ndarray
FloatArray = np.ndarray
BoolArray = np.ndarray

_SHIFT = np.int64(32)
_LOW = np.int64((1 << 32) - 1)


@dataclass(frozen=True, slots=True)
class Prediction:
    """One pair's predicted conflict at one cycle (times relative to the cycle)."""

    t_in_s: float
    t_out_s: float
    t_cpa_s: float
    d_cpa_m: float


@dataclass(slots=True)
class ActiveConflict:
    """A pair currently in predicted conflict: one row of a :class:`ConflictTable`, as an object."""

    a: str
    b: str
    first_seen_s: float
    cycles: int  # consecutive cycles detected
    confirmed: bool
    last: Prediction  # latest prediction
    last_time_s: float  # cycle of the latest prediction
    reported_entry_s: float  # absolute entry time last reported
    reported_d_cpa_m: float

    @property
    def key(self) -> PairKey:
        return (self.a, self.b)


@dataclass(frozen=True, eq=False)
class ConflictTable(Sequence[ActiveConflict]):
    """The active conflicts after one cycle, as read-only columns sorted by pair key.

    ``lo``/``hi`` are the pair's two track names (object arrays, in serial order, not
    string order); the rest are per pair.  As a sequence it gives :class:`ActiveConflict`
    objects sorted by ``(a, b)``, built on first use (a consumer that only counts, or looks
    at the most urgent few, never pays for them all).
    """

    time_s: float
    key: IntArray
    lo: np.ndarray
    hi: np.ndarray
    first_seen_s: FloatArray
    cycles: IntArray
    confirmed: BoolArray
    t_in_s: FloatArray
    t_out_s: FloatArray
    t_cpa_s: FloatArray
    d_cpa_m: FloatArray
    reported_entry_s: FloatArray
    reported_d_cpa_m: FloatArray

    @classmethod
    def empty(cls, time_s: float = float("nan")) -> ConflictTable:
        f, i = np.empty(0), np.empty(0, dtype=np.int64)
        o = np.empty(0, dtype=object)
        return cls(time_s, i, o, o, f, i, np.empty(0, dtype=bool), f, f, f, f, f, f)

    def __len__(self) -> int:
        return int(self.key.shape[0])

    @property
    def confirmed_count(self) -> int:
        return int(np.count_nonzero(self.confirmed))

    def take(self, rows: IntArray) -> ConflictTable:
        """The table of ``rows`` (ascending), its columns copied and read-only."""
        return ConflictTable(self.time_s, *(_frozen(getattr(self, f)[rows]) for f in _COLUMNS))

    def around(self, serials: Iterable[int]) -> ConflictTable:
        """The table of :meth:`around_rows`."""
        return self.take(self.around_rows(serials))

    def around_rows(self, serials: Iterable[int]) -> IntArray:
        """The rows of the pairs of the confirmed clusters that hold any of the tracks numbered ``serials``, and
        every other pair of a track in those clusters: all that a resolver looking at those tracks
        reads (:func:`gcs.resolution.clusters` of it gives exactly their clusters).  Array work: the
        rest of the airspace costs nothing in Python."""
        seeds = np.fromiter(serials, dtype=np.int64)
        none = np.zeros(0, dtype=np.int64)
        if not len(self) or not len(seeds):
            return none
        lo, hi = self.key >> _SHIFT, self.key & _LOW
        nodes, inv = np.unique(np.concatenate((lo, hi)), return_inverse=True)
        at = np.searchsorted(nodes, seeds)
        at = at[(at < len(nodes)) & (nodes[np.minimum(at, len(nodes) - 1)] == seeds)]
        if not len(at):
            return none
        a, b = inv[: len(lo)], inv[len(lo):]
        roots = detect_kernel.component_roots(len(nodes), a[self.confirmed], b[self.confirmed])
        inside = np.isin(roots, roots[at])
        inside[at] = True  # a seed with no confirmed pair still brings its own pairs
        return np.flatnonzero(inside[a] | inside[b])

    def row(self, k: int) -> ActiveConflict:
        a, b = str(self.lo[k]), str(self.hi[k])
        if b < a:
            a, b = b, a
        return ActiveConflict(a, b, float(self.first_seen_s[k]), int(self.cycles[k]), bool(self.confirmed[k]),
                              Prediction(float(self.t_in_s[k]), float(self.t_out_s[k]), float(self.t_cpa_s[k]),
                                         float(self.d_cpa_m[k])),
                              self.time_s, float(self.reported_entry_s[k]), float(self.reported_d_cpa_m[k]))

    @cached_property
    def _objects(self) -> tuple[ActiveConflict, ...]:
        return tuple(sorted((self.row(k) for k in range(len(self))), key=lambda c: (c.a, c.b)))

    @overload
    def __getitem__(self, index: int) -> ActiveConflict: ...

    @overload
    def __getitem__(self, index: slice) -> Sequence[ActiveConflict]: ...

    def __getitem__(self, index: int | slice) -> ActiveConflict | Sequence[ActiveConflict]:
        return self._objects[index]

    def __iter__(self) -> Iterator[ActiveConflict]:
        return iter(self._objects)

    def as_tuple(self) -> tuple[ActiveConflict, ...]:
        return self._objects

    def most_urgent(self, count: int) -> list[ActiveConflict]:
        """The ``count`` pairs that enter their conflict soonest (then nearest CPA, then by name)."""
        if not len(self):
            return []
        k = min(count, len(self))
        order = np.lexsort((self.d_cpa_m, self.t_in_s))
        if k < len(self):  # the k soonest, plus every pair tied with the last of them
            cut = self.t_in_s[order[k - 1]]
            order = order[self.t_in_s[order] <= cut]
        rows = [self.row(int(r)) for r in order]
        rows.sort(key=lambda c: (c.last.t_in_s, c.last.d_cpa_m, c.a, c.b))
        return rows[:k]


_COLUMNS = tuple(f for f in ConflictTable.__dataclass_fields__ if f != "time_s")

# Building the cycle's events (thousands at airspace scale): the slots of the frozen event set through
# their descriptors, without the generated __init__'s object.__setattr__ per field, which costs three
# times as much.  The same objects (tests/test_lifecycle.py checks them equal to the constructors').
_NEW = object.__new__
_SET_EVENT = tuple(ConflictEvent.__dict__[name].__set__ for name in ConflictEvent.__slots__)
_SET_CLEARED = tuple(ConflictCleared.__dict__[name].__set__ for name in ConflictCleared.__slots__)


@dataclass(frozen=True, eq=False)
class LifecycleUpdate:
    """What one cycle changed: its events, and the pairs confirmed in it (``newly_rows`` of ``table``,
    ascending; as objects, sorted by ``(a, b)``, on first use of :attr:`newly_confirmed`)."""

    events: tuple[ConflictEvent | ConflictCleared, ...]
    table: ConflictTable
    newly_rows: IntArray

    @cached_property
    def newly_confirmed(self) -> tuple[ActiveConflict, ...]:
        return self.confirmed_in(self.newly_rows)

    def confirmed_in(self, rows: IntArray) -> tuple[ActiveConflict, ...]:
        """Those of the pairs confirmed in this cycle that are among ``rows`` of the table, as objects."""
        rows = self.newly_rows if rows is self.newly_rows else np.intersect1d(self.newly_rows, rows)
        return tuple(sorted((self.table.row(int(r)) for r in rows), key=_pair_of))


class ConflictLifecycle:
    def __init__(self, confirm_cycles: int, update_time_change_s: float, update_distance_change_m: float) -> None:
        if confirm_cycles < 1:
            raise ValueError("confirm_cycles must be >= 1")
        self._confirm = confirm_cycles
        self._dt = update_time_change_s
        self._dd = update_distance_change_m
        self._serial: dict[str, int] = {}
        self._next = 0  # serials are never reused: a key always means the same pair
        self._forgotten = 0  # since the serial map was last rebuilt
        self.table = ConflictTable.empty()

    @property
    def active(self) -> Mapping[PairKey, ActiveConflict]:
        """The active conflicts by ``(a, b)`` (built on demand: for tests and small consumers)."""
        return {c.key: c for c in self.table}

    def __len__(self) -> int:
        return len(self.table)

    def serials(self, ids: Sequence[str]) -> IntArray:
        """Each id's serial number, new ones numbered in order."""
        known = self._serial
        out = np.empty(len(ids), dtype=np.int64)
        for k, t in enumerate(ids):
            s = known.get(t)
            if s is None:
                s = known[t] = self._next
                self._next += 1
            out[k] = s
        return out

    def known_serials(self, ids: Iterable[str]) -> list[int]:
        """The serials of those of ``ids`` the lifecycle has numbered (others have no pair yet)."""
        return [s for t in ids if (s := self._serial.get(t)) is not None]

    def forget(self, ids: Iterable[str]) -> None:
        """Tracks gone for good (dropped): a track seen again later is numbered afresh."""
        for t in ids:
            if self._serial.pop(t, None) is not None:
                self._forgotten += 1
        if self._forgotten > len(self._serial):  # most went (a flood): a dict never shrinks on deletion, rebuild it
            self._serial, self._forgotten = dict(self._serial), 0

    def update(self, time_s: float, detected: Mapping[PairKey, Prediction],
               lost_tracks: Iterable[str] = ()) -> LifecycleUpdate:
        """Advance one cycle with the pairs detected in it (keys sorted ``a < b``): the mapping form."""
        keys = list(detected)
        names = np.empty((len(keys), 2), dtype=object)
        names[:] = keys if keys else np.empty((0, 2), dtype=object)
        ser = self.serials([x for k in keys for x in k]).reshape(-1, 2)
        preds = list(detected.values())
        cols = np.array([(p.t_in_s, p.t_out_s, p.t_cpa_s, p.d_cpa_m) for p in preds]).reshape(-1, 4)
        return self.update_columns(time_s, ser[:, 0], ser[:, 1], names[:, 0], names[:, 1], cols[:, 0], cols[:, 1],
                                   cols[:, 2], cols[:, 3], lost_tracks)

    def update_columns(self, time_s: float, si: IntArray, sj: IntArray, ni: np.ndarray, nj: np.ndarray,
                       t_in_s: FloatArray, t_out_s: FloatArray, t_cpa_s: FloatArray, d_cpa_m: FloatArray,
                       lost_tracks: Iterable[str] = ()) -> LifecycleUpdate:
        """Advance one cycle with the pairs detected in it, as columns: the serials ``si``, ``sj`` of
        their tracks (see :meth:`serials`), their names ``ni``, ``nj`` (object arrays) and their
        predictions; each pair at most once."""
        old = self.table
        swap = si > sj
        if swap.any():
            lo, hi = np.where(swap, sj, si), np.where(swap, si, sj)
            n_lo, n_hi = np.where(swap, nj, ni), np.where(swap, ni, nj)
        else:
            lo, hi, n_lo, n_hi = si, sj, ni, nj
        key = (lo << _SHIFT) | hi
        t_in, t_out, t_cpa, d_cpa = (np.asarray(c, dtype=np.float64) for c in (t_in_s, t_out_s, t_cpa_s, d_cpa_m))
        # Detection gives its pairs sorted by row, and serials mostly grow with the rows: often sorted already.
        if len(key) > 1 and not bool(np.all(key[1:] > key[:-1])):
            order = np.argsort(key, kind="stable")
            key, n_lo, n_hi = key[order], n_lo[order], n_hi[order]
            t_in, t_out, t_cpa, d_cpa = t_in[order], t_out[order], t_cpa[order], d_cpa[order]
        else:  # the table's own copies: the caller's arrays are not frozen under it
            key, n_lo, n_hi = key.copy(), n_lo.copy(), n_hi.copy()
            t_in, t_out, t_cpa, d_cpa = t_in.copy(), t_out.copy(), t_cpa.copy(), d_cpa.copy()
        # the join: where each detected pair was in the last table
        at = np.searchsorted(old.key, key)
        at_c = np.minimum(at, max(len(old) - 1, 0))
        seen = (at < len(old)) & (old.key[at_c] == key) if len(old) else np.zeros(len(key), dtype=bool)
        prev = at_c[seen]
        kept = np.zeros(len(old), dtype=bool)
        kept[prev] = True
        n = len(key)
        first_seen = np.full(n, time_s)
        cycles = np.ones(n, dtype=np.int64)
        confirmed = np.full(n, self._confirm <= 1)
        rep_entry = np.zeros(n)
        rep_d = np.zeros(n)
        first_seen[seen] = old.first_seen_s[prev]
        cycles[seen] = old.cycles[prev] + 1
        was = old.confirmed[prev]
        confirmed[seen] = was | (cycles[seen] >= self._confirm)
        rep_entry[seen] = old.reported_entry_s[prev]
        rep_d[seen] = old.reported_d_cpa_m[prev]
        # what is news: new pairs, pairs confirmed now, material changes (see _changed)
        newly = np.zeros(n, dtype=bool)
        newly[seen] = ~was & confirmed[seen]
        new_now = ~seen & confirmed
        entry = time_s + t_in
        inside_both = (t_in == 0.0) & (rep_entry <= time_s)
        moved = ~inside_both & (np.abs(entry - rep_entry) > self._dt)
        changed = seen & ~newly & (moved | ((t_cpa > 0.0) & (np.abs(d_cpa - rep_d) > self._dd)))
        report = ~seen | newly | changed
        rep_entry[report] = entry[report]
        rep_d[report] = d_cpa[report]
        self.table = ConflictTable(time_s, _frozen(key), _frozen(n_lo), _frozen(n_hi), _frozen(first_seen),
                                   _frozen(cycles), _frozen(confirmed), _frozen(t_in), _frozen(t_out),
                                   _frozen(t_cpa), _frozen(d_cpa), _frozen(rep_entry), _frozen(rep_d))
        table = self.table
        with collector_paused():  # every object made here is kept: none is garbage to look for
            # only the changes become objects, in (a, b) order: the clears, then the rest
            lost = set(lost_tracks)
            clears: list[ConflictCleared] = []
            gone = np.flatnonzero(~kept)
            new = _NEW
            c_time, c_a, c_b, c_reason = _SET_CLEARED
            for a, b in zip(old.lo[gone].tolist(), old.hi[gone].tolist(), strict=True):
                a, b = (a, b) if a < b else (b, a)
                ev = new(ConflictCleared)  # ConflictCleared(time_s, a, b, reason), slot by slot (see _SET_EVENT)
                c_time(ev, time_s)
                c_a(ev, a)
                c_b(ev, b)
                c_reason(ev, "track_lost" if (a in lost or b in lost) else "resolved")
                clears.append(ev)
            clears.sort(key=_pair_of)
            rows = np.flatnonzero(report)
            news: list[ConflictEvent] = []
            e_time, e_a, e_b, e_in, e_out, e_cpa, e_d, e_conf = _SET_EVENT
            for a, b, ti, to, tc, dc, conf in zip(n_lo[rows].tolist(), n_hi[rows].tolist(), t_in[rows].tolist(),
                                                  t_out[rows].tolist(), t_cpa[rows].tolist(), d_cpa[rows].tolist(),
                                                  confirmed[rows].tolist(), strict=True):
                if b < a:
                    a, b = b, a
                ce = new(ConflictEvent)  # ConflictEvent(time_s, a, b, ti, to, tc, dc, conf), slot by slot
                e_time(ce, time_s)
                e_a(ce, a)
                e_b(ce, b)
                e_in(ce, ti)
                e_out(ce, to)
                e_cpa(ce, tc)
                e_d(ce, dc)
                e_conf(ce, conf)
                news.append(ce)
            news.sort(key=_pair_of)
        return LifecycleUpdate((*clears, *news), table, np.flatnonzero(newly | new_now))


def _pair_of(x: ConflictEvent | ConflictCleared | ActiveConflict) -> PairKey:
    return (x.a, x.b)
