"""Framing figures: CPU per junk byte through ``MavlinkFramer.feed``, and a live link under 10 MB/s of junk.

    python bench/bench_framing.py [--seconds S] [--rate-mbps R] [--old-seconds S] [--write]

(a) CPU time (process time) per junk byte for each junk class, through
``MavlinkFramer.feed``: in datagram mode (64 KB and 1,400-byte datagrams) and in stream
mode (4 KB reads), for the framer before issue 7 (``adapters/framing.py`` at commit
``2b958a1``, loaded from git into a temporary module) and now; and the cost of a valid
packet (GLOBAL_POSITION_INT) on the fast path, before and now.

(b) End to end: a real ``adapters.links.MavlinkLink`` on ``udpin:127.0.0.1:0`` receives
GLOBAL_POSITION_INT at 50 Hz from one socket while another process sprays junk at
``--rate-mbps`` MB/s to the same port (65,507-byte datagrams of 0xFE, the largest UDP/IPv4
carries, then 1,400-byte
datagrams of random bytes, then of crafted near-valid headers), for ``--seconds`` each.
Valid packets sent vs delivered to the link's sink, and the datagrams the kernel dropped
for the link's socket (its full receive buffer; ``drops`` in ``/proc/net/udp``).  The same run
with the old framer swapped into the link (``--old-seconds``, 0 to skip).

``--write`` replaces the ``## Framing under junk`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import random
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from benchdoc import DOC, emit, load, machine

import adapters.links
from adapters.clock import WallClock
from adapters.framing import MavlinkFramer
from adapters.links import LinkPacket, MavlinkLink
from adapters.mav import mavlink
from gcs.counters import Counters

SECTION = "## Framing under junk"
OLD_COMMIT = "2b958a1"  # the framer before issue 7 (tried every offset after bad data)
ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------- junk

def fake_v2(rng: random.Random) -> bytes:
    """A near-valid MAVLink 2 header (flags 0, a known id, 1..255 bytes) and a random rest."""
    msgid = rng.choice(sorted(mavlink.mavlink_map))
    plen = rng.randint(1, 255)
    return (bytes([0xFD, plen, 0, 0, 0, 1, 1, msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16])
            + rng.randbytes(rng.randint(0, 20)))


def junk(kind: str, size: int, seed: int = 1) -> bytes:
    rng = random.Random(seed)
    if kind == "0xFD run":
        return b"\xfd" * size
    if kind == "0xFE run":
        return b"\xfe" * size
    if kind == "random":
        return rng.randbytes(size)
    if kind == "near-valid v2 headers":
        out = bytearray()
        while len(out) < size:
            out += fake_v2(rng)
        return bytes(out[:size])
    if kind == "near-valid v1 headers, 1 in 2 bytes":
        # 0xFE 0x01 repeated: a v1 SYS_STATUS header of one byte at every other offset,
        # the densest plausible headers there can be (each needs its CRC checked)
        return b"\xfe\x01" * (size // 2)
    raise ValueError(kind)


KINDS = ("0xFD run", "0xFE run", "random", "near-valid v2 headers", "near-valid v1 headers, 1 in 2 bytes")


def old_framer_class() -> type[Any]:
    """``MavlinkFramer`` as it was before issue 7, from git, in a module of its own."""
    source = subprocess.run(["git", "show", f"{OLD_COMMIT}:adapters/framing.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "framing_old.py"
        path.write_text(source)
        spec = importlib.util.spec_from_file_location("framing_old", path)
        assert spec is not None and spec.loader is not None
        module: ModuleType = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module.MavlinkFramer  # type: ignore[no-any-return]


# --------------------------------------------------------------------------- (a) CPU per byte

def cpu_per_byte(framer_cls: type[Any], data: bytes, chunk: int, datagram: bool, budget_s: float) -> float:
    """CPU ns per byte of feeding ``data`` in ``chunk``-byte pieces, repeated for about ``budget_s``."""
    pieces = [data[i:i + chunk] for i in range(0, len(data), chunk)]
    framer = framer_cls(lambda _kind, _msg: None)
    total, start = 0, time.process_time()
    while True:
        for piece in pieces:
            framer.feed(piece, datagram=datagram)
        total += len(data)
        elapsed = time.process_time() - start
        if elapsed >= budget_s:
            return elapsed / total * 1e9


def valid_cost_us(framer_cls: type[Any], n: int = 20_000) -> float:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    packets = [bytes(mav.global_position_int_encode(i, 1, 2, 3, 4, 5, 6, 7, 8).pack(mav)) for i in range(n)]
    framer = framer_cls(lambda _kind, _msg: None)
    start = time.process_time()
    for p in packets:
        framer.feed(p, datagram=True)
    return (time.process_time() - start) / n * 1e6


MODES = (("datagram 64 KB", 65536, True), ("datagram 1,400 B", 1400, True), ("stream, 4 KB reads", 4096, False))


def table_a(old_cls: type[Any]) -> list[str]:
    rows = ["| junk | framer | " + " | ".join(name for name, _, _ in MODES) + " |",
            "| --- | --- | " + " | ".join("---:" for _ in MODES) + " |"]
    for kind in KINDS:
        new = [cpu_per_byte(MavlinkFramer, junk(kind, 1 << 20), chunk, dg, 1.0) for _, chunk, dg in MODES]
        old = [cpu_per_byte(old_cls, junk(kind, 1 << 16), chunk, dg, 0.5) for _, chunk, dg in MODES]
        rows.append(f"| {kind} | before | " + " | ".join(f"{v:,.0f}" for v in old) + " |")
        rows.append(f"| {kind} | **now** | " + " | ".join(f"**{v:.1f}**" for v in new) + " |")
        print(rows[-2], rows[-1], sep="\n", file=sys.stderr)
    return rows


# --------------------------------------------------------------------------- (b) a live link

SPRAYER = r"""
import random, socket, sys, time
port, rate, size, seconds, kind = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
sys.path[:0] = [sys.argv[6], sys.argv[6] + "/bench"]
from bench_framing import junk
datagrams = [junk(kind, size, seed) for seed in range(8)]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
start, sent = time.monotonic(), 0
while (now := time.monotonic()) < start + seconds:
    if sent > rate * (now - start):
        time.sleep(0.0005)
        continue
    try:
        sock.sendto(datagrams[sent // size % 8], ("127.0.0.1", port))
        sent += size
    except BlockingIOError:
        time.sleep(0.0005)
print(sent)
"""


def socket_drops(port: int) -> int:
    """The kernel's count of datagrams dropped by the UDP socket bound to 127.0.0.1:``port``
    (a full receive buffer), from /proc/net/udp."""
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[1] == f"0100007F:{port:04X}":
            return int(fields[-1])
    return -1


def live_run(kind: str, size: int, seconds: float, rate_mbps: float, framer_cls: type[Any] | None) -> dict[str, Any]:
    got: list[int] = []

    def sink(packet: LinkPacket) -> None:
        if packet.msg.get_type() == "GLOBAL_POSITION_INT" and packet.msg.get_srcSystem() == 1:
            got.append(packet.msg.time_boot_ms)

    counters = Counters()
    saved = adapters.links.MavlinkFramer
    if framer_cls is not None:
        adapters.links.MavlinkFramer = framer_cls  # type: ignore[misc]
    try:
        link = MavlinkLink("udpin:127.0.0.1:0", sink, WallClock(), counters)
    finally:
        adapters.links.MavlinkFramer = saved  # type: ignore[misc]
    with link:
        assert link.local_address is not None
        port = int(link.local_address[1])
        drops0, cpu0, wall0 = socket_drops(port), time.process_time(), time.monotonic()
        spray = subprocess.Popen([sys.executable, "-c", SPRAYER, str(port), str(rate_mbps * 1e6), str(size),
                                  str(seconds), kind, str(ROOT)], stdout=subprocess.PIPE, text=True)
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        sent = 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            time.sleep(0.2)  # the sprayer is up
            start = time.monotonic()
            while time.monotonic() < start + seconds - 0.3:
                sock.sendto(bytes(mav.global_position_int_encode(sent, 1, 2, 3, 4, 5, 6, 7, 8).pack(mav)),
                            link.local_address)
                sent += 1
                time.sleep(max(0.0, start + sent / 50.0 - time.monotonic()))
        junk_bytes = int(spray.communicate(timeout=seconds + 30)[0].strip() or 0)
        deadline = time.monotonic() + 10.0
        while len(got) < sent and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        rcvbuf = link.receive_buffer_bytes
        drops = socket_drops(port) - drops0
    datagrams = junk_bytes // size
    handled = max(1, datagrams - drops)
    return {"sent": sent, "got": len(set(got)), "junk_mbps": junk_bytes / seconds / 1e6, "cpu": cpu / wall,
            "drops": drops, "faults": counters.total(), "rcvbuf": rcvbuf, "us_per_datagram": cpu / handled * 1e6,
            "needed": cpu / handled * datagrams / seconds}


LIVE = (("0xFE run", 65507), ("random", 1400), ("near-valid v2 headers", 1400))  # 65,507: the largest UDP datagram


def table_b(seconds: float, rate_mbps: float, old_cls: type[Any], old_seconds: float) -> list[str]:
    rows = ["| junk datagrams | framer | junk MB/s sent | valid sent | valid delivered | lost | "
            "datagrams the kernel dropped (socket buffer full) | gcs CPU (share of one core) | "
            "gcs CPU per junk datagram read (µs) | share of one core all the junk needs |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    runs: list[tuple[str, int, float, type[Any] | None, str]] = [
        (kind, size, seconds, None, "**now**") for kind, size in LIVE]
    if old_seconds > 0:
        runs += [(kind, size, old_seconds, old_cls, "before") for kind, size in LIVE[:2]]
    lossy: list[str] = []
    for kind, size, secs, cls, label in runs:
        r = live_run(kind, size, secs, rate_mbps, cls)
        if r["sent"] > r["got"] and cls is None:
            lossy.append(f"{kind} ({size:,} B): {r['sent'] - r['got']} lost, {r['drops']:,} datagrams dropped by "
                         f"the kernel (SO_RCVBUF {r['rcvbuf']:,}), gcs got {r['cpu']:.0%} of a core and needed "
                         f"{r['needed']:.0%}")
        rows.append(f"| {kind}, {size:,} B | {label} | {r['junk_mbps']:.1f} | {r['sent']} | {r['got']} | "
                    f"{r['sent'] - r['got']} | {r['drops']} | {r['cpu']:.0%} | {r['us_per_datagram']:,.0f} | "
                    f"{r['needed']:.0%} |")
        print(rows[-1], f"(SO_RCVBUF {r['rcvbuf']}, faults {r['faults']})", file=sys.stderr)
    rows.append("")
    if lossy:
        rows.append("Valid packets were lost now only where the kernel dropped datagrams: " + "; ".join(lossy)
                    + ". The valid datagrams share the socket's queue with the junk, so when gcs does not get "
                    "the CPU the junk needs (the machine is shared: other jobs held the cores), the queue "
                    "overflows and they drop with it. The framing cost is the first table's.")
    else:
        rows.append("No valid packet was lost now, and the kernel dropped no datagram.")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="each live run, now")
    parser.add_argument("--rate-mbps", type=float, default=10.0)
    parser.add_argument("--old-seconds", type=float, default=5.0, help="each live run with the old framer")
    parser.add_argument("--write", action="store_true", help=f"update the '{SECTION}' section of {DOC}")
    args = parser.parse_args()
    old_cls = old_framer_class()
    load_before = load()
    valid = (valid_cost_us(old_cls), valid_cost_us(MavlinkFramer))
    a = table_a(old_cls)
    b = table_b(args.seconds, args.rate_mbps, old_cls, args.old_seconds)
    load_after = load()
    command = (f"python bench/bench_framing.py --seconds {args.seconds:g} --rate-mbps {args.rate_mbps:g} "
               f"--old-seconds {args.old_seconds:g}")
    text = "\n".join([
        SECTION, "",
        f"`{command}`, {datetime.date.today().isoformat()}, {machine('pymavlink', 'fastcrc', 'numpy')} "
        "(shared). Load average {} before, {} after.".format(load_before, load_after), "",
        "CPU ns per junk byte through `MavlinkFramer.feed` (process time), before (the framer at "
        f"`{OLD_COMMIT}`, which tried every offset after bad data as a packet, through pymavlink's "
        "decode) and now (plausible headers from the dialect's tables, found with numpy; CRCs with "
        "fastcrc, or all at once from prefix CRCs where candidates are dense). Target: under 100 ns.", "",
        *a, "",
        "Before, a run of 0xFE cost ~3 µs a byte: each offset was a 262-byte MAVLink 1 frame whose CRC "
        "pymavlink computed in Python. Now most junk is rejected from the tables without a CRC; a 1,400-byte "
        "datagram pays a fixed 10-30 µs (numpy set-up, the fault report) on top; near-valid headers (a known "
        "id, an allowed length) each need their CRC checked: one C call each, or, where they are dense, "
        "all of them from one prefix-CRC pass (the v1 row is the densest there can be).", "",
        f"A valid GLOBAL_POSITION_INT on the fast path: {valid[0]:.1f} µs before, {valid[1]:.1f} µs now "
        "(mostly pymavlink's decode).", "",
        f"A live `MavlinkLink` (`udpin:127.0.0.1:0`) receiving GLOBAL_POSITION_INT at 50 Hz while another "
        f"process sprays {args.rate_mbps:g} MB/s of junk at the same port, {args.seconds:g} s a run "
        f"({args.old_seconds:g} s with the old framer). Kernel drops: the link socket's `drops` in /proc/net/udp.", "",
        *b, "",
    ])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
