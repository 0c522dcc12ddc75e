"""Live ingest at airspace scale (issue 11): busy traffic streamed over UDP (or TCP) into a live gcs.

    python bench/bench_live_airspace.py [--tracks 10000,30000] [--duration-s 20] [--transport udp|tcp]
        [--section '## Live airspace'] [--write]

Busy traffic (``sitl_fixtures.airspace``, one ADS-B report a second per track, the relay's
HEARTBEAT and GLOBAL_POSITION_INT) is recorded to a tlog, then a sender (a separate process)
streams its packets over UDP loopback at the log's own pace, re-timed to now, to
``gcs`` running live (``run_live`` on ``udpin``, in this process: links on their threads,
the loop on the main one).  Reported: the packets sent and taken by the loop, the share lost
(the kernel's socket buffer, ``RcvbufErrors``, and the loop's queue,
``pipeline_queue_full``), the cycles run against the seconds streamed, how late each cycle's
view came after its cycle time (the loop's grace ``LIVE_GRACE_S`` included), and the gcs
process's CPU per second.  No assertion on timing anywhere: these are figures, for
docs/benchmarks.md (``--write`` replaces its ``## Live airspace`` section).
"""

from __future__ import annotations

import argparse
import datetime
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from benchdoc import emit, load, machine

ROOT = Path(__file__).resolve().parent.parent
SECTION = "## Live airspace"


def _udp_receive_drops() -> int:
    """The kernel's count of UDP datagrams dropped for a full receive buffer (Linux; every socket)."""
    try:
        lines = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines() if line.startswith("Udp:")]
        return int(lines[1][lines[0].index("RcvbufErrors")])
    except (OSError, ValueError, IndexError):
        return 0


def measure(tlog: str, toml: str, duration_s: float, transport: str = "udp") -> dict[str, Any]:
    from adapters.runner import run_live
    from gcs import detect_kernel
    from gcs.config import load_config
    from gcs.counters import Counters
    from gcs.events import SummaryEvent
    from gcs.resolver import beam_kernel

    beam_kernel.ready()
    detect_kernel.ready()
    cfg = load_config(Path(toml).read_text())
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    lags: list[float] = []
    conflicts: list[int] = []

    class Lag:
        def on_cycle(self, view: Any) -> None:
            if view.events and isinstance(view.events[-1], SummaryEvent):  # the run's end, not a cycle
                return
            lags.append(time.time() - view.time_s)
            conflicts.append(len(view.conflicts))

        def start(self) -> None: ...

        def stop(self) -> None: ...

        def __enter__(self) -> Any:
            return self

        def __exit__(self, *exc: Any) -> None: ...

    counters = Counters()
    drops0 = _udp_receive_drops()
    stop = threading.Event()
    start_wall = time.time() + 1.5
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'bench'}")
    tcp = transport == "tcp"  # the sender serves, gcs connects (and retries until it listens)
    sender = subprocess.Popen([sys.executable, "-m", "sitl_fixtures.stream", tlog, f"127.0.0.1:{port}",
                               "--start-unix-s", repr(start_wall), *(["--tcp"] if tcp else [])], env=env,
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    url = f"tcp:127.0.0.1:{port}" if tcp else f"udpin:127.0.0.1:{port}"
    c0 = time.process_time()
    timer = threading.Timer(start_wall - time.time() + duration_s + 3.0, stop.set)
    timer.start()
    try:
        summary = run_live([url], cfg, counters, [Lag()], stop=stop)  # type: ignore[list-item]
    finally:
        timer.cancel()
        out, _ = sender.communicate(timeout=120)
    cpu = time.process_time() - c0
    wall = time.time() - (start_wall - 1.5)
    sent = int(out.strip().splitlines()[-1])
    steady = lags[2:] or lags
    c = counters.as_dict()
    return {"sent": sent, "taken": summary["records"], "cycles": summary["cycles"], "cpu_s": cpu, "wall_s": wall,
            "lag_median_s": statistics.median(steady) if steady else float("nan"),
            "lag_max_s": max(steady) if steady else float("nan"),
            "conflicts": conflicts[-1] if conflicts else 0,
            "queue_full": c.get("link_queue_full", 0) + c.get("pipeline_queue_full", 0),
            "kernel_drops": _udp_receive_drops() - drops0,
            "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", default="10000,30000")
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--transport", choices=("udp", "tcp"), default="udp",
                    help="udp: a datagram a packet into udpin; tcp: one stream, gcs the client")
    ap.add_argument("--section", default=SECTION)
    ap.add_argument("--measure", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    import json

    if args.measure:
        print(json.dumps(measure(args.measure[0], args.measure[1], float(args.measure[2]), args.measure[3])))
        return
    sys.path.insert(0, str(ROOT))
    from sitl_fixtures.airspace import busy_airspace, config_toml
    from sitl_fixtures.record import record_tlog

    before_load = load()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        toml = work / "busy.toml"
        toml.write_text(config_toml() + "\n[input]\nmax_tracks = 100000\n")
        for n in [int(x) for x in args.tracks.split(",") if x]:
            tlog = work / f"busy{n}.tlog"
            record_tlog(busy_airspace(n, seed=1, duration_s=args.duration_s), tlog)
            env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'bench'}")
            res = subprocess.run([sys.executable, str(Path(__file__)), "--measure", str(tlog), str(toml),
                                  str(args.duration_s), args.transport], env=env, capture_output=True, text=True,
                                 check=False)
            if res.returncode != 0:
                raise SystemExit(res.stderr[-3000:])
            r = json.loads(res.stdout.strip().splitlines()[-1])
            lost = r["sent"] - r["taken"]
            rows.append(f"| {n:,} | {r['sent']:,} | {r['taken']:,} | {lost / max(r['sent'], 1):.1%} | "
                        f"{r['kernel_drops']:,} | {r['queue_full']:,} | {r['cycles']} | {r['conflicts']:,} | "
                        f"{r['lag_median_s']:.2f} | {r['lag_max_s']:.2f} | {r['cpu_s'] / r['wall_s']:.2f} | "
                        f"{r['rss_mib']:.0f} |")
            print(rows[-1], flush=True)
    how = ("over UDP loopback by a separate process (`sitl_fixtures.stream`), a datagram a packet, at the log's pace "
           "into `run_live` on `udpin`" if args.transport == "udp" else
           "over one TCP loopback stream by a separate process (`sitl_fixtures.stream --tcp`, serving) at the log's "
           "pace into `run_live` on `tcp:` (the client)")
    text = "\n".join([
        args.section, "",
        f"`python bench/bench_live_airspace.py --tracks {args.tracks} --duration-s {args.duration_s:g} --transport "
        f"{args.transport}`, "
        f"{datetime.date.today().isoformat()}, {machine('numpy', 'pymavlink')}. Load average {before_load} before, "
        f"{load()} after.", "",
        f"Busy traffic (seed 1, 40 km square, one ADS-B report a second per track), {args.duration_s:g} s streamed "
        f"{how}. *Lost*: sent but never taken by the loop; *kernel drops*: of those, dropped by the kernel for a "
        "full socket receive buffer (`RcvbufErrors`); *queue full*: recorded but not processed, the loop's queue "
        "being full (`pipeline_queue_full`); *lag*: wall time "
        "from a cycle's time to its view reaching a consumer (the loop's grace included), after the first two "
        "cycles; *CPU/s*: the gcs process's CPU seconds per wall second (its link threads and loop).", "",
        "| tracks | packets sent | taken | lost | kernel drops | queue full | cycles | conflicts held | lag median s | "
        "lag max s | CPU/s | peak RSS MiB |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |", *rows, ""])
    emit(args.section, text, args.write)


if __name__ == "__main__":
    main()
