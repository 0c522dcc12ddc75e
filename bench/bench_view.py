"""The browser view: what it costs the detection cycle, with no browser, a stalled one, and readers.

    python bench/bench_view.py [--tracks N] [--seconds S] [--write]

A tlog of ``--tracks`` ADS-B targets at 5 Hz (``bench_zenoh.traffic_log``) is replayed at real time
(x1, the loop of ``gcs replay --speed 1``, :func:`bench_zenoh.paced`) with ``detection.cycle_s`` =
0.2, so the view runs as it does live (drop-oldest, never blocking the run), in four set-ups:

* no view;
* the view served (``ViewFeed`` + ``ViewServer`` on 127.0.0.1), no browser;
* one *stalled* browser: a raw socket that asks for ``/events`` with a 4 kB receive buffer and never reads;
* the stalled one and three browsers that read every byte (raw sockets, on threads of this process).

Cycle time: wall and thread CPU of each loop step that ran a cycle (detection and every consumer's
``on_cycle``); ``on_cycle``: the view feed's own share of it (an append).  Frames: made by the view's
thread, sent to each reader, and replaced in the stalled browser's one-frame slot (dropped).
"""

from __future__ import annotations

import argparse
import datetime
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_zenoh import SUSTAINED_CONFIG, Forward, paced, pct, traffic_log  # noqa: E402
from benchdoc import emit, load, machine  # noqa: E402

from adapters.web.feed import ViewFeed  # noqa: E402
from adapters.web.model import ViewModel  # noqa: E402
from adapters.web.server import ViewServer  # noqa: E402
from gcs.config import load_config  # noqa: E402
from gcs.counters import Counters  # noqa: E402


class Reader(threading.Thread):
    """A browser that reads every byte of ``/events`` (counts the frames)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        self.frames = 0
        self.bytes = 0

    def run(self) -> None:
        tail = b""
        while True:
            try:
                chunk = self.sock.recv(1 << 20)
            except OSError:
                return
            if not chunk:
                return
            self.bytes += len(chunk)
            data = tail + chunk
            self.frames += data.count(b"event: frame\n")
            tail = data[-16:]


def stalled(port: int) -> socket.socket:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    return s


def run(log: Path, setup: str) -> dict[str, Any]:
    config = load_config(SUSTAINED_CONFIG)
    counters = Counters()
    if setup == "none":
        return {**paced(log, config, counters, []), "setup": setup}
    with ViewServer("127.0.0.1:0", counters=counters) as server:
        feed = ViewFeed(ViewModel("live", "bench"), server, config, counters)
        socks: list[socket.socket] = []
        readers: list[Reader] = []
        if setup in ("stalled", "stalled+3"):
            socks.append(stalled(server.port))
        if setup == "stalled+3":
            readers = [Reader(server.port) for _ in range(3)]
            for r in readers:
                r.start()
        deadline = time.monotonic() + 10
        while server.clients < len(socks) + len(readers) and time.monotonic() < deadline:
            time.sleep(0.01)
        fwd = Forward(feed)
        feed.start()
        try:
            res = paced(log, config, counters, [fwd])
            feed.flush(30)
            time.sleep(0.5)
        finally:
            feed.stop()
            for s in socks:
                s.close()
        return {**res, "setup": setup, "on_cycle_ms": fwd.on_cycle_ms[5:], "frames": server.frames,
                "dropped": server.dropped, "cycles_dropped": feed.cycles_dropped,
                "read": [r.frames for r in readers], "read_mb": sum(r.bytes for r in readers) / 1e6 / max(1, len(readers))}


def report(runs: list[dict[str, Any]], args: argparse.Namespace, records: int) -> str:
    day = datetime.date.today().isoformat()
    lines = [
        "## Browser view",
        "",
        f"Command: `python bench/bench_view.py --tracks {args.tracks} --seconds {args.seconds:g}`; machine: "
        f"{machine('numpy', 'aiohttp')}; load {load()}; {day}.",
        "",
        f"A tlog of {args.tracks:,} ADS-B targets at 5 Hz over {args.seconds:g} s ({records:,} records) replayed "
        "at real time with `detection.cycle_s` = 0.2 (5 cycles a second), the view as live (drop-oldest). Cycle: "
        "wall and thread CPU of each loop step that ran a cycle (detection and every consumer); `on_cycle`: the "
        "view feed's share of it. Frames: made by the view's thread; per reader, received; the stalled browser "
        "(4 kB receive buffer, never reads) costs its own one-frame slot only (dropped = frames replaced in it).",
        "",
        "| set-up | cycles | cycle wall p50 / p99 ms | cycle CPU p50 / p99 ms | view on_cycle p50 / max ms "
        "| frames made | cycles dropped | stalled: frames dropped | readers: frames received (MB each) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in runs:
        w, c = r["wall_ms"], r["cpu_ms"]
        oc = r.get("on_cycle_ms") or []
        lines.append(
            f"| {r['setup']} | {len(w)} | {pct(w, 50):.1f} / {pct(w, 99):.1f} | {pct(c, 50):.1f} / {pct(c, 99):.1f} | "
            + (f"{pct(oc, 50):.3f} / {max(oc):.3f}" if oc else "-") + " | "
            + (f"{r['frames']}" if "frames" in r else "-") + " | "
            + (f"{r['cycles_dropped']}" if "cycles_dropped" in r else "-") + " | "
            + (f"{r['dropped']}" if r["setup"].startswith("stalled") else "-") + " | "
            + (", ".join(map(str, r["read"])) + f" ({r['read_mb']:.0f})" if r.get("read") else "-") + " |")
    lines += ["", "Read: the view adds its feed's append to the cycle; a stalled browser changes nothing for "
              "the cycle, nor for the other browsers, which receive every frame the view made."]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--write", action="store_true", help="put the figures into docs/benchmarks.md")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "traffic.tlog"
        records = traffic_log(log, args.tracks, args.seconds)
        runs = [run(log, s) for s in ("none", "view", "stalled", "stalled+3")]
    emit("## Browser view", report(runs, args, records), args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
