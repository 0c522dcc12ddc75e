"""``gcs alerts``: follow a station's events over Zenoh, as another operator would.

Subscribes to ``gcs/<station>/events`` (every station when ``--station`` is not given) and
prints each event as it arrives: the daemon's own human lines (formatted by
:mod:`adapters.output`, the same code as :class:`~adapters.output.HumanSink`) or, with
``--json``, the JSON object exactly as received, one a line.  A malformed payload (bad
JSON, not an object, an unknown ``event``, missing or mistyped fields, another schema
version in the Zenoh encoding) is counted under
``zenoh_bad_payload`` with a message naming the key and the problem, and ignored.

It starts with the snapshot: once subscribed it queries ``gcs/<station>/snapshot`` (waiting
at most ``--snapshot-timeout`` s; no station answering is fine) and prints each answering
station's open conflicts first (the human lines of their ``conflict`` events, or with
``--json`` the snapshot object itself, one line), then the live events.  The snapshot stands
for everything up to its ``time``: a live event of that station whose ``time`` is not after
the snapshot's is not printed (it was already published before the snapshot was taken, so
the snapshot holds its effect); they are counted in ``AlertPrinter.skipped``.

The session is a Zenoh client with multicast scouting off, connected to the endpoints
named on the command line; it is closed in ``finally`` (a callback subscriber still
alive at exit hangs the interpreter).
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
from typing import Any, TextIO

import zenoh

from adapters.output import HumanSink, _describe
from adapters.zenoh_session import ENCODING, SCHEMA_VERSION, open_session
from gcs.config import ZenohConfig
from gcs.counters import Counters
from gcs.errors import GcsError
from gcs.events import SummaryEvent

_log = logging.getLogger("gcs.alerts")

BAD_PAYLOAD = "zenoh_bad_payload"

_STR = (str,)
_NUM = (int, float)
_OPT_STR = (str, type(None))
_OPT_NUM = (int, float, type(None))

# The fields each event kind must carry (gcs.events ... to_dict), with the types allowed.
_FIELDS: dict[str, dict[str, tuple[type, ...]]] = {
    "conflict": {"time": _NUM, "a": _STR, "b": _STR, "t_in_s": _NUM, "t_out_s": _NUM, "t_cpa_s": _NUM,
                 "d_cpa_m": _NUM, "confirmed": (bool,)},
    "conflict_cleared": {"time": _NUM, "a": _STR, "b": _STR, "reason": _STR},
    "track_new": {"time": _NUM, "track": _STR},
    "track_lost": {"time": _NUM, "track": _STR},
    "plan": {"time": _NUM, "cluster": (list,), "feasible": (bool,), "total_delay_m": _NUM,
             "min_separation_m": _OPT_NUM, "algorithm": _STR, "iterations_run": (int,),
             "intruders": (list,), "uavs": (list,), "step_s": _NUM},
    "command": {"time": _NUM, "vehicle": _STR, "action": _STR, "plan": _STR},
    "ack": {"time": _NUM, "vehicle": _STR, "command": _STR, "result": _STR},
    "release": {"time": _NUM, "vehicle": _STR, "plan": _STR, "mode": _STR, "reason": _STR},
    "alarm": {"time": _NUM, "vehicle": _OPT_STR, "reason": _STR, "detail": _STR},
    "summary": {"time": _OPT_NUM, "records": (int,), "reports": (int,), "cycles": (int,), "tracks": (int,),
                "active_conflicts": (int,), "counters": (dict,)},
}


class BadPayloadError(ValueError):
    """A payload that is not a gcs event."""


def parse_event(payload: bytes, encoding: str | None = None) -> dict[str, Any]:
    """The event object in ``payload``; raises :class:`BadPayloadError` naming the problem.

    ``encoding`` is the sample's Zenoh encoding: one naming a gcs schema (``;gcs/N``) other
    than ours is refused; one naming none (plain JSON, bytes) is read as schema 1.
    """
    return check_event(_json_object(payload, encoding, ""))


def check_event(obj: dict[str, Any]) -> dict[str, Any]:
    """``obj`` if it is a gcs event object (its kind's fields, with their types); :class:`BadPayloadError` otherwise."""
    kind = obj.get("event")
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise BadPayloadError(f"unknown event {kind!r}")
    for name, types in _FIELDS[kind].items():
        if name not in obj:
            raise BadPayloadError(f"{kind} event without {name!r}")
        value = obj[name]
        # bool is an int in Python: a number field must not be true/false.
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise BadPayloadError(f"{kind} event field {name!r} is {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise BadPayloadError(f"{kind} event field {name!r} is {value}")
    return obj


def human_text(ev: dict[str, Any]) -> str:
    """What :class:`~adapters.output.HumanSink` (no live table) prints for the event ``ev``."""
    if ev["event"] == "summary":
        counters = ev["counters"]
        if not all(isinstance(k, str) and isinstance(v, int) for k, v in counters.items()):
            raise BadPayloadError("summary event counters are not names and counts")
        summary = SummaryEvent(last_s=ev["time"], records=ev["records"], reports=ev["reports"],
                               cycles=ev["cycles"], tracks=ev["tracks"],
                               active_conflicts=ev["active_conflicts"], counters=tuple(counters.items()))
        buf = io.StringIO()
        HumanSink(buf, live_table=False)._summary(summary)
        return buf.getvalue()
    try:
        return _describe(ev) + "\n"
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BadPayloadError(f"{ev['event']} event cannot be shown ({type(exc).__name__}: {exc})") from None


def events_key(station: str | None) -> str:
    """The key expression of one station's events, or of every station's (``None``)."""
    return f"gcs/{station or '*'}/events"


def snapshot_key(station: str | None) -> str:
    """The key expression of one station's snapshot queryable, or of every station's (``None``)."""
    return f"gcs/{station or '*'}/snapshot"


def _json_object(payload: bytes, encoding: str | None, what: str) -> dict[str, Any]:
    """The JSON object in ``payload`` of our schema's encoding; :class:`BadPayloadError` otherwise."""
    if encoding is not None and ";gcs/" in encoding and encoding != ENCODING:
        raise BadPayloadError(f"encoding {encoding!r}, not {ENCODING!r} (another schema version)")
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadPayloadError(f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise BadPayloadError(f"{what}not a JSON object but {type(obj).__name__}")
    return obj


def parse_snapshot(payload: bytes, encoding: str | None = None) -> dict[str, Any]:
    """The snapshot object in ``payload`` (its conflicts checked as conflict events); raises
    :class:`BadPayloadError` naming the problem."""
    obj = _json_object(payload, encoding, "snapshot is ")
    if obj.get("schema") != SCHEMA_VERSION:
        raise BadPayloadError(f"snapshot schema {obj.get('schema')!r}, not {SCHEMA_VERSION}")
    if not isinstance(obj.get("station"), str):
        raise BadPayloadError("snapshot without a station name")
    t = obj.get("time")
    if t is not None and (not isinstance(t, _NUM) or isinstance(t, bool) or not math.isfinite(t)):
        raise BadPayloadError(f"snapshot time is {t!r}")
    for name in ("tracks", "conflicts", "plans", "commanded"):
        if not isinstance(obj.get(name), list):
            raise BadPayloadError(f"snapshot field {name!r} is not a list")
    for c in obj["conflicts"]:
        ev = parse_event(json.dumps(c).encode())
        if ev["event"] != "conflict":
            raise BadPayloadError(f"snapshot conflict is a {ev['event']} event")
    return obj


def _tagged(tag: str, text: str) -> str:
    """``text`` with every line starting ``tag`` (a summary is several lines)."""
    return "".join(tag + line for line in text.splitlines(keepends=True)) if tag else text


class AlertPrinter:
    """Turns received payloads into output lines; counts and drops the malformed ones.

    ``snapshot_time`` holds, per station, the time of the snapshot printed: a later live
    event of that station at or before it is not printed again (counted in ``skipped``).
    """

    def __init__(self, out: TextIO, as_json: bool, counters: Counters, name_stations: bool = False) -> None:
        self.out = out
        self.as_json = as_json
        self.counters = counters
        self.name_stations = name_stations  # human lines start "[station] " (following every station)
        self.snapshot_time: dict[str, float] = {}
        self.skipped = 0

    def on_snapshot(self, key: str, payload: bytes, encoding: str | None = None) -> bool:
        """Print one station's snapshot (its open conflicts); False (counted) when malformed."""
        try:
            snap = parse_snapshot(payload, encoding)
            if self.as_json:
                text = payload.decode("utf-8").strip() + "\n"
            else:
                tag = f"[{snap['station']}] " if self.name_stations else ""
                text = "".join(_tagged(tag, human_text(c)) for c in snap["conflicts"])
        except BadPayloadError as exc:
            self.counters.problem(BAD_PAYLOAD, f"bad snapshot from Zenoh key {key}: {exc}")
            return False
        if snap["time"] is not None:
            self.snapshot_time[snap["station"]] = float(snap["time"])
        self.out.write(text)
        self.out.flush()
        return True

    def on_payload(self, key: str, payload: bytes, encoding: str | None = None) -> bool:
        """Print one payload received on ``key``; False (counted, logged) when it is malformed."""
        try:
            ev = parse_event(payload, encoding)
            parts = key.split("/")
            before = self.snapshot_time.get(parts[1]) if len(parts) > 2 else None
            if before is not None and ev["time"] is not None and ev["time"] <= before:
                self.skipped += 1  # the snapshot printed already holds it
                return True
            tag = f"[{parts[1]}] " if self.name_stations and len(parts) > 2 else ""
            text = payload.decode("utf-8").strip() + "\n" if self.as_json else _tagged(tag, human_text(ev))
        except BadPayloadError as exc:
            self.counters.problem(BAD_PAYLOAD, f"bad payload on Zenoh key {key}: {exc}")
            return False
        self.out.write(text)
        self.out.flush()
        return True


def add_alerts_parser(sub: Any) -> argparse.ArgumentParser:
    """The ``alerts`` subcommand on the subparsers ``sub``; ``run_alerts`` runs it."""
    p: argparse.ArgumentParser = sub.add_parser(
        "alerts", help="follow a station's alerts over Zenoh (another operator's view)",
        description="Print a station's events as they happen, from gcs/<station>/events over Zenoh.")
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh endpoint of a router, e.g. tcp/HOST:7447 (repeatable)")
    p.add_argument("--station", default=None, help="the station to follow (default: every station, each human "
                   "line starting with [station])")
    p.add_argument("--json", action="store_true", help="JSON lines, exactly the objects received")
    p.add_argument("--snapshot-timeout", type=float, default=3.0, metavar="S",
                   help="wait at most S s for the stations' snapshots at start (default 3)")
    p.add_argument("--log-level", default=os.environ.get("GCS_LOG_LEVEL", "INFO"), choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="stderr log level (default INFO)")
    p.set_defaults(func=run_alerts)
    return p


def run_alerts(args: argparse.Namespace, out: TextIO = sys.stdout, stop: threading.Event | None = None,
               counters: Counters | None = None) -> int:
    """Print events until ``stop`` is set (or Ctrl-C); 0 on a clean stop."""
    stop = stop or threading.Event()
    counters = counters if counters is not None else Counters()
    printer = AlertPrinter(out, bool(args.json), counters, name_stations=args.station is None)
    cfg = ZenohConfig(enabled=True, mode="client", connect=tuple(args.connect))
    inbox: queue.Queue[tuple[str, bytes, str]] = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:  # on a Zenoh thread: hand over only
        inbox.put((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))

    key = events_key(args.station)
    session = open_session(cfg)
    try:
        subscriber = session.declare_subscriber(key, on_sample)
        try:
            _log.info("following %s via %s", key, ", ".join(args.connect))
            fetch_snapshots(session, snapshot_key(args.station), float(args.snapshot_timeout), printer)
            while not stop.is_set():
                try:
                    got_key, payload, encoding = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                printer.on_payload(got_key, payload, encoding)
        except KeyboardInterrupt:
            pass
        finally:
            subscriber.undeclare()
    finally:
        session.close()
    return 0


def fetch_snapshots(session: zenoh.Session, key: str, timeout_s: float, printer: AlertPrinter) -> int:
    """Query ``key`` and print every snapshot answered within ``timeout_s``; how many were printed."""
    printed = 0
    try:
        for reply in session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                sample = reply.ok
                printed += printer.on_snapshot(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding))
            elif reply.err is not None:
                _log.warning("snapshot query %s: error reply %s", key, reply.err.payload.to_string())
    except Exception as exc:  # zenoh.ZError: following the live events still makes sense
        _log.warning("snapshot query %s failed: %s", key, exc)
    if not printed:
        _log.info("no snapshot from %s: following the live events only", key)
    return printed


def main(argv: list[str] | None = None) -> int:
    """``python -m adapters.alerts --connect tcp/HOST:7447 ...``: stops on Ctrl-C or SIGTERM."""
    parser = argparse.ArgumentParser(prog="gcs")
    add_alerts_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["alerts", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda _sig, _frame: stop.set())
    try:
        return run_alerts(args, stop=stop)
    except GcsError as exc:
        _log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
