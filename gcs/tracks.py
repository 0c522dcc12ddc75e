"""The track store: one track per target, snapshotted into the station frame each cycle.

Ingest is the hot path (every message of every link, >100k a second in replay), so
:meth:`TrackStore.ingest` only writes the report's fields into per-track columns: a dict
maps the track id to its row, the columns are plain Python lists (a list item write
costs ~13 ns here against ~40 ns for a numpy element; ``list.append`` grows by
over-allocation, amortised O(1)).  No pyproj per message.  Once a cycle,
:meth:`TrackStore.snapshot` turns the columns into numpy arrays, converts ALL tracks
WGS84 -> station ENU in one vectorised pyproj call (:class:`gcs.geodesy.LocalFrame`),
rotates their velocities into the station axes, and extrapolates each track linearly
from its own report time to the cycle time.

Rules (see ``docs/tracks.md``):

* A report not newer than its track's last one (older, same time, or NaN time) is
  ignored: ``stale_report`` (silent count).
* Non-finite lat/lon or time: the report is skipped, ``non_finite_position``.  A
  non-finite altitude or velocity is treated as unknown, ``non_finite_field``.
  (Range and sentinel checks are the adapters' job: the store trusts SI reports.)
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
  next snapshot.

Velocities in reports are on the target's own north/east/up axes; in a snapshot they
are on the station's east/north axes.  Altitude (not ENU up) carries the vertical.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from itertools import compress
from math import isfinite
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.config import StationConfig
from gcs.counters import Counters
from gcs.geodesy import FloatArray, LocalFrame, north_east_offset_m
from gcs.model import AltitudeKind, HeartbeatReport, PositionReport, Source, TargetReport

_log = logging.getLogger("gcs.tracks")

MIN_ESTIMATE_SPAN_S = 0.5  # shortest time base of a finite-difference velocity
MAX_WINDOW_AGE_S = 5.0  # an estimation window older than this is restarted, not used
_MAV_AUTOPILOT_INVALID = 8  # MAV_AUTOPILOT_INVALID: a component that is not the autopilot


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


class TrackStore:
    """Latest report of every target, turned into a :class:`TrackSnapshot` per cycle."""

    def __init__(self, station: StationConfig, timeout_s: float, counters: Counters) -> None:
        if not timeout_s > 0:
            raise ValueError(f"track timeout must be > 0 s, got {timeout_s!r}")
        self._station = station
        self._timeout_s = timeout_s
        self._counters = counters
        self.frame: LocalFrame | None = None
        if station.lat_deg is not None and station.lon_deg is not None:
            self.frame = LocalFrame(station.lat_deg, station.lon_deg, station.alt_m)
        # Columns, one row per track (rows are compacted when tracks are dropped).
        self._rows: dict[str, int] = {}
        self._ids: list[str] = []
        self._t: list[float] = []
        self._lat: list[float] = []
        self._lon: list[float] = []
        self._alt: list[float] = []  # nan: never known
        self._vn: list[float] = []  # target's own north/east/up axes
        self._ve: list[float] = []
        self._vu: list[float] = []
        self._est: list[bool] = []
        self._n: list[int] = []
        self._last: list[PositionReport] = []
        self._columns: tuple[list[Any], ...] = (self._ids, self._t, self._lat, self._lon, self._alt, self._vn,
                                                self._ve, self._vu, self._est, self._n, self._last)
        # Rarely written, keyed by track id.
        self._callsigns: dict[str, str] = {}
        self._windows: dict[str, tuple[float, float, float]] = {}  # velocity estimation: (t, lat, lon)
        self._heartbeats: dict[str, HeartbeatReport] = {}
        self._targets: dict[str, TargetReport] = {}

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, track_id: object) -> bool:
        return track_id in self._rows

    # -- ingest: the hot path -------------------------------------------------------

    def ingest(self, report: PositionReport) -> bool:
        """Take one report; False if it was ignored (stale or unusable)."""
        track_id = report.track_id
        row = self._rows.get(track_id)
        if row is None:
            if not self._admit(report):
                return False
            row = self._new_row(track_id)
        t = report.time_s
        if not t > self._t[row]:
            self._stale(report)
            return False
        lat = report.lat_deg
        lon = report.lon_deg
        if not isfinite(lat + lon):
            self._bad_position(report)
            return False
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
        self._last[row] = report
        if report.callsign is not None:
            self._callsigns[track_id] = report.callsign
        return True

    # -- ingest: the slow paths -----------------------------------------------------

    def _admit(self, report: PositionReport) -> bool:
        """Checks for the first report of a track; sets the origin in auto mode."""
        if not isfinite(report.time_s + report.lat_deg + report.lon_deg):
            self._bad_position(report)
            return False
        if self.frame is None:
            self.frame = LocalFrame(report.lat_deg, report.lon_deg, self._station.alt_m)
            _log.info("station origin (auto) set from the first report of %s: lat %.7f deg, lon %.7f deg, "
                      "alt %.1f m", report.track_id, report.lat_deg, report.lon_deg, self._station.alt_m)
        return True

    def _new_row(self, track_id: str) -> int:
        row = len(self._ids)
        self._rows[track_id] = row
        nan = float("nan")
        for column, blank in zip(self._columns, (track_id, -float("inf"), nan, nan, nan, 0.0, 0.0, 0.0,
                                                  False, 0, None), strict=True):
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
        last = self._last[row]
        return TrackInfo(track_id=track_id, source=last.source, callsign=self._callsigns.get(track_id),
                         last_report_s=self._t[row], reports=self._n[row], alt_kind=last.alt_kind,
                         velocity_estimated=self._est[row], heartbeat=self._heartbeats.get(track_id),
                         has_altitude=isfinite(self._alt[row]))

    def snapshot(self, now_s: float) -> TrackSnapshot:
        """Drop timed-out tracks, then all others with an altitude, extrapolated to ``now_s``."""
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
        usable = np.isfinite(columns[3])
        if not usable.all():
            keep = np.flatnonzero(usable)
            columns = [c[keep] for c in columns]
            ids = tuple(ids[k] for k in keep)
        t, lat, lon, alt, vn, ve, vu = columns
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
        return TrackSnapshot(now_s, ids, pos_m, alt_m, vel_mps, vs_mps, age_s, dropped)

    def _drop(self, alive: NDArray[np.bool_]) -> tuple[str, ...]:
        """Remove the rows not ``alive``, keeping the others' order; the ids of those that had an altitude."""
        dead = np.flatnonzero(~alive).tolist()
        dropped = tuple(self._ids[row] for row in dead if isfinite(self._alt[row]))
        for track_id in (self._ids[row] for row in dead):
            self._callsigns.pop(track_id, None)
            self._windows.pop(track_id, None)
            self._targets.pop(track_id, None)
        keep = alive.tolist()
        for column in self._columns:
            column[:] = compress(column, keep)
        self._rows = {track_id: row for row, track_id in enumerate(self._ids)}
        return dropped

    def _forget_heartbeats(self, now_s: float) -> None:
        """Heartbeats of systems with no track, older than the timeout, are let go."""
        old = [tid for tid, hb in self._heartbeats.items()
               if tid not in self._rows and now_s - hb.time_s > self._timeout_s]
        for track_id in old:
            del self._heartbeats[track_id]
