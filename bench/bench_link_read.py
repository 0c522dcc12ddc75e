"""A UDP link's cost a datagram on its own thread's path (issue 11): many datagrams a call, or one.

    python bench/bench_link_read.py [--rounds 300] [--write]

64 ADSB_VEHICLE datagrams are queued on a ``udpin`` link's socket (real loopback), then one
read takes them (``MavlinkLink._read``, the code the link's thread runs on a wake-up), into a
list (the sink).  Three ways: the run loop's links (``raw_ids``: ``recvmmsg``, the compiled
walk, positions undecoded), the same without ``recvmmsg`` (one ``recvfrom`` a datagram, the
framer, positions undecoded), and a plain link (``recvfrom``, the framer, pymavlink's decode).
Wall time of the reads alone, per datagram, median of 5 runs.  No assertion: figures for
docs/benchmarks.md (``--write`` replaces its section).
"""

from __future__ import annotations

import argparse
import datetime
import socket
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from benchdoc import emit, load, machine

ROOT = Path(__file__).resolve().parent.parent
SECTION = "## Link read path"


def per_datagram_us(mode: str, rounds: int) -> float:
    from adapters import udp_batch
    from adapters.clock import WallClock
    from adapters.decode import Translator
    from adapters.links import MavlinkLink
    from adapters.mav import mavlink
    from gcs.counters import Counters

    udp_batch.ready()
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    packets = [bytes(mav.adsb_vehicle_encode(0x100000 + i, 473977420 + i, 85455940, 0, 120000, 9000, 1500, 10,
                                             b"ABC1234", 0, 1, 0x1FF, 0).pack(mav)) for i in range(64)]
    got: list[Any] = []
    raw = Translator.HOT_IDS if mode != "decoded" else frozenset()
    link = MavlinkLink("udpin:127.0.0.1:0", got.append, WallClock(), Counters(), batch_sink=got.extend,
                       raw_ids=raw)
    if mode == "one at a time":
        link._batch = None
    link._transport.open(lambda s, t: True)  # the socket, without the link's thread: the reads are ours
    assert link.local_address is not None
    port = link.local_address[1]
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    total = 0.0
    try:
        for _ in range(rounds):
            for p in packets:
                sender.sendto(p, ("127.0.0.1", port))
            time.sleep(0.0005)
            t0 = time.perf_counter()
            link._read()
            total += time.perf_counter() - t0
    finally:
        sender.close()
        link._transport.close()
    if len(got) != rounds * len(packets):
        raise SystemExit(f"{mode}: {len(got)} packets of {rounds * len(packets)}")
    return total / len(got) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=300)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    before = load()
    rows = []
    for mode, what in (("batch", "`recvmmsg`, compiled walk, positions undecoded (the run loop's links)"),
                       ("one at a time", "`recvfrom` a datagram, the framer, positions undecoded"),
                       ("decoded", "`recvfrom` a datagram, the framer, pymavlink's decode (before issue 11)")):
        us = statistics.median(per_datagram_us(mode, args.rounds) for _ in range(5))
        rows.append(f"| {what} | {us:.2f} |")
        print(rows[-1], flush=True)
    text = "\n".join([
        SECTION, "",
        f"`python bench/bench_link_read.py --rounds {args.rounds}`, {datetime.date.today().isoformat()}, "
        f"{machine('numpy', 'numba', 'pymavlink')}. Load average {before} before, {load()} after.", "",
        "64 ADSB_VEHICLE datagrams queued on a `udpin` link's loopback socket, then one read "
        "(`MavlinkLink._read`, what the link's thread runs on a wake-up) into a list; wall time of the reads, per "
        "datagram, median of 5 runs of the rounds.", "",
        "| read path | µs a datagram |", "| --- | ---: |", *rows, ""])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
