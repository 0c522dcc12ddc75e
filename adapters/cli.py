"""The ``gcs`` command line: replay, run, demo, router, alerts, view (and resolve).

Logs go to stderr; events go to stdout (one JSON object per line with ``--json``,
otherwise lines and a live table for a person).  Configuration is resolved from the
``--config`` TOML file, then ``GCS_<SECTION>_<KEY>`` environment variables, then
``--set section.key=value`` flags.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gcs.config import Config, describe, load_config
from gcs.counters import Counters
from gcs.errors import ConfigError, GcsError

if TYPE_CHECKING:
    from adapters.output import EventConsumer

_log = logging.getLogger("gcs")

def _speed(text: str) -> float | None:
    if text == "max":
        return None
    try:
        value = float(text.lower().removeprefix("x").removesuffix("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed: expected a number or 'max', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"--speed: must be > 0, got {text!r}")
    return value


def _time_scale(text: str) -> float:
    value = _speed(text)
    if value is None:
        raise argparse.ArgumentTypeError("--time-scale: expected a number > 0")
    return value


def _common(p: argparse.ArgumentParser, config: bool = True) -> None:
    if config:
        p.add_argument("--config", metavar="FILE", help="TOML configuration file")
        p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                       help="override one configuration key (repeatable); applied after file and environment")
        p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    p.add_argument("--json", action="store_true", help="one JSON object per line on stdout")
    p.add_argument("--http", metavar="HOST:PORT", default=None,
                   help="serve the live view in a browser on HOST:PORT, e.g. 127.0.0.1:8080 (docs/view.md); "
                   "a replay's view stays up after the end until Ctrl-C")
    p.add_argument("--quiet-tracks", action="store_true", help="human output: hide track appear/lose lines")
    p.add_argument("--log-level", default=os.environ.get("GCS_LOG_LEVEL", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level (default INFO)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gcs", description="Ground-station conflict detection and resolution "
                                     "for UAV fleets, on live MAVLink links or tlog replays.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("replay", help="replay a .tlog on its own clock",
                       description="Replay a .tlog (8-byte big-endian µs timestamp before each MAVLink packet); "
                       "the log clock drives detection, so the events are the same at any speed.")
    p.add_argument("log", metavar="LOG", help="the .tlog file")
    p.add_argument("--speed", type=_speed, default=None, metavar="N|max",
                   help="replay at N times real time, or 'max' (default) as fast as possible")
    p.add_argument("--record", metavar="OUT.tlog", help="re-record every packet read to OUT.tlog")
    shared = p.add_mutually_exclusive_group()
    shared.add_argument("--shared", metavar="FILE", help="play back the shared input (the other stations' tracks and "
                        "plans) recorded in FILE; default: LOG.shared.jsonl if it exists (docs/zenoh.md)")
    shared.add_argument("--no-shared", action="store_true", help="do not play back LOG.shared.jsonl")
    _common(p)

    p = sub.add_parser("run", help="watch live MAVLink links",
                       description="Connect to one or more MAVLink links and run detection every cycle on the "
                       "wall clock.  Stop with Ctrl-C or SIGTERM; SIGHUP re-opens --record (log rotation).")
    p.add_argument("--connect", metavar="URL", action="append", required=True,
                   help="connection string: udpin:HOST:PORT (or udp:), udpout:HOST:PORT, tcp:HOST:PORT, "
                   "tcpin:HOST:PORT, serial:/dev/ttyX:BAUD or /dev/ttyX:BAUD (repeatable; each link is read "
                   "on its own thread)")
    p.add_argument("--record", metavar="OUT.tlog", help="record every packet received and sent to OUT.tlog")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--time-scale", type=_time_scale, default=1.0, metavar="N",
                   help="the daemon's clock runs N times real time, to follow a simulator run at N x "
                   "(ArduPilot SITL --speedup N); default 1")
    _common(p)

    p = sub.add_parser("demo", help="the closed loop: four simulated copters kept apart (--replay: the replay demo)",
                       description="Start the bundled simulator (the seed's Table 1 scaled to copters: 1:30, half "
                       "speed, AUTO missions that meet in the middle) as its own process on loopback, run the "
                       "daemon against it with the closed loop on, print alerts, plans, commands and releases, "
                       "stop once all four have arrived and been handed back, and draw a PNG (tracks flown "
                       "with the planned legs; pairwise distance against the separation).  With --replay: "
                       "replay the bundled seed4.tlog (Table 1 at full scale) and show its alerts and plans.")
    p.add_argument("--replay", action="store_true", help="replay the bundled seed4.tlog instead (advisory plans)")
    p.add_argument("--speed", type=_speed, default=None, metavar="N|max",
                   help="--replay: replay speed (default max); try --speed 60 on a terminal for the live table")
    p.add_argument("--time-scale", type=_time_scale, default=4.0, metavar="N",
                   help="closed loop: the simulator and the daemon run at N x real time (default 4)")
    p.add_argument("--plot", metavar="PATH", default="gcs-demo.png",
                   help="closed loop: where to write the figure (default gcs-demo.png; '' for none)")
    p.add_argument("--timeout-s", type=float, default=110.0,
                   help="closed loop: give up after this much wall time (default 110)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="override a key of the bundled demo configuration (closed loop, or --replay)")
    p.add_argument("--http-wait-s", type=float, default=30.0, metavar="S",
                   help="closed loop with --http: wait up to S s for a browser to open the view before the "
                   "simulator starts (default 30; 0: start at once)")
    _common(p, config=False)

    p = sub.add_parser("router", help="run a Zenoh router in this process (for `[zenoh]` publishing)",
                       description="Run a Zenoh router (zenoh-python in router mode) until Ctrl-C or SIGTERM. "
                       "Multicast scouting is off unless --config turns it on; see docs/zenoh.md.")
    p.add_argument("--listen", metavar="LOCATOR", action="append", default=None,
                   help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447 unless --config sets it)")
    p.add_argument("--config", metavar="ZENOH.json5", default="", help="Zenoh JSON5 configuration (TLS, ACL, ...)")
    p.add_argument("--log-level", default=os.environ.get("GCS_LOG_LEVEL", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level (default INFO)")

    from adapters.alerts import add_alerts_parser

    add_alerts_parser(sub)
    _add_view_parser(sub)

    try:
        from adapters.resolve_cli import add_resolve_parser
    except ImportError:  # resolver not installed in this build
        pass
    else:
        add_resolve_parser(sub)
    return parser


def _add_view_parser(sub: Any) -> None:
    p = sub.add_parser("view", help="serve another station's live view in a browser, from its Zenoh feeds",
                       description="Follow a station over Zenoh (its events, tracks and health, starting from its "
                       "snapshot) and serve the same browser view as `gcs run --http` (docs/view.md).")
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh endpoint of a router, e.g. tcp/HOST:7447 (repeatable)")
    p.add_argument("--station", default=None, help="the station to show (default: the only one answering)")
    p.add_argument("--http", metavar="HOST:PORT", default=None,
                   help="where to serve the view (default [view] http, else 127.0.0.1:8080)")
    p.add_argument("--snapshot-timeout", type=float, default=3.0, metavar="S",
                   help="wait at most S s for the station's snapshot at start (default 3)")
    p.add_argument("--config", metavar="FILE", help="TOML configuration file ([view] and [zenoh] config_file)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="override a configuration key (repeatable), e.g. view.token=...")
    p.add_argument("--log-level", default=os.environ.get("GCS_LOG_LEVEL", "INFO"),
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level (default INFO)")


def resolve_config(args: argparse.Namespace, base_text: str | None = None) -> Config:
    text = base_text
    source = "config file"
    if getattr(args, "config", None):
        path = Path(args.config)
        source = f"config file {path}"
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError("--config", f"cannot read {path}: {exc.strerror or exc}", "command line") from None
    return load_config(text, os.environ, [*getattr(args, "set", []), *_http_override(args)], source=source)


def _http_override(args: argparse.Namespace) -> list[str]:
    http = getattr(args, "http", None)
    return [] if http is None else [f"view.http={http}"]


def _view(config: Config, counters: Counters, mode: str) -> tuple[Any, Any] | None:
    """The browser view's server and the consumer that feeds it (``[view] http``), or None."""
    if not config.view.http:
        return None
    from adapters.web.feed import ViewFeed
    from adapters.web.model import ViewModel, ViewOptions
    from adapters.web.server import ViewServer

    v = config.view
    server = ViewServer(v.http, token=v.token, tile_url=v.tile_url, history_mb=v.history_mb, counters=counters)
    model = ViewModel(mode, config.zenoh.station, ViewOptions(v.range_rings_m, v.tile_url, v.trail_s))
    return server, ViewFeed(model, server, config, counters, station=config.zenoh.station, block=mode == "replay")


def _shared_input(args: argparse.Namespace) -> Path | None:
    """``gcs replay``: the shared input to play back (``--shared FILE``, else ``LOG.shared.jsonl``
    if it exists, none with ``--no-shared``)."""
    from adapters.shared_record import sidecar_path

    if args.command != "replay" or args.no_shared:
        return None
    if args.shared:
        path = Path(args.shared)
        if not path.is_file():
            raise GcsError("--shared", f"no shared input file {path}")
        return path
    path = sidecar_path(args.log)
    return path if path.is_file() else None


def _consumers(args: argparse.Namespace, config: Config | None = None,
               counters: Counters | None = None, *, subscribe: bool = True) -> list[EventConsumer]:
    from adapters.output import HumanSink, JsonLinesSink

    out: list[EventConsumer] = ([JsonLinesSink(sys.stdout)] if args.json
                                else [HumanSink(sys.stdout, quiet_tracks=args.quiet_tracks)])
    if config is not None and counters is not None and config.zenoh.enabled:
        from adapters.zenoh_pub import ZenohPublisher

        out.append(ZenohPublisher(config.zenoh, counters, site=config))
        if config.zenoh.share_tracks and subscribe:  # the other stations' tracks and plans (drained by the pipeline)
            from adapters.zenoh_sub import ZenohSubscriber

            out.append(ZenohSubscriber(config.zenoh, counters, timeout_s=config.detection.track_timeout_s))
    return out


def _stop_on_signals(reopen: threading.Event | None = None) -> threading.Event:
    """SIGINT and SIGTERM stop the run cleanly (the summary, every vehicle handed back); the
    returned event is set.  SIGHUP is log rotation: it sets ``reopen``, and the run re-opens its
    ``--record`` between two packets (or logs that there is none); with no ``reopen`` (the
    closed-loop demo) it is logged and ignored.  No signal loses a packet of the record."""
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        _log.info("signal %d: stopping", signum)
        stop.set()

    def hangup(signum: int, frame: Any) -> None:
        if reopen is None:
            _log.info("SIGHUP: nothing to re-open; ignored")
        else:
            reopen.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, hangup)
    return stop


def _run(args: argparse.Namespace) -> int:
    if args.command == "resolve":
        from adapters.resolve_cli import run_resolve

        return run_resolve(args)
    if args.command == "alerts":
        from adapters.alerts import run_alerts

        return run_alerts(args, stop=_stop_on_signals())
    if args.command == "view":
        from adapters.web.remote import run_view

        return run_view(args, stop=_stop_on_signals())
    if args.command == "router":
        from adapters.router import DEFAULT_LISTEN, run_router

        listen = args.listen if args.listen is not None else ([] if args.config else [DEFAULT_LISTEN])
        return run_router(listen, args.config)
    # Before the heavy imports: a signal at start-up is handled like any other (TERM: a clean stop at once).
    closed_loop_demo = args.command == "demo" and not args.replay
    reopen = None if closed_loop_demo else threading.Event()
    stop = _stop_on_signals(reopen)
    from adapters import runner

    if closed_loop_demo:
        from adapters.demo_run import demo_config, run_demo

        config = demo_config([*args.set, *_http_override(args)])
        counters = Counters()
        view = _view(config, counters, "live")
        with ExitStack() as stack:
            extra = []
            if view is not None:
                stack.enter_context(view[0])
                extra.append(view[1])
                _wait_for_browser(view[0], args.http_wait_s, stop)
            # The demo ends itself (all handed back) by setting its own stop; a signal ends it and the view.
            run_stop = threading.Event()

            def relay() -> None:
                stop.wait()
                run_stop.set()

            threading.Thread(target=relay, name="demo-stop", daemon=True).start()
            code = run_demo([*_consumers(args), *extra], counters, run_stop, config, time_scale=args.time_scale,
                            plot_path=args.plot or None, timeout_s=args.timeout_s)
            if view is not None:
                _linger(view, stop, "the demo is over")
        return code
    if args.command == "demo":  # the replay demo
        from adapters.demo import SEED4_CONFIG, SEED4_TLOG

        config = load_config(SEED4_CONFIG.read_text(), {}, [*args.set, *_http_override(args)],
                             source="bundled demo config")
        log_path: str | Path = SEED4_TLOG
    else:
        config = resolve_config(args)
        if args.print_config:
            sys.stdout.write(describe(config))
            return 0
    counters = Counters()
    shared = _shared_input(args)  # played back: the other stations' reports come from it, not from Zenoh
    if shared is not None:
        _log.info("playing back the shared input recorded in %s (no Zenoh subscriber for shared tracks)", shared)
    consumers = _consumers(args, config, counters, subscribe=shared is None)
    view = _view(config, counters, "replay" if args.command in ("replay", "demo") else "live")
    with ExitStack() as stack:
        if view is not None:
            stack.enter_context(view[0])
            consumers.append(view[1])
        if args.command in ("replay", "demo"):
            if args.command == "replay":
                log_path = args.log
            runner.replay(log_path, config, counters, consumers, speed=args.speed,
                          record=getattr(args, "record", None), stop=stop, reopen=reopen, shared=shared)
            if view is not None:
                _linger(view, stop, "the replay is over")
        else:
            runner.run_live(args.connect, config, counters, consumers, record=args.record,
                            duration_s=args.duration_s, stop=stop, time_scale=args.time_scale, reopen=reopen)
    if counters.total():
        _log.info("input counters: %s", ", ".join(f"{k}={v}" for k, v in counters.as_dict().items()))
    return 0


def _wait_for_browser(server: Any, wait_s: float, stop: threading.Event) -> None:
    """The closed-loop demo with a view: give a person ``wait_s`` to open the page before it starts."""
    if wait_s <= 0:
        return
    _log.info("open %s : the demo starts when a browser connects (or in %g s)", server.url, wait_s)
    deadline = time.monotonic() + wait_s
    while server.clients == 0 and not stop.is_set() and time.monotonic() < deadline:
        stop.wait(0.2)


def _linger(view: tuple[Any, Any], stop: threading.Event, what: str) -> None:
    """Keep serving the view (its last frame and the time slider) until Ctrl-C or SIGTERM."""
    server, feed = view
    feed.flush()
    if stop.is_set():
        return
    _log.info("%s: the view stays up at %s (its history on the time slider) until Ctrl-C", what, server.url)
    stop.wait()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _run(args)
    except ConfigError as exc:
        _log.error("%s", exc)
        return 2
    except GcsError as exc:
        _log.error("%s", exc)
        return 1
    except BrokenPipeError:  # stdout closed by a consumer (e.g. `| head`)
        return 0


if __name__ == "__main__":
    sys.exit(main())
