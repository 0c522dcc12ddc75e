"""The station's state as JSON objects: one schema for ``--json``, Zenoh and the browser view.

Every consumer that shows the station to someone else (the Zenoh publisher, the live view)
takes its objects from here, so that a track sample, a health sample or the open conflicts
and active plans mean the same wherever they are read (``docs/schema/events.schema.json``).

* :class:`CycleTracks`: one cycle's track samples (``{"event": "track", ...}``), built lazily
  off the cycle's thread from the view's read-only snapshot;
* :func:`health_sample`: the per-cycle ``health`` object;
* :class:`FeedState`: the open conflicts and the active plans, from the events.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from gcs.config import Config
from gcs.geodesy import LocalFrame
from gcs.model import Source
from gcs.tracks import TrackInfo, TrackSnapshot
from gcs.view import CycleView

_frames = threading.local()  # a LocalFrame per thread and origin (a pyproj Transformer is not thread-safe)


def _frame(origin: tuple[float, float, float]) -> LocalFrame:
    frames: dict[tuple[float, float, float], LocalFrame] | None = getattr(_frames, "by_origin", None)
    if frames is None:
        frames = _frames.by_origin = {}
    frame = frames.get(origin)
    if frame is None:
        frame = frames[origin] = LocalFrame(*origin)
    return frame


TRACK_FIELDS = ("time", "track", "source", "callsign", "lat_deg", "lon_deg", "alt_m", "alt_kind", "east_m",
                 "north_m", "vel_north_mps", "vel_east_mps", "vs_mps", "age_s")
# The text json.dumps(d, separators=(", ", ": ")) gives for a sample with finite numbers: floats by repr,
# strings escaped as json does (ensure_ascii), formatted in one step (a third of the time of json.dumps).
_TRACK_FORMAT = '{"event": "track", ' + ", ".join(f'"{f}": %s' for f in TRACK_FIELDS) + "}"
_q = json.encoder.encode_basestring_ascii
_CHUNK = 64  # track samples formatted at a time


class CycleTracks:
    """One cycle's track samples, built once, off the cycle's thread, by whoever needs them first
    (the worker publishing them, or a snapshot query).  Holds only what cannot change: the view's
    read-only snapshot arrays, the origin, and each track's (frozen) ``TrackInfo``."""

    __slots__ = ("_dicts", "_lock", "_rows", "_texts", "infos", "origin", "snap", "time_s")

    def __init__(self, time_s: float, snap: TrackSnapshot, origin: tuple[float, float, float] | None,
                 infos: list[TrackInfo] | None) -> None:
        self.time_s, self.snap, self.origin, self.infos = time_s, snap, origin, infos
        self._rows: list[tuple[Any, ...]] | None = None
        self._dicts: list[dict[str, Any]] | None = None
        self._texts: list[str] | None = None
        self._lock = threading.Lock()

    def dicts(self) -> list[dict[str, Any]]:
        """The samples as objects (the snapshot's ``tracks``)."""
        with self._lock:
            if self._dicts is None:
                self._dicts = [{"event": "track", **dict(zip(TRACK_FIELDS, row, strict=True))}
                               for row in self._values()]
            return self._dicts

    def text(self, row: int) -> str:
        """Row ``row``'s sample as JSON text (what ``tracks/<id>`` carries), formatted a chunk of
        rows at a time (the worker holds the interpreter briefly, the cycle's thread gets it back soon)."""
        with self._lock:
            values = self._values()
            if self._texts is None:
                self._texts = []
            texts = self._texts
            while len(texts) <= row:
                texts.extend(_TRACK_FORMAT % (repr(r[0]), _q(r[1]), _q(r[2]), "null" if r[3] is None else _q(r[3]),
                                              *map(repr, r[4:7]), _q(r[7]), *map(repr, r[8:]))
                             if all(map(math.isfinite, (r[0], *r[4:7], *r[8:]))) else
                             dumps({"event": "track", **dict(zip(TRACK_FIELDS, r, strict=True))})
                             for r in values[len(texts):len(texts) + _CHUNK])
            return texts[row]

    def _values(self) -> list[tuple[Any, ...]]:
        """One row per snapshot track, in ``TRACK_FIELDS`` order: station ENU (east/north of the
        origin), the WGS84 lat/lon of that point at ``alt_m`` (the exact inverse of the store's
        projection), the velocity on the track's own north/east axes (true north at the track), all
        extrapolated to the cycle.  Called under the lock."""
        if self._rows is not None:
            return self._rows
        snap = self.snap
        if not snap.ids or self.origin is None:
            self._rows = []
            return self._rows
        frame = _frame(self.origin)
        east, north = snap.pos_m[:, 0], snap.pos_m[:, 1]
        lat, lon = frame.geodetic_at_altitude(east, north, snap.alt_m)
        v_n, v_e = _own_velocity(frame, lat, lon, snap.vel_mps[:, 0], snap.vel_mps[:, 1], snap.vs_mps)
        t = round(self.time_s, 3)
        if self.infos is None:  # the snapshot's own frozen last reports and callsigns
            cs = snap.callsigns
            meta = [(src.value, cs.get(tid), kind.value) for tid, src, kind in zip(snap.ids, snap.sources,
                                                                                   snap.alt_kinds, strict=True)]
        else:
            meta = [(i.source.value, i.callsign, i.alt_kind.value) for i in self.infos]
        cols = zip(snap.ids, meta, np.round(lat, 8).tolist(), np.round(lon, 8).tolist(),
                   np.round(snap.alt_m, 2).tolist(), np.round(east, 2).tolist(), np.round(north, 2).tolist(),
                   np.round(v_n, 3).tolist(), np.round(v_e, 3).tolist(), np.round(snap.vs_mps, 3).tolist(),
                   np.round(snap.age_s, 3).tolist(), strict=True)
        self._rows = [(t, tid, src, callsign, la, lo, alt, kind, e, n, vn, ve, vs, age)
                      for tid, (src, callsign, kind), la, lo, alt, e, n, vn, ve, vs, age in cols]
        return self._rows


def _own_velocity(frame: LocalFrame, lat: Any, lon: Any, v_east: Any, v_north: Any, vs: Any) -> tuple[Any, Any]:
    """North/east on the track's own axes whose station-frame east/north (with the track's own
    climb rate ``vs`` as its up, as the store rotates a report) are ``v_east``/``v_north``.

    The station-frame up the store dropped is rebuilt from a first guess: one step makes the
    error second order in the tilt between the two verticals (well under 1 mm/s at 100 km)."""
    n0, e0, _ = frame.velocity_from_frame(lat, lon, v_east, v_north, vs)
    _, _, up = frame.velocity_to_frame(lat, lon, n0, e0, vs)
    n1, e1, _ = frame.velocity_from_frame(lat, lon, v_east, v_north, up)
    return n1, e1


LinkStatus = Callable[[], dict[str, Any]]  # the links' state for the health sample, called once a cycle


def dumps(d: dict[str, Any]) -> str:
    """The same text as a ``--json`` line (``JsonLinesSink``), without the newline."""
    return json.dumps(d, separators=(", ", ": "))




def cycle_tracks(view: CycleView) -> tuple[CycleTracks, Sequence[Source]]:
    """The cycle's track samples (built later, by whoever reads them first) and each snapshot
    track's source, in snapshot order.  O(1) in the number of tracks for a store's snapshot."""
    snap = view.snapshot
    infos: list[TrackInfo] | None = None
    if len(snap.sources) == len(snap.ids):  # a store's snapshot: its frozen sources, read later
        sources: Sequence[Source] = snap.sources
    else:  # one built by hand: the view's (frozen) TrackInfos
        infos = list(map(view.tracks.__getitem__, snap.ids))
        sources = [info.source for info in infos]
    origin = None if view.origin is None else (view.origin.lat_deg, view.origin.lon_deg, view.origin.alt_m)
    return CycleTracks(view.time_s, snap, origin, infos), sources


def station_info(config: Config, name: str, view: CycleView) -> dict[str, Any]:
    """What a remote reader needs to draw the station: its frame, sector and separations."""
    o = view.origin
    return {"name": name,
            "origin": None if o is None else {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m},
            "sector_deg": list(config.zenoh.sector_deg),
            "horizontal_separation_m": config.detection.horizontal_separation_m,
            "vertical_separation_m": config.detection.vertical_separation_m,
            "lookahead_s": config.detection.lookahead_s,
            "plan_separation_m": config.resolver.separation_m}


def vehicle_states(view: CycleView, fleet_sysids: Iterable[int]) -> list[dict[str, Any]]:
    """Every vehicle heard (the registry as of the cycle): mode, link, in the fleet, under command."""
    fleet = frozenset(fleet_sysids)
    commanded = view.commanded
    return [{"id": t, "sysid": v.sysid, "autopilot": v.autopilot.value, "mode": v.mode, "link": v.link,
             "in_fleet": v.sysid in fleet, "commanded": t in commanded}
            for t, v in sorted(view.vehicles.items())]


def health_sample(view: CycleView, *, cycle_s: float | None, links: Mapping[str, Any], dropped: int,
                  station: Mapping[str, Any], fleet_sysids: Iterable[int]) -> dict[str, Any]:
    """The ``health`` object of a cycle (``docs/schema/events.schema.json``, ``$defs/health``)."""
    return {"event": "health", "time": round(view.time_s, 3), "cycle_s": cycle_s,
            "tracks": len(view.snapshot.ids), "conflicts": len(view.conflicts),
            "counters": dict(view.counters), "links": dict(links), "dropped": dropped,
            "station": dict(station), "vehicles": vehicle_states(view, fleet_sysids)}


class FeedState:
    """The open conflicts and the active plans, kept from the event objects in order.

    Open conflicts: the latest ``conflict`` object of each pair not yet cleared.  Active plans:
    the latest ``plan`` object of each cluster, dropped when a newer plan shares a member with
    it (superseded) or, at :meth:`retire`, when none of its members is in an open conflict or
    under command any more (finished).  The Zenoh snapshot and the browser view read the same.
    """

    def __init__(self) -> None:
        self.conflicts: dict[tuple[str, str], dict[str, Any]] = {}
        self.plans: dict[str, dict[str, Any]] = {}

    def on_event(self, d: Mapping[str, Any]) -> None:
        kind = d.get("event")
        if kind == "conflict":
            self.conflicts[(d["a"], d["b"])] = dict(d)
        elif kind == "conflict_cleared":
            self.conflicts.pop((d["a"], d["b"]), None)
        elif kind == "plan":
            members = set(d["cluster"])
            for cluster in [c for c, old in self.plans.items() if members & set(old["cluster"])]:
                del self.plans[cluster]
            self.plans["+".join(d["cluster"])] = dict(d)

    def retire(self, commanded: Iterable[str]) -> None:
        """Drop the plans none of whose members is in an open conflict or under command."""
        busy = {t for pair in self.conflicts for t in pair} | set(commanded)
        for cluster in [c for c, old in self.plans.items() if not set(old["cluster"]) & busy]:
            del self.plans[cluster]

    def open_conflicts(self) -> list[dict[str, Any]]:
        return [self.conflicts[k] for k in sorted(self.conflicts)]

    def active_plans(self) -> list[dict[str, Any]]:
        return [self.plans[k] for k in sorted(self.plans)]
