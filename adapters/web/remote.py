"""``gcs view``: the browser view of another station, from its Zenoh keys (``docs/view.md``).

:class:`ZenohViewFeed` subscribes to ``gcs/<station>/events``, ``tracks/*`` and ``health``,
starts from the station's snapshot (``gcs/<station>/snapshot``), and feeds the same
:class:`~adapters.web.model.ViewModel` a local view uses: each ``health`` sample closes a
cycle and makes a frame.  Zenoh's callbacks only hand the samples over; a worker thread
checks and applies them.  A payload that is not a valid gcs object is counted as
``zenoh_bad_payload`` with the key and the problem, and ignored.  Events are never dropped;
track and health samples wait in a bounded queue that drops the oldest
(``view_state_dropped``).  The session is a Zenoh client (multicast scouting off) that
reconnects by itself across router restarts, and is closed in ``finally``.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from types import TracebackType
from typing import Any

import zenoh

from adapters.alerts import BAD_PAYLOAD, BadPayloadError, check_event, parse_event
from adapters.web.model import ViewModel
from adapters.web.server import ViewServer
from adapters.zenoh_session import open_session
from adapters.zenoh_sub import BadSampleError, parse_payload, parse_track
from gcs.config import ZenohConfig
from gcs.counters import Counters
from gcs.errors import GcsError

_log = logging.getLogger("gcs.view")

MAX_PAYLOAD_BYTES = 4_000_000  # a snapshot of many tracks is large; anything bigger is not ours


def _check_health(obj: dict[str, Any]) -> None:
    t = obj.get("time")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise BadSampleError("health without a finite 'time'")
    station = obj.get("station")
    if not isinstance(station, dict) or not isinstance(station.get("name"), str):
        raise BadSampleError("health without a 'station' object (a station older than this view?)")
    origin = station.get("origin")
    if origin is not None and not (isinstance(origin, dict) and all(
            isinstance(origin.get(k), int | float) and not isinstance(origin.get(k), bool)
            for k in ("lat_deg", "lon_deg", "alt_m"))):
        raise BadSampleError("health 'station.origin' is not {lat_deg, lon_deg, alt_m}")
    vehicles = obj.get("vehicles")
    if not isinstance(vehicles, list) or not all(
            isinstance(v, dict) and isinstance(v.get("id"), str) and isinstance(v.get("mode"), str)
            for v in vehicles):
        raise BadSampleError("health 'vehicles' is not a list of {id, mode, ...}")


def _check_track_xy(obj: dict[str, Any]) -> None:
    for k in ("east_m", "north_m"):
        v = obj.get(k)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or abs(v) > 2e7:
            raise BadSampleError(f"track sample field {k!r} is {str(v)[:40]}")


class ZenohViewFeed:
    """Another station's picture from Zenoh (see the module docstring); a context manager."""

    def __init__(self, cfg: ZenohConfig, station: str, model: ViewModel, server: ViewServer, counters: Counters,
                 *, snapshot_timeout_s: float = 3.0, max_state: int = 100_000, timeout_s: float = 30.0) -> None:
        self.cfg, self.station, self.model, self.server, self.counters = cfg, station, model, server, counters
        self.prefix = f"gcs/{station}"
        self.snapshot_timeout_s = snapshot_timeout_s
        self.timeout_s = timeout_s
        self._inbox: deque[tuple[str, bytes, str]] = deque()  # in arrival order: one subscriber keeps it
        self._inbox_state = 0  # track and health samples in the inbox
        self.max_state = max_state
        self._held: list[dict[str, Any]] = []  # events not yet applied: they go in with the health of their cycle
        self._cond = threading.Condition()
        self._stopping = False
        self._session: zenoh.Session | None = None
        self._subscribers: list[Any] = []
        self._thread: threading.Thread | None = None
        self._snapshot_time: float | None = None
        self.frames = 0
        self.bad = 0
        self.state_dropped = 0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> ZenohViewFeed:
        session = open_session(self.cfg)
        self._session = session
        try:
            # One subscriber for every key: its callbacks come one at a time, in the order the station
            # published (an event of a cycle before that cycle's health), which the frames rely on.
            self._subscribers.append(session.declare_subscriber(f"{self.prefix}/**", self._on_sample))
            _log.info("view: following %s via %s", self.prefix, ", ".join(self.cfg.connect))
            self._load_snapshot(session)
        except BaseException:
            self.stop()
            raise
        self._thread = threading.Thread(target=self._work, name="view-zenoh", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        session, self._session = self._session, None
        try:
            for sub in self._subscribers:
                try:
                    sub.undeclare()
                except Exception as exc:  # zenoh.ZError: a session already closing
                    _log.debug("view: undeclaring a subscriber: %s", exc)
        finally:
            self._subscribers = []
            if session is not None:
                session.close()

    def __enter__(self) -> ZenohViewFeed:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # -- Zenoh's threads: hand over only ----------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return  # a deleted key (a track lost, a conflict cleared): its event says the same
        key = str(sample.key_expr)
        tail = key[len(self.prefix) + 1:]
        if tail != "events" and tail != "health" and not tail.startswith("tracks/"):
            return  # conflicts/ and plans/ repeat the events
        item = (key, sample.payload.to_bytes(), str(sample.encoding))
        with self._cond:
            if tail != "events":
                if self._inbox_state >= self.max_state:  # drop the oldest state sample, never an event
                    oldest = next(x for x in self._inbox if not x[0].endswith("/events"))
                    self._inbox.remove(oldest)
                    self._inbox_state -= 1
                    self.state_dropped += 1
                    self.counters.count("view_state_dropped")
                self._inbox_state += 1
            self._inbox.append(item)
            self._cond.notify()

    # -- the worker -----------------------------------------------------------------------
    def _bad(self, key: str, problem: str) -> None:
        self.bad += 1
        self.counters.problem(BAD_PAYLOAD, f"view: {key[:120]}: {problem}")

    def _load_snapshot(self, session: zenoh.Session) -> None:
        key = f"{self.prefix}/snapshot"
        got = False
        try:
            for reply in session.get(key, timeout=self.snapshot_timeout_s):
                if reply.ok is None:
                    continue
                s = reply.ok
                try:
                    snap = parse_payload(s.payload.to_bytes(), str(s.encoding), MAX_PAYLOAD_BYTES)
                    self._apply_snapshot(snap)
                    got = True
                except (BadSampleError, BadPayloadError, KeyError, TypeError, ValueError) as exc:
                    self._bad(str(s.key_expr), f"snapshot: {exc}")
        except Exception as exc:  # zenoh.ZError: the live samples still make a picture
            _log.warning("view: snapshot query %s failed: %s", key, exc)
        if not got:
            _log.info("view: no snapshot from %s: starting from the live samples", key)

    def _apply_snapshot(self, snap: dict[str, Any]) -> None:
        t = snap.get("time")
        if t is None:
            return  # the station has not run a cycle yet
        m = self.model
        for d in [*snap.get("conflicts", []), *snap.get("plans", [])]:
            if not isinstance(d, dict):
                raise BadPayloadError(f"a {type(d).__name__} among the snapshot's conflicts or plans")
            m.on_event(check_event(d))
        for d in snap.get("tracks", []):
            tid = d.get("track") if isinstance(d, dict) else None
            if isinstance(tid, str) and parse_track(self.station, f"{self.prefix}/tracks/{tid}", tid, d,
                                                    self.timeout_s) is not None:
                _check_track_xy(d)
                m.on_track(d)
        commanded = [v for v in snap.get("commanded", []) if isinstance(v, str)]
        self._snapshot_time = float(t)
        frame = m.on_health({"event": "health", "time": float(t), "station": {"name": self.station},
                             "vehicles": [{"id": v, "mode": "?", "in_fleet": True, "commanded": True}
                                          for v in commanded]})
        self.server.publish(frame)
        self.frames += 1

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._inbox and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                items = list(self._inbox)
                self._inbox.clear()
                self._inbox_state = 0
            for key, payload, encoding in items:
                if key.endswith("/events"):
                    self._take_event(key, payload, encoding)
                else:
                    self._apply_state(key, payload, encoding)

    def _take_event(self, key: str, payload: bytes, encoding: str) -> None:
        try:
            d = parse_event(payload, encoding)
        except BadPayloadError as exc:
            self._bad(key, str(exc))
            return
        if self._snapshot_time is not None and isinstance(d.get("time"), int | float) \
                and d["time"] <= self._snapshot_time:
            return  # in the snapshot already
        self._held.append(d)

    def _apply_events(self, upto_s: float) -> None:
        """Apply the held events of the cycles up to ``upto_s`` (those of a later cycle wait for it)."""
        keep = []
        for d in self._held:
            t = d.get("time")
            if isinstance(t, int | float) and t > upto_s:
                keep.append(d)
                continue
            try:
                self.model.on_event(d)
            except (KeyError, TypeError, ValueError) as exc:
                self._bad(f"{self.prefix}/events", f"{d.get('event')} event: {exc}")
        self._held = keep

    def _apply_state(self, key: str, payload: bytes, encoding: str) -> None:
        try:
            obj = parse_payload(payload, encoding, MAX_PAYLOAD_BYTES)
            if key.endswith("/health"):
                _check_health(obj)
                if self._snapshot_time is not None and obj["time"] <= self._snapshot_time:
                    return
                self._apply_events(float(obj["time"]))
                frame = self.model.on_health(obj)
                self.server.publish(frame)
                self.frames += 1
                return
            tid = key.rsplit("/", 1)[1]
            if parse_track(self.station, key, tid, obj, self.timeout_s) is None:
                return
            _check_track_xy(obj)
            self.model.on_track(obj)
        except BadSampleError as exc:
            self._bad(key, str(exc))
        except (KeyError, TypeError, ValueError) as exc:
            self._bad(key, f"not a gcs object: {exc}")


def discover_station(cfg: ZenohConfig, timeout_s: float = 3.0) -> list[str]:
    """The stations answering ``gcs/*/snapshot`` through ``cfg``'s router, sorted."""
    session = open_session(cfg)
    try:
        names = set()
        for reply in session.get("gcs/*/snapshot", timeout=timeout_s):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) == 3:
                    names.add(parts[1])
        return sorted(names)
    finally:
        session.close()


def run_view(args: Any, stop: threading.Event) -> int:
    """``gcs view``: serve another station's view until ``stop`` is set."""
    from adapters.cli import resolve_config
    from adapters.web.model import ViewOptions

    config = resolve_config(args)
    cfg = ZenohConfig(enabled=True, mode="client", connect=tuple(args.connect),
                      config_file=config.zenoh.config_file)
    station = args.station
    if station is None:
        found = discover_station(cfg, float(args.snapshot_timeout))
        if len(found) != 1:
            raise GcsError("gcs view", "no station answered gcs/*/snapshot: name one with --station" if not found
                           else f"several stations answer ({', '.join(found)}): pick one with --station")
        station = found[0]
    v = config.view
    counters = Counters()
    model = ViewModel("remote", station, ViewOptions(v.range_rings_m, v.tile_url, v.trail_s))
    with ViewServer(v.http or "127.0.0.1:8080", token=v.token, tile_url=v.tile_url, history_mb=v.history_mb,
                    counters=counters) as server, \
            ZenohViewFeed(cfg, station, model, server, counters, snapshot_timeout_s=float(args.snapshot_timeout)):
        _log.info("view of station %s at %s (Ctrl-C to stop)", station, server.url)
        stop.wait()
    if counters.total():
        _log.info("view counters: %s", ", ".join(f"{k}={v}" for k, v in counters.as_dict().items()))
    return 0
