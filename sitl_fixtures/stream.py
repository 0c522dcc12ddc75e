"""A traffic feed: a tlog's packets sent over UDP at the log's pace, re-timed to now.

``python -m sitl_fixtures.stream LOG HOST:PORT [--speed 1] [--start-unix-s T] [--tcp]``

Each record's packet goes in its own datagram (as a relay of ADS-B reports sends them), or with
``--tcp`` on the stream of the one client it serves at HOST:PORT, at
``start + (its time - the first record's time) / speed`` of wall time; ``--start-unix-s``
defaults to now.  Prints the number of packets sent when done.  Run as its own process, so
that the traffic it makes costs the gcs under test no CPU of its own.
"""

from __future__ import annotations

import argparse
import socket
import time
from collections.abc import Sequence

from adapters.tlog import TlogReader
from gcs.counters import Counters


def send(tlog: str, dest: tuple[str, int], start_wall_s: float, speed: float = 1.0, *, tcp: bool = False) -> int:
    """Stream ``tlog`` to ``dest`` (``tcp``: serve one client there instead, and stream to it once it
    connects); returns the packets sent."""
    if tcp:
        with socket.create_server(dest) as server:
            server.settimeout(60.0)
            sock, _ = server.accept()
        sock.setblocking(True)
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    sent = 0
    t0: float | None = None
    with TlogReader(tlog, Counters(), want_ids=()) as reader:
        for rec in reader:
            if t0 is None:
                t0 = rec.time_s
            delay = start_wall_s + (rec.time_s - t0) / speed - time.time()
            if delay > 0.002:
                time.sleep(delay)
            while not tcp:
                try:
                    sock.sendto(rec.packet, dest)
                    break
                except BlockingIOError:  # pragma: no cover - the send buffer is large
                    time.sleep(0.0005)
            if tcp:
                try:
                    sock.sendall(rec.packet)
                except OSError:  # the client went away: what it took is what was sent
                    break
            sent += 1
    sock.close()
    return sent


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog")
    ap.add_argument("dest", help="HOST:PORT")
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--start-unix-s", type=float, default=None)
    ap.add_argument("--tcp", action="store_true", help="serve one TCP client at HOST:PORT and stream to it")
    args = ap.parse_args(argv)
    host, _, port = args.dest.rpartition(":")
    start = time.time() if args.start_unix_s is None else args.start_unix_s
    print(send(args.tlog, (host, int(port)), start, args.speed, tcp=args.tcp), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
