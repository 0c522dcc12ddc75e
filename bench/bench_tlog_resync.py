"""Tlog reader figures: the cost of resynchronising over junk, per MiB, by kind of junk, and the clean read.

    python bench/bench_tlog_resync.py [--mib M] [--baseline REV] [--write]

Each junk kind (``--mib`` MiB of it) sits between two runs of 100 valid records; the time is the
reader's CPU time over the whole file (the 200 records cost well under a millisecond), per MiB of
junk.  The clean read is ``bench_ingest``'s tlog (300,000 records), read by ``TlogReader`` with all
records decoded and with ``want_ids=Translator.WANTED_IDS``, best of 3.  ``--baseline REV`` also
times ``adapters/tlog.py`` as it was at git revision REV (e.g. the one before issue 7), interleaved.
``--write`` replaces the ``## Tlog resync`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import logging
import random
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from bench_ingest import best_rate, build_tlog
from benchdoc import emit, load, machine

from adapters import tlog
from adapters.decode import Translator
from adapters.demo import SEED4_TLOG
from adapters.mav import mavlink
from gcs.counters import Counters

SECTION = "## Tlog resync"
T0_US = 1_700_000_000_000_000
TS = b"\x00\x06\x04\x00\x00\x00\x00\x00"  # a plausible timestamp (2023)
JUNK: dict[str, Callable[[int], bytes]] = {
    "0xFD run": lambda n: b"\xfd" * n,
    "0xFE run": lambda n: b"\xfe" * n,
    "0xFD 0xFE": lambda n: b"\xfd\xfe" * (n // 2),
    "random": lambda n: random.Random(1).randbytes(n),
    "zeros": lambda n: bytes(n),
    "timestamp + magic, repeated": lambda n: (TS + b"\xfe") * (n // 9),
    "timestamp + v2 header, bad CRC, repeated": lambda n: (
        TS + b"\xfd\x01\x00\x00\x00\x01\x01\x00\x00\x00\x07\xde\xad") * (n // 21),
}


def _unknown_ahead(t_us: int, packet: bytes, rng: random.Random) -> bytes:
    head = struct.pack("<BBBBBBBHB", 0xFD, 8, 0, 0, 0, 7, 1, 60001 & 0xFFFF, 60001 >> 16)
    return struct.pack(">Q", t_us + 23 * 3_600_000_000) + head + rng.randbytes(10)


def _stranger_ahead(t_us: int, packet: bytes, rng: random.Random) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=201, srcComponent=1)
    return struct.pack(">Q", t_us + 365 * 86_400_000_000) + bytes(
        mavlink.MAVLink_heartbeat_message(1, 3, 81, 4, 4, 3).pack(mav))


def _fake_header(t_us: int, packet: bytes, rng: random.Random) -> bytes:
    return struct.pack(">Q", t_us) + struct.pack("<BBBBBBBHB", 0xFD, 8 + len(packet) - 2, 0, 0, 0, 9, 1, 14000, 0)


# Crafted damage before every record of seed4 (28,800 records): (name, make, every n-th record).
BEFORE: list[tuple[str, Callable[[int, bytes, random.Random], bytes], int]] = [
    ("28 bytes: an unknown-id record stamped 23 h ahead", _unknown_ahead, 1),
    ("a stranger's HEARTBEAT stamped a year ahead (every 3rd record)", _stranger_ahead, 3),
    ("an 18-byte fake header covering the record", _fake_header, 1),
    ("40 random bytes after a timestamp 23 h ahead",
     lambda t, p, rng: struct.pack(">Q", t + 23 * 3_600_000_000) + rng.randbytes(40), 1),
    ("100 x 0xFD", lambda t, p, rng: b"\xfd" * 100, 1),
]


def records(t0_us: int, n: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for i in range(n):
        msg = mavlink.MAVLink_global_position_int_message(i, 473977000, 85455000, 500000, 20000, 1, 2, 3, 65535)
        out.append(struct.pack(">Q", t0_us + 10_000 * i) + bytes(msg.pack(mav)))
    return b"".join(out)


def load_reader(rev: str) -> ModuleType:
    """``adapters/tlog.py`` as it was at git revision ``rev``, as a module."""
    src = subprocess.run(["git", "show", f"{rev}:adapters/tlog.py"], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parent.parent).stdout
    path = Path(tempfile.mkdtemp()) / "tlog_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("tlog_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["tlog_baseline"] = module
    spec.loader.exec_module(module)
    return module


def read_all(reader: Any, path: Path, want: Any = None) -> int:
    n = 0
    with reader.TlogReader(path, Counters(), want_ids=want) as r:
        for _ in r:
            n += 1
    return n


def resync_s_per_mib(reader: Any, path: Path, mib: float) -> float:
    start = time.process_time()
    if read_all(reader, path) != 200:
        raise SystemExit(f"{reader.__name__}: records lost in {path}")
    return (time.process_time() - start) / mib


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mib", type=float, default=2.0)
    parser.add_argument("--baseline", help="git revision of adapters/tlog.py to compare with")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # the reader reports each junk run; not what is measured
    readers: list[tuple[str, Any]] = [("now", tlog)]
    if args.baseline:
        readers.insert(0, (f"at {args.baseline}", load_reader(args.baseline)))
    good = records(T0_US, 100), records(T0_US + 2_000_000, 100)
    load_before = load()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, make in JUNK.items():
            path = Path(tmp) / "junk.tlog"
            path.write_bytes(good[0] + make(int(args.mib * (1 << 20))) + good[1])
            rows.append((kind, [resync_s_per_mib(reader, path, args.mib) for _, reader in readers]))
        with tlog.TlogReader(SEED4_TLOG, Counters()) as reader:
            seed4 = [(round(r.time_s * 1e6), r.packet) for r in reader]
        before_rows = []
        for name, make, every in BEFORE:
            rng = random.Random(name)
            path = Path(tmp) / "every.tlog"
            path.write_bytes(b"".join((make(t, p, rng) if i % every == 0 else b"") + struct.pack(">Q", t) + p
                                      for i, (t, p) in enumerate(seed4)))
            start = time.process_time()
            if read_all(tlog, path) != len(seed4):
                raise SystemExit(f"records lost: {name}")
            dt = time.process_time() - start
            before_rows.append((name, dt / len(seed4) * 1e6, path.stat().st_size / dt / 1e6))
        clean = Path(tmp) / "clean.tlog"
        build_tlog(clean, 300_000)
        rates = []
        for want, label in ((None, "all decoded"), (Translator.WANTED_IDS, "`want_ids=WANTED_IDS`")):
            rates.append((label, [best_rate(lambda r=reader, w=want: read_all(r, clean, w), 3)  # type: ignore[misc]
                                  for _, reader in readers]))
    load_after = load()
    names = [name for name, _ in readers]
    table = [f"| junk ({args.mib:g} MiB between valid records) | " + " | ".join(f"s/MiB, {n}" for n in names) + " |",
             "| --- |" + " ---: |" * len(names)]
    table += [f"| {kind} | " + " | ".join(f"{v:.3f}" for v in values) + " |" for kind, values in rows]
    clean_table = ["| clean read, 300,000 records | " + " | ".join(f"k records/s, {n}" for n in names) + " |",
                   "| --- |" + " ---: |" * len(names)]
    clean_table += [f"| `TlogReader`, {label} | " + " | ".join(f"{v / 1e3:.0f}" for v in values) + " |"
                    for label, values in rates]
    command = f"python bench/bench_tlog_resync.py --mib {args.mib:g}" + (
        f" --baseline {args.baseline}" if args.baseline else "")
    text = "\n".join([
        SECTION, "",
        f"`{command}`, {datetime.date.today().isoformat()}, {machine('pymavlink', 'numpy')}. Load average "
        f"{load_before} before, {load_after} after (shared machine; CPU time of this process).", "",
        "Resynchronisation after junk: CPU seconds of the reader per MiB of junk (every valid record read in each "
        "case). Before issue 7 the search for the next magic byte rescanned the rest of the buffer for the other "
        "magic at every candidate, so a run of one magic byte was quadratic in the chunk; it is now a few magic "
        "bytes tried one by one, then `adapters.framing.header_candidates` over windows growing from 1 KiB to "
        "64 KiB (and `crc_ok` where candidates are dense).", "",
        *table, "",
        *clean_table, "",
        "Crafted damage before every record of the seed4 log (28,800 records; every record still read, the "
        "damage skipped and counted), with the reader of now:", "",
        "| damage before each record | µs per record | MB/s of file |", "| --- | ---: | ---: |",
        *[f"| {name} | {us:.1f} | {mbps:.1f} |" for name, us, mbps in before_rows], "",
        "The clean path is as fast as before the neighbour checks on timestamps, within the few per cent that "
        "runs on this shared machine differ by: the fast path tests one more bound, and records are built "
        "through the slots' descriptors rather than the frozen dataclass's generated `__init__`, which pays "
        "for it.", "",
    ])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
