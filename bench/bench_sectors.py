"""The 4-sector split against a single daemon on busy traffic: wall time and CPU.

    python bench/bench_sectors.py [--tracks 5000] [--duration-s 60] [--write]

One busy log (``sitl_fixtures.airspace``: straight-line ADS-B tracks over a 40 km square,
500 m / 120 s zone) is replayed at ``--speed max`` by one whole-airspace daemon, then by four
sector daemons at once (quadrants meeting at the station), each its own ``gcs replay``
process publishing over Zenoh to one ``gcs router`` process.  Each daemon's CPU is its
process's user + system time (``os.wait4``); wall is from the first start to the last exit.
The conflict events of the four must equal the single daemon's, pair for pair (checked here
too).  ``--write`` replaces the ``## Sector split`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from benchdoc import emit, load, machine

from adapters.output import Consumer
from adapters.runner import replay
from gcs.config import load_config
from gcs.counters import Counters
from gcs.monitor import Monitor
from gcs.view import CycleView
from sitl_fixtures.airspace import busy_airspace, config_toml, quadrant_sectors
from sitl_fixtures.record import record_tlog

ROOT = Path(__file__).resolve().parent.parent
SECTION = "## Sector split"


def _start(argv: list[str], out: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "adapters.cli", *argv], cwd=ROOT, stdout=out.open("wb"),
                            stderr=subprocess.DEVNULL)


def _wait(procs: list[subprocess.Popen[bytes]]) -> list[float]:
    """CPU seconds (user + system) of each process, as it exits."""
    cpu = []
    for p in procs:
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            raise SystemExit(f"{p.args!r} exited {p.returncode}")
        cpu.append(usage.ru_utime + usage.ru_stime)
    return cpu


class _Taken(Consumer):
    """Counts the tracks a sector daemon takes and the conflicts it reports, per cycle."""

    def __init__(self) -> None:
        self.cycles = self.tracks = self.taken = self.active = 0
        self.monitor: Monitor | None = None

    def on_cycle(self, view: CycleView) -> None:
        self.cycles += 1
        self.tracks += len(view.snapshot)
        self.active += len(view.active)
        split = self.monitor.split if self.monitor is not None else None
        self.taken += len(split._taken) if split is not None else len(view.snapshot)


def cycle_cpu(tlog: Path, toml: str) -> tuple[float, float, float, float]:
    """In process: CPU s in Monitor.cycle (detection, lifecycle, claims), mean tracks held / taken /
    conflicts reported per cycle."""
    spent = [0.0]
    orig = Monitor.cycle
    taken = _Taken()

    def timed(self: Monitor, now_s: float):  # type: ignore[no-untyped-def]
        taken.monitor = self
        c0 = time.process_time()
        try:
            return orig(self, now_s)
        finally:
            spent[0] += time.process_time() - c0

    Monitor.cycle = timed  # type: ignore[method-assign]
    try:
        replay(tlog, load_config(toml), Counters(), [taken])
    finally:
        Monitor.cycle = orig  # type: ignore[method-assign]
    n = max(1, taken.cycles)
    return spent[0], taken.tracks / n, taken.taken / n, taken.active / n


def _conflicts(path: Path) -> Counter[str]:
    return Counter(line for line in path.read_text().splitlines() if line.startswith('{"event": "conflict'))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=5000)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--port", type=int, default=17447)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    before = load()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        tlog = work / "busy.tlog"
        records = record_tlog(busy_airspace(args.tracks, seed=1, duration_s=args.duration_s), tlog)
        whole_cfg = work / "whole.toml"
        whole_cfg.write_text(config_toml())
        endpoint = f"tcp/127.0.0.1:{args.port}"
        router = subprocess.Popen([sys.executable, "-m", "adapters.cli", "router", "--listen", endpoint], cwd=ROOT,
                                  stderr=subprocess.DEVNULL)
        try:
            time.sleep(2.0)
            w0 = time.perf_counter()
            single_cpu = _wait([_start(["replay", str(tlog), "--config", str(whole_cfg), "--json"],
                                       work / "whole.jsonl")])[0]
            single_wall = time.perf_counter() - w0
            procs = []
            w0 = time.perf_counter()
            for name, box in quadrant_sectors():
                cfg = work / f"{name}.toml"
                cfg.write_text(config_toml(box, name, {"enabled": True, "connect": (endpoint,)}))
                procs.append(_start(["replay", str(tlog), "--config", str(cfg), "--json"], work / f"{name}.jsonl"))
            split_cpu = _wait(procs)
            split_wall = time.perf_counter() - w0
        finally:
            router.terminate()
            router.wait()
        single = _conflicts(work / "whole.jsonl")
        parts = [_conflicts(work / f"{name}.jsonl") for name, _ in quadrant_sectors()]
        union: Counter[str] = sum(parts, Counter())
        equal = union == single
        inproc = [("whole airspace", *cycle_cpu(tlog, config_toml()))]
        inproc += [(name, *cycle_cpu(tlog, config_toml(box, name))) for name, box in quadrant_sectors()]
    names = [name for name, _ in quadrant_sectors()]
    rows = [f"| one daemon, whole airspace | {sum(single.values()):,} | {single_wall:.1f} | {single_cpu:.1f} | |",
            f"| four sector daemons + router, at once | {sum(union.values()):,} "
            f"({', '.join(f'{n} {sum(c.values()):,}' for n, c in zip(names, parts, strict=True))}) | "
            f"{split_wall:.1f} | {sum(split_cpu):.1f} | "
            f"{', '.join(f'{n} {c:.1f}' for n, c in zip(names, split_cpu, strict=True))} |"]
    text = "\n".join([
        SECTION, "",
        f"`python bench/bench_sectors.py --tracks {args.tracks} --duration-s {args.duration_s:g}`, "
        f"{datetime.date.today().isoformat()}, {machine('numpy', 'eclipse-zenoh')}. Load average {before} before, "
        f"{load()} after.", "",
        f"{args.tracks:,} straight-line ADS-B tracks over a 40 km square (`sitl_fixtures/airspace.py`, seed 1), "
        f"{args.duration_s:g} s of log, {records:,} records, 500 m / 120 s zone, 1 s cycles; each daemon replays "
        "the whole log at `--speed max` with `--json`; the four sector daemons also publish over Zenoh to one "
        "`gcs router` process. CPU is each process's user + system time.", "",
        "| run | conflict events | wall s | CPU s (total) | CPU s per daemon |",
        "| --- | ---: | ---: | ---: | --- |", *rows, "",
        "Where it goes: the detection cycle alone (`Monitor.cycle`: detection, lifecycle and the sector's "
        "claims), in process, per daemon, with the tracks each holds and takes and the conflicts it reports "
        "(means per cycle):", "",
        "| daemon | cycle CPU s | tracks held | tracks taken | active conflicts reported |",
        "| --- | ---: | ---: | ---: | ---: |",
        *[f"| {name} | {cpu:.2f} | {held:,.0f} | {took:,.0f} | {act:,.0f} |" for name, cpu, held, took, act in inproc],
        "",
        f"The four daemons' conflict events equal the single daemon's, pair for pair: **{'yes' if equal else 'NO'}**. "
        "Each sector daemon still decodes the whole log (a replay reads every record), so the split saves "
        "detection and lifecycle work, not decoding: on a real split each daemon hears only its own receivers. "
        "Two cores run four daemons, so their wall time is about twice their CPU per daemon."
        " Detection itself dominates the cycle here: with `v_mh` 60 m/s and `T_A` 120 s the margin (R_TA, about 15 km) is large against 20 km quadrants of a 40 km square, so each sector daemon takes two thirds of the tracks, and the grid screen's neighbourhoods hold most of the square (cProfile of 20 s of the same traffic, by hand: whole airspace 161 ms of detection in a 220 ms cycle, a sector 99 ms in 131 ms). The sector's own work (taking tracks, choosing its pairs in numpy) is a few ms a cycle; on an airspace many margins wide the split would approach a quarter of the detection per daemon.",
    ])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
