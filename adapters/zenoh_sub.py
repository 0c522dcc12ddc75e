"""Taking the other stations' tracks and plans over Zenoh (``[zenoh] share_tracks``, ``docs/zenoh.md``).

:class:`ZenohSubscriber` subscribes to ``gcs/*/tracks/*`` and ``gcs/*/plans/*`` and keeps
what the OTHER stations publish (its own station's samples are ignored).  The Zenoh callback
runs on a Zenoh thread: it only validates a sample and appends it to a bounded queue
(drop-oldest, counted as ``zenoh_shared_dropped``).  The run's loop drains the queue before
each cycle (:meth:`ZenohSubscriber.drain`, through :class:`adapters.runner.Pipeline`), on the
run's clock, into reports for the monitor:

* a track sample of station B becomes a :class:`~gcs.model.PositionReport` with
  ``source=Source.SHARED`` and the id :func:`~gcs.model.shared_track_id` gives it:
  ``sys:1`` at B is ``sys:1@B`` here, an ADS-B target keeps its ``icao:`` id, so that two
  stations' reports of it are one track (the track store keeps the newer report);
* a plan on ``gcs/B/plans/<cluster>`` becomes one :class:`~gcs.model.IntentReport` per uav;
  a deleted plan key, a plan superseded by a newer one of B sharing a member, or a plan whose
  last step has ended gives an ``IntentReport`` with an empty ``heading_deg`` (no plan any more).
  A plan is put once, when it is made: at start the subscriber also queries the stations'
  snapshots (``gcs/*/snapshot``) for the plans they are flying already.

Every payload is checked (encoding ``application/json;gcs/1``, a JSON object, the event kind,
the required fields, finite numbers in sane ranges, the key's station and id matching the
payload's, the time within ``detection.track_timeout_s`` of the run's clock); anything else is
counted (``zenoh_bad_payload``, a message naming the key and the problem) and ignored.  A bad
sample never raises, and never makes a track.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import zenoh

from adapters.output import Consumer
from adapters.zenoh_session import ENCODING, SCHEMA_VERSION, ZenohError, open_session
from gcs.config import ZenohConfig
from gcs.counters import Counters
from gcs.geodesy import EARTH_MEAN_RADIUS_M
from gcs.model import AltitudeKind, IntentReport, PositionReport, Report, Source, shared_track_id
from gcs.view import CycleView

_log = logging.getLogger("gcs.zenoh")

BAD_PAYLOAD = "zenoh_bad_payload"
DROPPED = "zenoh_shared_dropped"
TRACKS_KEY = "gcs/*/tracks/*"
PLANS_KEY = "gcs/*/plans/*"
SNAPSHOT_KEY = "gcs/*/snapshot"

MAX_ALT_M = 20_000.0  # |altitude MSL| below this
MAX_SPEED_MPS = 350.0  # horizontal speed, each velocity component and vertical speed below this
MAX_STEP_S = 3600.0  # a plan's step
MAX_STEPS = 10_000  # a plan's steps per uav
MAX_START_OFFSET_S = 3600.0  # |a plan's start - its time|
MAX_CALLSIGN = 16

_STATION = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_VEHICLE = re.compile(r"sys:([0-9]{1,3})")
_ICAO = re.compile(r"icao:[0-9A-F]{6}")


class BadSampleError(ValueError):
    """A sample that is not a valid track or plan of another station; the message names the problem."""


@dataclass(frozen=True, slots=True)
class SharedTrack:
    """A validated track sample of ``station`` (the fields of the publisher's sample)."""

    station: str
    key: str
    track: str  # the id at the publishing station
    time_s: float  # the sample's (cycle) time there, UNIX s
    age_s: float  # how old its last report was at ``time_s``
    lat_deg: float
    lon_deg: float
    alt_m: float  # MSL
    vel_east_mps: float
    vel_north_mps: float
    vs_mps: float
    callsign: str | None
    alt_kind: AltitudeKind = AltitudeKind.MSL


@dataclass(frozen=True, slots=True)
class UavIntent:
    track: str  # the id at the publishing station, sys:N
    heading_deg: tuple[float, ...]  # seed convention, counter-clockwise from east
    speed_mps: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class SharedPlan:
    """A validated plan of ``station`` on ``plans/<cluster>``; ``uavs`` None: the key was deleted."""

    station: str
    key: str
    cluster: tuple[str, ...]
    time_s: float
    plan_id: str
    start_s: float
    step_s: float
    uavs: tuple[UavIntent, ...] | None
    from_snapshot: bool = False  # an active plan of the station's snapshot, read at start

    @property
    def end_s(self) -> float:
        steps = max((len(u.heading_deg) for u in self.uavs or ()), default=0)
        return self.start_s + steps * self.step_s


@dataclass
class _Active:
    members: tuple[str, ...]  # ids here (sys:N@B) of the plan's uavs
    plan_id: str
    end_s: float


# -- validation (pure; raises BadSampleError) ---------------------------------------------------

def _num(obj: dict[str, Any], name: str, lo: float | None = None, hi: float | None = None) -> float:
    if name not in obj:
        raise BadSampleError(f"no {name!r}")
    v = obj[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadSampleError(f"{name!r} is {type(v).__name__}, not a number")
    x = float(v)
    if not math.isfinite(x):
        raise BadSampleError(f"{name!r} is {v}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise BadSampleError(f"{name!r} = {x:g} out of range [{lo:g}, {hi:g}]")
    return x


def _nums(v: Any, name: str, lo: float, hi: float) -> tuple[float, ...]:
    if not isinstance(v, list):
        raise BadSampleError(f"{name!r} is {type(v).__name__}, not a list")
    if len(v) > MAX_STEPS:
        raise BadSampleError(f"{name!r} has {len(v)} steps (at most {MAX_STEPS})")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or not lo <= x <= hi:
            raise BadSampleError(f"{name!r} holds {x!r} (a number in [{lo:g}, {hi:g}] expected)")
        out.append(float(x))
    return tuple(out)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def parse_key(key: str) -> tuple[str, str, str]:
    """``gcs/<station>/<tracks|plans>/<id>`` -> (station, kind, id)."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "gcs" or parts[2] not in ("tracks", "plans"):
        raise BadSampleError("not a gcs/<station>/tracks/<id> or plans/<cluster> key")
    if not _STATION.fullmatch(parts[1]):
        raise BadSampleError(f"station name {parts[1][:80]!r} (letters, digits, '_', '.', '-', at most 64)")
    return parts[1], parts[2], parts[3]


def valid_vehicle_id(track: str) -> bool:
    m = _VEHICLE.fullmatch(track)
    return m is not None and 1 <= int(m.group(1)) <= 255 and str(int(m.group(1))) == m.group(1)


def valid_track_id(track: str) -> bool:
    return valid_vehicle_id(track) or _ICAO.fullmatch(track) is not None


def parse_payload(payload: bytes, encoding: str, max_bytes: int) -> dict[str, Any]:
    """The JSON object of a gcs payload; :class:`BadSampleError` naming the problem otherwise."""
    if encoding != ENCODING:
        if encoding.startswith("application/json;gcs/"):
            raise BadSampleError(f"encoding {encoding!r}: another schema version (this station reads {ENCODING!r})")
        raise BadSampleError(f"encoding {encoding[:80]!r}, not {ENCODING!r}")
    if len(payload) > max_bytes:
        raise BadSampleError(f"payload of {len(payload)} bytes (at most {max_bytes})")
    try:
        obj = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except RecursionError:
        raise BadSampleError("not JSON (nested too deep)") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadSampleError(f"not JSON ({str(exc)[:120]})") from None
    if not isinstance(obj, dict):
        raise BadSampleError(f"not a JSON object but {type(obj).__name__}")
    return obj


def parse_track(station: str, key: str, track_key: str, obj: dict[str, Any], timeout_s: float) -> SharedTrack | None:
    """A validated track sample; None for one that is ours to ignore (a relayed shared track)."""
    if obj.get("event") != "track":
        raise BadSampleError(f"event {str(obj.get('event'))[:40]!r} on a tracks key (a 'track' sample expected)")
    track = obj.get("track")
    if not isinstance(track, str):
        raise BadSampleError("no track id")
    if track != track_key:
        raise BadSampleError(f"track {track[:80]!r} does not match the key's {track_key!r}")
    if not valid_track_id(track):
        raise BadSampleError(f"track id {track!r} (sys:<1-255> or icao:<6 hex digits> expected)")
    if "station" in obj and obj["station"] != station:
        raise BadSampleError(f"station {str(obj['station'])[:80]!r} does not match the key's {station!r}")
    alt_kind = obj.get("alt_kind", AltitudeKind.MSL.value)
    if alt_kind not in (AltitudeKind.MSL.value, AltitudeKind.PRESSURE.value):
        raise BadSampleError(f"alt_kind {str(alt_kind)[:40]!r}")
    source = obj.get("source")
    if not isinstance(source, str):
        raise BadSampleError("no source")
    if source == Source.SHARED.value:
        return None  # another station's track relayed: taken from that station itself, never twice
    callsign = obj.get("callsign")
    if callsign is not None and (not isinstance(callsign, str) or len(callsign) > MAX_CALLSIGN):
        raise BadSampleError(f"callsign {str(callsign)[:40]!r}")
    ve = _num(obj, "vel_east_mps", -MAX_SPEED_MPS, MAX_SPEED_MPS)
    vn = _num(obj, "vel_north_mps", -MAX_SPEED_MPS, MAX_SPEED_MPS)
    if math.hypot(ve, vn) >= MAX_SPEED_MPS:
        raise BadSampleError(f"horizontal speed {math.hypot(ve, vn):.0f} m/s (at most {MAX_SPEED_MPS:g})")
    age = obj.get("age_s", 0.0)
    return SharedTrack(
        station=station, key=key, track=track, time_s=_num(obj, "time", 0.0, 1e11),
        age_s=_num({"age_s": age}, "age_s", -timeout_s, timeout_s),
        lat_deg=_num(obj, "lat_deg", -90.0, 90.0), lon_deg=_num(obj, "lon_deg", -180.0, 180.0),
        alt_m=_num(obj, "alt_m", -MAX_ALT_M, MAX_ALT_M), vel_east_mps=ve, vel_north_mps=vn,
        vs_mps=_num(obj, "vs_mps", -MAX_SPEED_MPS, MAX_SPEED_MPS), callsign=callsign,
        alt_kind=AltitudeKind(alt_kind))


def parse_plan(station: str, key: str, cluster_key: str, obj: dict[str, Any] | None, *,
               from_snapshot: bool = False) -> SharedPlan:
    """A validated plan (``obj`` None: the key was deleted)."""
    cluster = tuple(cluster_key.split("+"))
    if not all(valid_vehicle_id(t) for t in cluster):
        raise BadSampleError(f"cluster {cluster_key[:80]!r} (vehicle ids sys:<1-255> joined with '+' expected)")
    if obj is None:
        return SharedPlan(station, key, cluster, math.nan, "", math.nan, 0.0, None)
    if obj.get("event") != "plan":
        raise BadSampleError(f"event {str(obj.get('event'))[:40]!r} on a plans key (a 'plan' event expected)")
    if "station" in obj and obj["station"] != station:
        raise BadSampleError(f"station {str(obj['station'])[:80]!r} does not match the key's {station!r}")
    members = obj.get("cluster")
    if not isinstance(members, list) or tuple(members) != cluster:
        raise BadSampleError(f"cluster {str(members)[:80]} does not match the key's {cluster_key!r}")
    time_s = _num(obj, "time", 0.0, 1e11)
    step_s = _num(obj, "step_s", 0.0, MAX_STEP_S)
    if not step_s > 0:
        raise BadSampleError("'step_s' is 0")
    start_s = _num(obj, "start", time_s - MAX_START_OFFSET_S, time_s + MAX_START_OFFSET_S) if "start" in obj \
        else time_s
    plan_id = obj.get("plan_id", "")
    if not isinstance(plan_id, str) or len(plan_id) > 1000:
        raise BadSampleError(f"plan_id {str(plan_id)[:40]!r}")
    uavs = obj.get("uavs")
    if not isinstance(uavs, list):
        raise BadSampleError("'uavs' is not a list")
    out = []
    for u in uavs:
        if not isinstance(u, dict):
            raise BadSampleError("a uav is not an object")
        uid = u.get("id")
        if not isinstance(uid, str) or uid not in cluster:
            raise BadSampleError(f"uav {str(uid)[:40]!r} is not in the cluster")
        heading = _nums(u.get("heading_deg"), "heading_deg", -720.0, 720.0)
        speed = _nums(u.get("speed_mps"), "speed_mps", 0.0, MAX_SPEED_MPS)
        if len(heading) != len(speed):
            raise BadSampleError(f"uav {uid}: {len(heading)} headings, {len(speed)} speeds")
        out.append(UavIntent(uid, heading, speed))
    if len({u.track for u in out}) != len(out):
        raise BadSampleError("a uav is twice in the plan")
    return SharedPlan(station, key, cluster, time_s, plan_id, start_s, step_s, tuple(out), from_snapshot)


def _back(t: SharedTrack) -> tuple[float, float, float, float]:
    """The sample taken back to its last report's time (it is extrapolated ``age_s`` to its cycle):
    (time, lat, lon, alt).  Linear, on the local level, as the publisher extrapolated."""
    age = t.age_s
    if age == 0.0:
        return t.time_s, t.lat_deg, t.lon_deg, t.alt_m
    lat = t.lat_deg - math.degrees(t.vel_north_mps * age / EARTH_MEAN_RADIUS_M)
    coslat = max(math.cos(math.radians(t.lat_deg)), 1e-6)
    lon = t.lon_deg - math.degrees(t.vel_east_mps * age / (EARTH_MEAN_RADIUS_M * coslat))
    lon = (lon + 180.0) % 360.0 - 180.0
    return t.time_s - age, max(-90.0, min(90.0, lat)), lon, t.alt_m - t.vs_mps * age


# -- the subscriber ------------------------------------------------------------------------

class ZenohSubscriber(Consumer):
    """The other stations' tracks and plans, as reports for the monitor (see the module doc).

    A worker thread opens the session (retrying every ``retry_s`` while no router is
    reachable, counted as ``zenoh_open_failed``) and declares the two subscribers; ``stop``
    undeclares them and closes the session (in ``finally``).  ``timeout_s`` is the run's
    ``detection.track_timeout_s``; ``max_queue`` the samples waiting at most (the oldest is
    dropped); ``max_payload_bytes`` the largest payload read; ``max_stations`` the other
    stations taken at most (a sample of one more is counted and ignored).
    """

    def __init__(self, cfg: ZenohConfig, counters: Counters, *, timeout_s: float, max_queue: int = 10_000,
                 max_payload_bytes: int = 1 << 20, max_stations: int = 64, retry_s: float = 1.0,
                 snapshot_timeout_s: float = 3.0) -> None:
        self.cfg = cfg
        self.counters = counters
        self.station = cfg.station
        self.timeout_s = timeout_s
        self.max_queue = max_queue
        self.max_payload_bytes = max_payload_bytes
        self.max_stations = max_stations
        self.retry_s = retry_s
        self.snapshot_timeout_s = snapshot_timeout_s
        self._queue: deque[SharedTrack | SharedPlan] = deque()
        self._lock = threading.Lock()
        self._stations: set[str] = set()  # other stations seen (the callback's, under the lock)
        self._active: dict[tuple[str, str], _Active] = {}  # (station, cluster) -> plan flown (the loop's)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = threading.Event()  # set once both subscribers are declared
        self.received = 0  # samples accepted into the queue
        self.ignored = 0  # samples rightly ignored: our own station's, a relayed shared track, a track deleted
        self.dropped = 0  # accepted, then dropped from a full queue (the oldest)
        self.bad = 0  # counted as zenoh_bad_payload (also those found at drain: too far from the run's clock)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:  # already started (idempotent)
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._work, name="zenoh-subscriber", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None

    def on_cycle(self, view: CycleView) -> None:
        return None  # nothing to publish: the pipeline drains this before each cycle

    def _work(self) -> None:
        session: zenoh.Session | None = None
        while not self._stop.is_set():
            try:
                session = open_session(self.cfg)
                break
            except ZenohError as exc:
                self.counters.problem("zenoh_open_failed", f"{exc} (subscriber; retrying every {self.retry_s:g} s)")
                self._stop.wait(self.retry_s)
        if session is None:
            return
        subs: list[zenoh.Subscriber[None]] = []
        try:
            for key in (TRACKS_KEY, PLANS_KEY):
                subs.append(session.declare_subscriber(key, self._on_sample))
            self._load_snapshots(session)
            self.connected.set()
            self._stop.wait()
        except Exception as exc:  # zenoh.ZError: counted, the run goes on without shared tracks
            self.counters.problem("zenoh_subscribe_failed", f"Zenoh: subscribing to {TRACKS_KEY}, {PLANS_KEY}: {exc}")
        finally:
            try:
                for sub in subs:
                    sub.undeclare()
            finally:
                session.close()

    def _load_snapshots(self, session: zenoh.Session) -> None:
        """The plans the other stations are flying already: the ``plans`` of their snapshots
        (a plan is put once, when it is made; a station started later would not hear of it)."""
        try:
            replies = list(session.get(SNAPSHOT_KEY, timeout=self.snapshot_timeout_s))
        except Exception as exc:  # zenoh.ZError: counted, the live plans still come
            self.counters.problem("zenoh_subscribe_failed", f"Zenoh: querying {SNAPSHOT_KEY}: {exc}")
            return
        for reply in replies:
            if reply.ok is None:
                continue
            key = "?"
            try:
                key = str(reply.ok.key_expr)
                self.offer_snapshot(key, reply.ok.payload.to_bytes(), str(reply.ok.encoding))
            except Exception as exc:  # never raised: counted
                self._bad(key, f"{type(exc).__name__}: {exc}")

    def offer_snapshot(self, key: str, payload: bytes, encoding: str) -> int:
        """Queue the active plans of another station's snapshot (``gcs/<station>/snapshot``); how many."""
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "gcs" or parts[2] != "snapshot" or not _STATION.fullmatch(parts[1]):
            self._bad(key, "not a gcs/<station>/snapshot key")
            return 0
        station = parts[1]
        if station == self.station:
            return 0
        plans: list[SharedPlan] = []
        try:
            obj = parse_payload(payload, encoding, self.max_payload_bytes)
            if obj.get("schema") != SCHEMA_VERSION:
                raise BadSampleError(f"snapshot schema {str(obj.get('schema'))[:20]!r}, not {SCHEMA_VERSION}")
            if obj.get("station") != station:
                raise BadSampleError(f"snapshot of station {str(obj.get('station'))[:80]!r} on {station!r}'s key")
            items = obj.get("plans")
            if not isinstance(items, list):
                raise BadSampleError("snapshot 'plans' is not a list")
            for d in items:
                members = d.get("cluster") if isinstance(d, dict) else None
                if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
                    raise BadSampleError("a snapshot plan without a cluster")
                cluster = "+".join(members)
                plans.append(parse_plan(station, f"gcs/{station}/plans/{cluster}", cluster, d, from_snapshot=True))
        except BadSampleError as exc:
            self._bad(key, str(exc))
            return 0
        return sum(self._enqueue(station, key, p) for p in plans)

    # -- the Zenoh thread: validate and enqueue only ------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = "?"
        try:
            key = str(sample.key_expr)
            self.offer(key, sample.kind == zenoh.SampleKind.DELETE, sample.payload.to_bytes(), str(sample.encoding))
        except Exception as exc:  # never raised into Zenoh
            self._bad(key, f"{type(exc).__name__}: {exc}")

    def offer(self, key: str, delete: bool, payload: bytes, encoding: str) -> bool:
        """Validate one sample and queue it; False if it was ignored (a bad one is counted)."""
        try:
            station, kind, ident = parse_key(key)
            if station == self.station:
                return self._ignore()  # our own
            item: SharedTrack | SharedPlan | None
            obj: dict[str, Any] | None
            if kind == "tracks":
                if delete:
                    return self._ignore()  # the track is lost there: here it times out
                obj = parse_payload(payload, encoding, self.max_payload_bytes)
                item = parse_track(station, key, ident, obj, self.timeout_s)
                if item is None:
                    self.counters.count("zenoh_shared_relayed")
                    return self._ignore()
            else:
                obj = None if delete else parse_payload(payload, encoding, self.max_payload_bytes)
                item = parse_plan(station, key, ident, obj)
        except BadSampleError as exc:
            self._bad(key, str(exc))
            return False
        return self._enqueue(station, key, item)

    def _enqueue(self, station: str, key: str, item: SharedTrack | SharedPlan) -> bool:
        with self._lock:
            if station not in self._stations:
                if len(self._stations) >= self.max_stations:
                    self.bad += 1
                    self.counters.problem(BAD_PAYLOAD, f"Zenoh {key[:120]}: station {station!r} is one more than "
                                          f"the {self.max_stations} taken at most: ignored")
                    return False
                self._stations.add(station)
            if len(self._queue) >= self.max_queue:
                self._queue.popleft()
                self.dropped += 1
                self.counters.count(DROPPED)
            self._queue.append(item)
            self.received += 1
        return True

    def _ignore(self) -> bool:
        with self._lock:
            self.ignored += 1
        return False

    def _bad(self, key: str, problem: str) -> None:
        with self._lock:
            self.bad += 1
        self.counters.problem(BAD_PAYLOAD, f"Zenoh {key[:120]}: {problem}: ignored")

    # -- the run's loop -------------------------------------------------------------------
    def drain(self, now_s: float) -> list[Report]:
        """Everything received since the last call, as reports, on the run's clock ``now_s``; and the
        withdrawal (an empty intent) of every plan whose last step has ended by ``now_s``."""
        with self._lock:
            if not self._queue and not self._active:
                return []
            items = list(self._queue)
            self._queue.clear()
        out: list[Report] = []
        for item in items:
            if isinstance(item, SharedTrack):
                report = self._position(item, now_s)
                if report is not None:
                    out.append(report)
            else:
                self._plan(item, now_s, out)
        for k, act in [(k, a) for k, a in self._active.items() if a.end_s <= now_s]:
            del self._active[k]
            out.extend(self._withdraw(k[0], act, now_s))
        return out

    def _late(self, key: str, what: str, t_s: float, now_s: float) -> bool:
        if math.isfinite(now_s) and abs(t_s - now_s) > self.timeout_s:
            self._bad(key, f"{what} {t_s:.3f} is {t_s - now_s:+.1f} s from this station's clock {now_s:.3f} "
                      f"(more than detection.track_timeout_s = {self.timeout_s:g} s)")
            return True
        return False

    def _position(self, t: SharedTrack, now_s: float) -> PositionReport | None:
        time_s, lat, lon, alt = _back(t)
        if self._late(t.key, "time", t.time_s, now_s) or self._late(t.key, "report time", time_s, now_s):
            return None
        return PositionReport(shared_track_id(t.track, t.station), time_s, lat, lon, alt, t.vel_north_mps,
                              t.vel_east_mps, t.vs_mps, Source.SHARED, t.alt_kind, t.callsign)

    def _withdraw(self, station: str, act: _Active, now_s: float,
                  keep: frozenset[str] = frozenset()) -> list[IntentReport]:
        return [IntentReport(tid, now_s, station, act.plan_id, now_s, 0.0, (), ())
                for tid in act.members if tid not in keep]

    def _plan(self, p: SharedPlan, now_s: float, out: list[Report]) -> None:
        key = (p.station, "+".join(p.cluster))
        if p.uavs is None:  # deleted: whoever it planned flies no plan any more
            act = self._active.pop(key, None)
            gone = act or _Active(tuple(shared_track_id(t, p.station) for t in p.cluster), "", now_s)
            out.extend(self._withdraw(p.station, gone, now_s))
            return
        members = tuple(shared_track_id(u.track, p.station) for u in p.uavs)
        overlapping = [k for k, a in self._active.items()
                       if k == key or (k[0] == p.station and set(a.members) & set(members))]
        if p.from_snapshot:  # flying since before we started: may be old, but not from the future
            if overlapping or p.end_s <= now_s:
                return  # a live plan came first (it is newer), or it has been flown meanwhile
            if self._late(p.key, "plan time", max(p.time_s, now_s), now_s):
                return
        elif self._late(p.key, "plan time", p.time_s, now_s):
            return
        # a newer plan of that station sharing a vehicle supersedes the older (as the publisher's snapshot)
        for k in overlapping:
            out.extend(self._withdraw(p.station, self._active.pop(k), now_s, keep=frozenset(members)))
        if p.end_s <= now_s:  # already flown
            out.extend(IntentReport(tid, now_s, p.station, p.plan_id, p.start_s, p.step_s, (), ()) for tid in members)
            return
        self._active[key] = _Active(members, p.plan_id, p.end_s)
        out.extend(IntentReport(tid, now_s, p.station, p.plan_id, p.start_s, p.step_s, u.heading_deg, u.speed_mps)
                   for tid, u in zip(members, p.uavs, strict=True))


__all__ = ["BAD_PAYLOAD", "BadSampleError", "SharedPlan", "SharedTrack", "ZenohSubscriber", "parse_key",
           "parse_payload", "parse_plan", "parse_track"]
