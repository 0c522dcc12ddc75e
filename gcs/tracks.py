r"""The track store: one track per target, snapshotted into the station frame each cycle.

Ingest is the hot path (every message of every link, >100k a second in replay), so
:meth:`TrackStore.ingest` only writes the report's fields into per-track columns: a dict
maps the track id to its row, the numeric columns are ``array.array``\ s (an item write costs
~55 ns here, about a numpy element's, against ~25 ns for a list's; but a numpy array is made of
one by a copy of its buffer, a few µs for 10,000 tracks where a list takes 0.3 ms, and replay's
bulk ingest writes into it through a numpy view), the others plain lists; ``append`` grows by
over-allocation, amortised O(1).  No pyproj per message.  Once a cycle,
:meth:`TrackStore.snapshot` turns the columns into numpy arrays, converts ALL tracks
WGS84 -> station ENU in one vectorised pyproj call (:class:`gcs.geodesy.LocalFrame`),
rotates their velocities into the station axes, and extrapolates each track linearly
from its own report time to the cycle time.

Rules (see ``docs/tracks.md``):

* A report not newer than its track's last one (older, same time, or NaN time) is
  ignored: ``stale_report`` (silent count).
* A report that would start a track but is older than the last cycle by more than
  ``timeout_s`` (so that the next snapshot would drop it before it is ever seen) is
  ignored: ``late_report`` (a problem, naming the track and the lag).  A vehicle whose
  clock lags by more than the timeout thus never flaps; one whose reports stop, then
  resume, is dropped (``track_lost``) and then new again (``track_new``).
* Non-finite lat/lon or time: the report is skipped, ``non_finite_position``.  A
  non-finite altitude or velocity is treated as unknown, ``non_finite_field``.
* A report farther than ``input.max_range_m`` (great circle) from the station is
  skipped: ``out_of_range`` (a problem naming the track and the distance).  On the hot
  path this costs four comparisons: a lat/lon box inscribed in the range circle is
  accepted outright, only reports outside it get the exact distance.  (Speed, altitude
  and sentinel checks are the adapters' job.)
* Auto origin (station lat/lon unset): reports are HELD, not lost, until
  ``station.auto_origin_reports`` of them lie within ``input.max_range_m`` of one of
  them (the earliest such report, in arrival order).  The medoid of that agreeing
  group (the member with the least sum of distances to the others; the earliest on a
  tie) becomes the origin, at the station's altitude: deterministic, so a replay
  reproduces it.  It is logged, with how many agreed and how many were out of range;
  then every held report is ingested in arrival order under the rules above.  One
  vehicle reporting that many times agrees with itself.  At most ``HOLD_MAX_REPORTS``
  are held: when full, the held report that agrees with the fewest others (the oldest
  among them) is let go, ``origin_hold_full``.
* At most ``max_tracks`` tracks (``MAX_TRACKS``): a report that would start one more
  is refused, ``track_limit``; tracks already held keep being updated, and this
  station's MAVLink systems (``sys:N``, at most 256, the fleet among them) are always
  admitted; another station's (``sys:N@B``, shared over Zenoh) are not.
* Unknown altitude: the track keeps its previous altitude; a track that has never had
  one is held (counted, shown by :meth:`info`) but left OUT of snapshots, so out of
  detection, until an altitude arrives: ``no_altitude`` per such report.  Vertical
  separation cannot be judged without it, and a guess would be worse than nothing.
* Unknown horizontal velocity: a finite difference from the track's previous report if
  that is >= 0.5 s older, else from the start of the current estimation window (for
  targets reporting faster than 2 Hz without velocity), else the track's last velocity
  is held (0 for a new track).  Flagged ``velocity_estimated``.
* Unknown vertical speed: 0.
* A track not updated for ``timeout_s`` (``now - last > timeout_s``) is dropped at the
  next snapshot.  After a drop that removed most rows, the per-track dicts are rebuilt
  so that a flood's hash tables do not stay allocated.

Velocities in reports are on the target's own north/east/up axes; in a snapshot they
are on the station's east/north axes.  Altitude (not ENU up) carries the vertical.
"""

from __future__ import annotations

import logging
import math
from array import array
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from itertools import compress
from math import isfinite
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.config import InputConfig, StationConfig
from gcs.counters import Counters
from gcs.geodesy import EARTH_MEAN_RADIUS_M, FloatArray, LocalFrame, great_circle_m, north_east_offset_m
from gcs.model import AltitudeKind, HeartbeatReport, PositionBatch, PositionReport, Source, TargetReport

_log = logging.getLogger("gcs.tracks")

MIN_ESTIMATE_SPAN_S = 0.5  # shortest time base of a finite-difference velocity
MAX_WINDOW_AGE_S = 5.0  # an estimation window older than this is restarted, not used
_MAV_AUTOPILOT_INVALID = 8  # MAV_AUTOPILOT_INVALID: a component that is not the autopilot
HOLD_MAX_REPORTS = 256  # auto origin: reports held at most until enough agree
MAX_TRACKS = 10_000  # tracks held at most (MAVLink systems besides); ~10x a dense real sky within 300 km
_VEHICLE_PREFIX = "sys:"
_NO_CALLSIGNS: Mapping[str, str] = MappingProxyType({})


@dataclass(frozen=True)
class TrackInfo:
    """Per-track metadata for the live table and events."""

    track_id: str
    source: Source
    callsign: str | None  # the last one reported, kept while later reports carry none
    last_report_s: float
    reports: int  # accepted position reports
    alt_kind: AltitudeKind
    velocity_estimated: bool  # the last report had no (finite) horizontal velocity
    heartbeat: HeartbeatReport | None
    has_altitude: bool  # False: held out of snapshots until an altitude arrives


@dataclass(frozen=True, eq=False)
class TrackSnapshot:
    """All tracks with an altitude, in the station frame, extrapolated to ``time_s``.

    Arrays are read-only; row k is track ``ids[k]``.  Rows are in first-seen order.
    """

    time_s: float  # the cycle time everything is extrapolated to
    ids: tuple[str, ...]
    pos_m: FloatArray  # (N, 2) east, north in the station ENU frame
    alt_m: FloatArray  # (N,) altitude, extrapolated with the climb rate
    vel_mps: FloatArray  # (N, 2) east, north velocity on the station axes
    vs_mps: FloatArray  # (N,) climb rate, up positive
    age_s: FloatArray  # (N,) time_s - report time (negative for a report stamped after time_s)
    dropped: tuple[str, ...]  # tracks dropped at this cycle for timeout (those that had an altitude)
    # Row k's source and altitude kind (those of its last accepted report) and the callsigns last
    # reported, frozen with the snapshot (a store's snapshot always has them; one built by hand may not: empty).
    sources: tuple[Source, ...] = ()
    alt_kinds: tuple[AltitudeKind, ...] = ()
    callsigns: Mapping[str, str] = field(default_factory=lambda: _NO_CALLSIGNS)

    @cached_property
    def _rows(self) -> dict[str, int]:
        return {tid: k for k, tid in enumerate(self.ids)}

    def index(self, track_id: str) -> int:
        """Row of ``track_id``; KeyError if it is not in this snapshot."""
        return self._rows[track_id]

    def __len__(self) -> int:
        return len(self.ids)


def _frozen(*arrays: FloatArray) -> list[FloatArray]:
    for a in arrays:
        a.flags.writeable = False
    return list(arrays)


def _unit_vector(lat_deg: float, lon_deg: float) -> tuple[float, float, float]:
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    return math.cos(phi) * math.cos(lam), math.cos(phi) * math.sin(lam), math.sin(phi)


class _OriginVote:
    """The auto origin's vote: reports held until ``needed`` lie within ``range_m`` of one of them.

    ``votes[k]`` is how many held reports (k itself included) lie within range of held
    report k; "within range" is a dot product of unit vectors against cos(range / R).
    O(held) numpy work per report, and only until the origin is set.
    """

    def __init__(self, needed: int, range_m: float, capacity: int) -> None:
        self.needed = max(1, needed)
        self.capacity = max(1, capacity)
        self._cos_range = math.cos(min(math.pi, range_m / EARTH_MEAN_RADIUS_M))
        self.held: list[PositionReport] = []
        self._xyz = np.empty((self.capacity, 3))
        self._votes = np.zeros(self.capacity, dtype=np.int64)

    def add(self, report: PositionReport) -> tuple[int | None, PositionReport | None]:
        """Hold ``report`` (finite lat/lon); the earliest held report with enough votes, if any, and the evicted one."""
        evicted = self._evict() if len(self.held) >= self.capacity else None
        n = len(self.held)
        u = np.array(_unit_vector(report.lat_deg, report.lon_deg))
        near = self._xyz[:n] @ u >= self._cos_range
        self._votes[:n] += near
        self._votes[n] = 1 + int(np.count_nonzero(near))
        self._xyz[n] = u
        self.held.append(report)
        agreed = np.flatnonzero(self._votes[:n + 1] >= self.needed)
        return (int(agreed[0]) if agreed.size else None), evicted

    def origin(self, centre: int) -> tuple[int, int, int]:
        """(origin, agreeing, in range of it): the medoid of the reports within range of ``centre``.

        The medoid (least sum of angular distances to the others; the earliest on a tie) of
        the agreeing group, so that one stray report that happens to lie within range of
        the group, held before it, does not become the origin at the group's edge.
        """
        n = len(self.held)
        xyz = self._xyz[:n]
        group = np.flatnonzero(xyz @ xyz[centre] >= self._cos_range)
        g = xyz[group]
        angles = np.arccos(np.clip(g @ g.T, -1.0, 1.0))
        origin = int(group[int(np.argmin(angles.sum(axis=1)))])
        in_range = int(np.count_nonzero(xyz @ xyz[origin] >= self._cos_range))
        return origin, len(group), in_range

    def _evict(self) -> PositionReport:
        """Let go of the held report with the fewest votes (the oldest among them)."""
        n = len(self.held)
        k = int(np.argmin(self._votes[:n]))  # argmin: the first, i.e. the oldest, of the least agreed
        self._votes[:n] -= self._xyz[:n] @ self._xyz[k] >= self._cos_range
        self._xyz[k:n - 1] = self._xyz[k + 1:n].copy()
        self._votes[k:n - 1] = self._votes[k + 1:n].copy()
        return self.held.pop(k)


def _inner_box(lat_deg: float, lon_deg: float, range_m: float) -> tuple[float, float, float, float]:
    """(lat_lo, lat_hi, lon_lo, lon_hi), deg: a box around the point whose corners (so all of it) lie within range.

    On a sphere the farthest point of such a box from its centre is a corner, so
    checking the corners suffices.  Empty (lo > hi) where none is useful (at a pole).
    """
    delta_deg = math.degrees(min(math.pi / 2, range_m / EARTH_MEAN_RADIUS_M))
    half_lat = delta_deg / math.sqrt(2.0)
    for _ in range(60):
        pole_side = abs(lat_deg) + half_lat
        if pole_side >= 89.0:
            half_lat *= 0.9
            continue
        half_lon = half_lat / math.cos(math.radians(pole_side))
        box = (lat_deg - half_lat, lat_deg + half_lat, max(-180.0, lon_deg - half_lon),
               min(180.0, lon_deg + half_lon))
        if all(great_circle_m(lat_deg, lon_deg, la, lo) <= range_m for la in box[:2] for lo in box[2:]):
            return box
        half_lat *= 0.95
    return (math.inf, -math.inf, math.inf, -math.inf)


class TrackStore:
    """Latest report of every target, turned into a :class:`TrackSnapshot` per cycle."""

    def __init__(self, station: StationConfig, timeout_s: float, counters: Counters,
                 limits: InputConfig | None = None, max_tracks: int = MAX_TRACKS,
                 hold_max_reports: int = HOLD_MAX_REPORTS) -> None:
        if not timeout_s > 0:
            raise ValueError(f"track timeout must be > 0 s, got {timeout_s!r}")
        limits = InputConfig() if limits is None else limits
        self._station = station
        self._timeout_s = timeout_s
        self._counters = counters
        self._range_m = limits.max_range_m
        self._max_tracks = max_tracks
        self._last_cycle_s = -math.inf  # the latest snapshot's time
        self._accepted_dropped = 0  # reports taken into tracks since dropped
        self.frame: LocalFrame | None = None
        # A lat/lon box surely in range (empty until the frame is set): see _inner_box.
        self._lat_lo, self._lat_hi, self._lon_lo, self._lon_hi = math.inf, -math.inf, math.inf, -math.inf
        self._vote: _OriginVote | None = None
        if station.lat_deg is not None and station.lon_deg is not None:
            self._set_frame(LocalFrame(station.lat_deg, station.lon_deg, station.alt_m))
        else:
            needed = station.auto_origin_reports  # the hold always has room for that many
            self._vote = _OriginVote(needed, self._range_m, max(hold_max_reports, needed))
        # Columns, one row per track (rows are compacted when tracks are dropped).
        self._rows: dict[str, int] = {}
        self._ids: list[str] = []
        self._t = array("d")
        self._lat = array("d")
        self._lon = array("d")
        self._alt = array("d")  # nan: never known
        self._vn = array("d")  # target's own north/east/up axes
        self._ve = array("d")
        self._vu = array("d")
        self._est: list[bool] = []
        self._n = array("q")
        self._src: list[Source] = []  # the last accepted report's
        self._kind: list[AltitudeKind] = []
        self._columns: tuple[Any, ...] = (self._ids, self._t, self._lat, self._lon, self._alt, self._vn,
                                                self._ve, self._vu, self._est, self._n, self._src, self._kind)
        # Rarely written, keyed by track id.
        self._callsigns: dict[str, str] = {}
        self._callsigns_view: Mapping[str, str] | None = None  # a frozen copy for snapshots, while unchanged
        self._windows: dict[str, tuple[float, float, float]] = {}  # velocity estimation: (t, lat, lon)
        self._heartbeats: dict[str, HeartbeatReport] = {}
        self._targets: dict[str, TargetReport] = {}

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, track_id: object) -> bool:
        return track_id in self._rows

    @property
    def accepted(self) -> int:
        """Reports taken into tracks so far (held ones counted once ingested); O(tracks)."""
        return self._accepted_dropped + sum(self._n)

    @property
    def held(self) -> int:
        """Reports held for the auto origin (0 once it is set)."""
        return 0 if self._vote is None else len(self._vote.held)

    # -- ingest: the hot path -------------------------------------------------------

    def ingest(self, report: PositionReport) -> bool:
        """Take one report; False if it was ignored (stale, unusable, out of range, refused).

        True: taken, or held until the auto origin is set (then judged like any other).
        """
        track_id = report.track_id
        row = self._rows.get(track_id)
        if row is None:
            if self.frame is None:
                return self._hold(report)
            if not self._admit(report):
                return False
            row = self._new_row(track_id)
        t = report.time_s
        if not t > self._t[row]:
            self._stale(report)
            return False
        lat = report.lat_deg
        lon = report.lon_deg
        if not (self._lat_lo <= lat <= self._lat_hi and self._lon_lo <= lon <= self._lon_hi) \
                and not self._plausible(report):
            return False  # (nan fails the box, and _plausible counts it)
        vn = report.vel_north_mps
        ve = report.vel_east_mps
        if vn is None or ve is None or not isfinite(vn + ve):
            vn, ve = self._unknown_velocity(row, report)
            self._est[row] = True
        else:
            self._est[row] = False
        alt = report.alt_m
        if alt is not None and isfinite(alt):
            self._alt[row] = alt
        else:
            self._unknown_altitude(row, report)
        vu = report.vel_up_mps
        self._vu[row] = vu if vu is not None and isfinite(vu) else self._unknown_climb(report)
        self._t[row] = t
        self._lat[row] = lat
        self._lon[row] = lon
        self._vn[row] = vn
        self._ve[row] = ve
        self._n[row] += 1
        self._src[row] = report.source
        self._kind[row] = report.alt_kind
        cs = report.callsign
        if cs is not None and self._callsigns.get(track_id) != cs:
            self._callsigns[track_id] = cs
            self._callsigns_view = None  # the next snapshot copies them
        return True

    def ingest_batch(self, batch: PositionBatch) -> None:
        """Take the reports of ``batch`` in order: the same as :meth:`ingest` of each row, in bulk.

        The rows that :meth:`ingest` takes with no side path (a track already held, a newer time,
        inside the lat/lon box surely in range, an altitude and a horizontal velocity) are written
        as arrays, the last of each track's winning; every other row (a new track, one to judge
        for range, without altitude or velocity) goes through :meth:`ingest` itself, in its place.
        The times must not go back (replay's fast path guarantees it); if they do, every row goes
        the per-report way."""
        n = len(batch)
        if not n:
            return
        t = batch.time_s
        if self.frame is None or (n > 1 and bool(np.any(t[1:] < t[:-1]))):
            for k in range(n):
                self.ingest(batch.report(k))
            return
        get = self._rows.get
        rows = np.fromiter((get(tid, -1) for tid in batch.track_ids), dtype=np.int64, count=n)
        lat, lon = batch.lat_deg, batch.lon_deg
        simple = ((rows >= 0) & (lat >= self._lat_lo) & (lat <= self._lat_hi) & (lon >= self._lon_lo)
                  & (lon <= self._lon_hi) & ~np.isnan(batch.alt_m) & ~np.isnan(batch.vel_north_mps)
                  & ~np.isnan(batch.vel_east_mps))
        start = 0
        for k in np.flatnonzero(~simple).tolist():
            if k > start:
                self._ingest_rows(batch, rows, start, k)
            self.ingest(batch.report(k))
            start = k + 1
        if start < n:
            self._ingest_rows(batch, rows, start, n)

    def _ingest_rows(self, batch: PositionBatch, rows: np.ndarray, k0: int, k1: int) -> None:
        """Rows ``k0:k1`` of ``batch``, all simple (see :meth:`ingest_batch`), at ``rows`` of the store."""
        r = rows[k0:k1]
        t = batch.time_s[k0:k1]
        order = np.argsort(r, kind="stable")  # by row, in arrival order within each
        rs, ts = r[order], t[order]
        # a row is taken when newer than its track's latest time: the store's, or (times never go back) the
        # previous row of the same track in the batch, whether that one was taken or not
        prev = np.frombuffer(self._t, dtype=np.float64)[rs]
        later = np.flatnonzero(rs[1:] == rs[:-1]) + 1
        prev[later] = np.maximum(prev[later], ts[later - 1])
        fresh = ts > prev
        stale = len(fresh) - int(np.count_nonzero(fresh))
        if stale:
            self._counters.count("stale_report", stale)
        taken = order[fresh] + k0  # batch rows taken, grouped by track, in arrival order within each
        if not len(taken):
            return
        tr = rows[taken]
        last = np.ones(len(tr), dtype=bool)  # the last taken row of each track sets it
        last[:-1] = tr[:-1] != tr[1:]
        counts = np.diff(np.append(np.flatnonzero(np.append(True, tr[1:] != tr[:-1])), len(tr)))
        win = taken[last]
        at = tr[last]
        vu = batch.vel_up_mps[win]
        vu = np.where(np.isnan(vu), 0.0, vu)  # unknown climb: 0 (no count: unknown, not non-finite)
        for col, values in ((self._t, batch.time_s[win]), (self._lat, batch.lat_deg[win]),
                            (self._lon, batch.lon_deg[win]), (self._alt, batch.alt_m[win]),
                            (self._vn, batch.vel_north_mps[win]), (self._ve, batch.vel_east_mps[win]),
                            (self._vu, vu)):
            np.frombuffer(col, dtype=np.float64)[at] = values  # a view for the write only: the column can grow again
        np.frombuffer(self._n, dtype=np.int64)[at] += counts
        est, src, kind = self._est, self._src, self._kind
        sources, kinds = batch.sources, batch.alt_kinds
        for x, k in zip(at.tolist(), win.tolist(), strict=True):
            est[x] = False
            src[x] = sources[k]
            kind[x] = kinds[k]
        cs = batch.callsigns
        for k in taken.tolist():  # in each track's arrival order: its last callsign stays
            c = cs[k]
            if c is not None:
                tid = batch.track_ids[k]
                if self._callsigns.get(tid) != c:
                    self._callsigns[tid] = c
                    self._callsigns_view = None

    # -- ingest: the slow paths -----------------------------------------------------

    def _set_frame(self, frame: LocalFrame) -> None:
        self.frame = frame
        self._lat_lo, self._lat_hi, self._lon_lo, self._lon_hi = _inner_box(frame.lat_deg, frame.lon_deg,
                                                                             self._range_m)

    def _admit(self, report: PositionReport) -> bool:
        """Checks for the first report of a track (the frame is set)."""
        if not isfinite(report.time_s + report.lat_deg + report.lon_deg):
            self._bad_position(report)
            return False
        lag_s = self._last_cycle_s - report.time_s
        if lag_s > self._timeout_s:
            self._counters.problem("late_report", f"{report.track_id}: report stamped {lag_s:.1f} s before the last "
                                   f"cycle, older than the track timeout ({self._timeout_s:g} s): ignored")
            return False
        if not self._plausible(report):
            return False
        tid = report.track_id
        own_system = tid.startswith(_VEHICLE_PREFIX) and "@" not in tid  # not another station's sys:N@B
        if len(self._ids) >= self._max_tracks and not own_system:
            self._counters.problem("track_limit", f"{tid}: new track refused, {len(self._ids)} tracks "
                                   "held (the limit; this station's MAVLink systems are still admitted)")
            return False
        return True

    def _plausible(self, report: PositionReport) -> bool:
        """Finite and within ``max_range_m`` of the station (the frame is set); counts it if not."""
        lat, lon = report.lat_deg, report.lon_deg
        if not isfinite(lat + lon):
            self._bad_position(report)
            return False
        assert self.frame is not None
        range_m = great_circle_m(self.frame.lat_deg, self.frame.lon_deg, lat, lon)
        if range_m > self._range_m:
            self._counters.problem("out_of_range", f"{report.track_id}: report {range_m / 1000.0:.1f} km from the "
                                   f"station (lat {lat:.6f}, lon {lon:.6f} deg), beyond input.max_range_m = "
                                   f"{self._range_m / 1000.0:g} km: skipped")
            return False
        return True

    def _hold(self, report: PositionReport) -> bool:
        """Auto origin: hold ``report``; set the origin and ingest the held reports once enough agree."""
        assert self._vote is not None
        if not isfinite(report.time_s + report.lat_deg + report.lon_deg):
            self._bad_position(report)
            return False
        vote = self._vote
        centre, evicted = vote.add(report)
        if evicted is not None:
            self._counters.problem("origin_hold_full", f"auto origin: {len(vote.held)} reports held and no "
                                   f"{vote.needed} of them within {self._range_m / 1000.0:g} km of one another; "
                                   f"let go the report of {evicted.track_id} at lat {evicted.lat_deg:.6f}, lon "
                                   f"{evicted.lon_deg:.6f} deg (the least agreed, oldest)")
        if centre is None:
            return True
        origin, agreed, in_range = vote.origin(centre)
        c = vote.held[origin]
        held = vote.held
        self._vote = None
        self._set_frame(LocalFrame(c.lat_deg, c.lon_deg, self._station.alt_m))
        _log.info("station origin (auto) set at the report of %s: lat %.7f deg, lon %.7f deg, alt %.1f m, the medoid "
                  "of %d agreeing reports; %d of the %d reports held lie within input.max_range_m (%g km) of it, "
                  "%d out of range", c.track_id, c.lat_deg, c.lon_deg, self._station.alt_m, agreed, in_range,
                  len(held), self._range_m / 1000.0, len(held) - in_range)
        for r in held:
            self.ingest(r)
        return True

    def _new_row(self, track_id: str) -> int:
        row = len(self._ids)
        self._rows[track_id] = row
        nan = float("nan")
        for column, blank in zip(self._columns, (track_id, -float("inf"), nan, nan, nan, 0.0, 0.0, 0.0,
                                                  False, 0, Source.ADSB, AltitudeKind.MSL), strict=True):
            column.append(blank)
        return row

    def _stale(self, report: PositionReport) -> None:
        if isfinite(report.time_s):
            self._counters.count("stale_report")
        else:
            self._bad_position(report)

    def _bad_position(self, report: PositionReport) -> None:
        self._counters.problem("non_finite_position",
                               f"{report.track_id}: report skipped, non-finite time/lat/lon "
                               f"({report.time_s!r}, {report.lat_deg!r}, {report.lon_deg!r})")

    def _bad_field(self, report: PositionReport, name: str) -> None:
        self._counters.problem("non_finite_field", f"{report.track_id}: non-finite {name}, taken as unknown")

    def _unknown_climb(self, report: PositionReport) -> float:
        if report.vel_up_mps is not None:
            self._bad_field(report, "vertical speed")
        return 0.0

    def _unknown_altitude(self, row: int, report: PositionReport) -> None:
        if report.alt_m is not None:
            self._bad_field(report, "altitude")
        if not isfinite(self._alt[row]):
            self._counters.count("no_altitude")

    def _unknown_velocity(self, row: int, report: PositionReport) -> tuple[float, float]:
        """Estimated (north, east) velocity for a report without one (see the module docstring)."""
        if report.vel_north_mps is not None and report.vel_east_mps is not None:
            self._bad_field(report, "horizontal velocity")
        track_id, t = report.track_id, report.time_s
        previous = (self._t[row], self._lat[row], self._lon[row])  # lat nan: a new track
        window = self._windows.get(track_id)
        base = None
        if isfinite(previous[1]) and t - previous[0] >= MIN_ESTIMATE_SPAN_S:
            base = previous
        elif window is not None and MIN_ESTIMATE_SPAN_S <= t - window[0] <= MAX_WINDOW_AGE_S:
            base = window
        if base is None:  # too close in time: hold the last velocity, make sure a window is open
            if window is None or t - window[0] > MAX_WINDOW_AGE_S:
                self._windows[track_id] = previous if isfinite(previous[1]) else (t, report.lat_deg, report.lon_deg)
            return self._vn[row], self._ve[row]
        self._windows[track_id] = (t, report.lat_deg, report.lon_deg)
        alt = self._alt[row]
        north_m, east_m = north_east_offset_m(base[1], base[2], report.lat_deg, report.lon_deg,
                                              alt if isfinite(alt) else 0.0)
        span_s = t - base[0]
        return north_m / span_s, east_m / span_s

    # -- heartbeats -----------------------------------------------------------------

    def ingest_heartbeat(self, hb: HeartbeatReport) -> None:
        """Keep the identity and mode of ``hb.track_id`` (its latest autopilot heartbeat).

        A heartbeat from a component that is not an autopilot (MAV_AUTOPILOT_INVALID:
        a companion computer, a gimbal) does not replace one from the autopilot.
        """
        old = self._heartbeats.get(hb.track_id)
        if old is not None:
            if not hb.time_s >= old.time_s:
                self._counters.count("stale_heartbeat")
                return
            if hb.autopilot == _MAV_AUTOPILOT_INVALID and old.autopilot != _MAV_AUTOPILOT_INVALID:
                return
        self._heartbeats[hb.track_id] = hb

    # -- position targets (goals) ---------------------------------------------------

    def ingest_target(self, report: TargetReport) -> bool:
        """Keep a vehicle's latest position target; False if stale or unusable."""
        old = self._targets.get(report.track_id)
        if old is not None and not report.time_s > old.time_s:
            self._counters.count("stale_target")
            return False
        if not (isfinite(report.lat_deg) and isfinite(report.lon_deg) and isfinite(report.time_s)):
            self._counters.problem("non_finite_position", f"{report.track_id}: non-finite target; ignored")
            return False
        self._targets[report.track_id] = report
        return True

    def goals_m(self, track_ids: Iterable[str]) -> dict[str, tuple[float, float]]:
        """East/north of the position targets of those ``track_ids`` that have one (called rarely)."""
        known = [tid for tid in track_ids if tid in self._targets]
        if self.frame is None or not known:
            return {}
        reps = [self._targets[tid] for tid in known]
        h = [self._station.alt_m if r.alt_m is None else r.alt_m for r in reps]
        east, north, _ = self.frame.to_enu(np.array([r.lat_deg for r in reps]),
                                           np.array([r.lon_deg for r in reps]), np.array(h))
        return {tid: (float(e), float(n)) for tid, e, n in zip(known, east, north, strict=True)}

    # -- per cycle ------------------------------------------------------------------

    def info(self, track_id: str) -> TrackInfo:
        """Metadata of a held track; KeyError if there is none."""
        row = self._rows[track_id]
        return TrackInfo(track_id=track_id, source=self._src[row], callsign=self._callsigns.get(track_id),
                         last_report_s=self._t[row], reports=self._n[row], alt_kind=self._kind[row],
                         velocity_estimated=self._est[row], heartbeat=self._heartbeats.get(track_id),
                         has_altitude=isfinite(self._alt[row]))

    def snapshot(self, now_s: float) -> TrackSnapshot:
        """Drop timed-out tracks, then all others with an altitude, extrapolated to ``now_s``."""
        self._last_cycle_s = now_s
        t = np.array(self._t, dtype=np.float64)
        alive = ~(now_s - t > self._timeout_s)
        dropped: tuple[str, ...] = ()
        if not alive.all():
            dropped = self._drop(alive)
            t = t[alive]
        self._forget_heartbeats(now_s)
        columns = [t, *(np.array(c, dtype=np.float64) for c in (self._lat, self._lon, self._alt,
                                                                  self._vn, self._ve, self._vu))]
        ids: tuple[str, ...] = tuple(self._ids)
        sources: tuple[Source, ...] = tuple(self._src)
        kinds: tuple[AltitudeKind, ...] = tuple(self._kind)
        usable = np.isfinite(columns[3])
        if not usable.all():
            keep = np.flatnonzero(usable).tolist()
            columns = [c[keep] for c in columns]
            ids, sources, kinds = (tuple(c[k] for k in keep) for c in (ids, sources, kinds))  # type: ignore[assignment]
        t, lat, lon, alt, vn, ve, vu = columns
        if self._callsigns_view is None:
            self._callsigns_view = MappingProxyType(dict(self._callsigns))
        if self.frame is None or not ids:
            zero = np.zeros(0)
            pos_m, vel_mps, alt_m, vs_mps, age_s = _frozen(np.zeros((0, 2)), np.zeros((0, 2)), zero, zero, zero)
            return TrackSnapshot(now_s, (), pos_m, alt_m, vel_mps, vs_mps, age_s, dropped)
        east, north, _ = self.frame.to_enu(lat, lon, alt)  # altitude as height: horizontal only
        v_east, v_north, _ = self.frame.velocity_to_frame(lat, lon, vn, ve, vu)
        age = now_s - t
        pos_m, vel_mps, alt_m, vs_mps, age_s = _frozen(
            np.column_stack((east + v_east * age, north + v_north * age)),
            np.column_stack((v_east, v_north)), alt + vu * age, vu, age)
        return TrackSnapshot(now_s, ids, pos_m, alt_m, vel_mps, vs_mps, age_s, dropped, sources, kinds,
                             self._callsigns_view)

    def _drop(self, alive: NDArray[np.bool_]) -> tuple[str, ...]:
        """Remove the rows not ``alive``, keeping the others' order; the ids of those that had an altitude."""
        dead = np.flatnonzero(~alive).tolist()
        dropped = tuple(self._ids[row] for row in dead if isfinite(self._alt[row]))
        self._accepted_dropped += sum(self._n[row] for row in dead)
        self._callsigns_view = None
        for track_id in (self._ids[row] for row in dead):
            self._callsigns.pop(track_id, None)
            self._windows.pop(track_id, None)
            self._targets.pop(track_id, None)
        keep = alive.tolist()
        for column in self._columns:  # a list or an array shrinks its buffer below half use
            column[:] = (array(column.typecode, compress(column, keep)) if isinstance(column, array)
                         else list(compress(column, keep)))
        self._rows = {track_id: row for row, track_id in enumerate(self._ids)}
        if len(dead) > len(self._ids):  # most went (a flood): dicts never shrink on deletion, so rebuild them
            self._callsigns = dict(self._callsigns)
            self._windows = dict(self._windows)
            self._targets = dict(self._targets)
            self._heartbeats = dict(self._heartbeats)
        return dropped

    def _forget_heartbeats(self, now_s: float) -> None:
        """Heartbeats of systems with no track, older than the timeout, are let go."""
        old = [tid for tid, hb in self._heartbeats.items()
               if tid not in self._rows and now_s - hb.time_s > self._timeout_s]
        for track_id in old:
            del self._heartbeats[track_id]
