"""Airspace scale (issue 11): busy traffic replayed whole, and detection of 100,000 sparse tracks, before and after.

    python bench/bench_airspace.py [--tracks 5000,10000,30000] [--duration-s 30] [--before REV]
                                   [--sparse N] [--throughput N] [--section TITLE] [--write]

Busy traffic is ``sitl_fixtures.airspace`` (straight-line ADS-B tracks over a 40 km square, 500 m /
120 s zone, one report a second per track).  Each log is recorded once, then replayed as
``gcs replay LOG --json`` does (into /dev/null), in a fresh process per code version: the code of
``--before`` (a git worktree of that commit, default the commit before issue 11's work) and this
checkout's.  Each process reports its CPU time (user + system, from the replay's start, after the
compiled code is loaded), the share spent in detection and in the rest of ``Monitor.cycle`` (the
lifecycle and the per-conflict work), its peak RSS, and the events written.  A second of log is a
1 Hz cycle, so "CPU per second of log" is also the CPU of one live cycle with its second of input.

The 100,000-track case is :func:`gcs.detection.detect` alone on uniform traffic over a 100 km
square (0-30 m/s, altitude 0-1500 m, +-5 m/s vertically) with a 500 m / 100 m / 120 s zone:
median of 3 calls after a warm-up, CPU time (``--sparse 0``: not run).

Throughput (``--throughput N``, 0: not run): a log of N sparse tracks (busy traffic over a 100 km
square, 300 s) replayed whole by each code version, and this checkout's per-record path
(``array_decode=False``); then the decode stage alone: the reader's blocks, framed and CRC-checked in
compiled code, decoded as structured arrays into position columns (``Translator.translate_block``,
the other rows translated one by one), against the code before's reader + per-message translate.
``--write`` replaces the ``--section`` (default ``## Airspace scale``) of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchdoc import emit, load, machine

ROOT = Path(__file__).resolve().parent.parent
SECTION = "## Airspace scale"
BEFORE = "e310177"  # main before issue 11's work


def _warm() -> None:
    """Load the compiled code (numba) before anything is timed."""
    from gcs.resolver import beam_kernel
    beam_kernel.ready()
    try:
        from gcs import detect_kernel  # type: ignore[attr-defined]
    except ImportError:  # the code before issue 11 has none
        return
    detect_kernel.ready()
    try:
        from adapters import tlog_kernel  # type: ignore[attr-defined]
    except ImportError:  # the code before issue 11 has none
        return
    tlog_kernel.ready()


def measure_replay(tlog: str, toml: str) -> dict[str, Any]:
    """In this process: one whole replay, its CPU split (see the module)."""
    import gcs.monitor as monitor_mod
    from adapters.output import JsonLinesSink
    from adapters.runner import replay
    from gcs.config import load_config
    from gcs.counters import Counters

    _warm()
    spent = {"detect": 0.0, "cycle": 0.0}
    detect, cycle = monitor_mod.detect, monitor_mod.Monitor.cycle

    def timed_detect(*a: Any, **k: Any) -> Any:
        c0 = time.process_time()
        try:
            return detect(*a, **k)
        finally:
            spent["detect"] += time.process_time() - c0

    def timed_cycle(self: Any, now_s: float) -> Any:
        c0 = time.process_time()
        try:
            return cycle(self, now_s)
        finally:
            spent["cycle"] += time.process_time() - c0

    monitor_mod.detect = timed_detect  # type: ignore[assignment]
    monitor_mod.Monitor.cycle = timed_cycle  # type: ignore[method-assign]
    active: list[int] = []

    class Active:  # the conflicts held per cycle (len only: the view's objects are never built)
        def on_cycle(self, view: Any) -> None:
            active.append(len(getattr(view, "conflicts", None) or view.active))

        def start(self) -> None: ...

        def stop(self) -> None: ...

        def __enter__(self) -> Any:
            return self

        def __exit__(self, *exc: Any) -> None: ...

    with open(os.devnull, "w") as sink:
        counting = _Counting(sink)
        c0, w0 = time.process_time(), time.perf_counter()
        summary = replay(Path(tlog), load_config(Path(toml).read_text()), Counters(), [JsonLinesSink(counting), Active()])  # type: ignore[arg-type, list-item]
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return {"cpu_s": cpu, "wall_s": wall, "detect_s": spent["detect"], "cycle_s": spent["cycle"],
            "active": sum(active[-10:]) / max(len(active[-10:]), 1),
            "records": summary["records"], "cycles": summary["cycles"], "events": counting.lines,
            "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


class _Counting:
    """A text sink that counts lines and writes them on."""

    def __init__(self, out: Any) -> None:
        self.out, self.lines = out, 0

    def write(self, s: str) -> int:
        self.lines += s.count("\n")
        return int(self.out.write(s))

    def flush(self) -> None:
        self.out.flush()


def measure_throughput(tlog: str, toml: str) -> dict[str, Any]:
    """In this process: whole replays (array decode on and, where it exists, off) and the decode stage alone."""
    import inspect

    from adapters.decode import Translator
    from adapters.output import JsonLinesSink
    from adapters.runner import replay
    from adapters.tlog import TlogReader
    from gcs.config import load_config
    from gcs.counters import Counters

    _warm()
    cfg = load_config(Path(toml).read_text())
    out: dict[str, Any] = {}
    modes = [("replay", {})]
    if "array_decode" in inspect.signature(replay).parameters:
        modes.append(("replay_per_record", {"array_decode": False}))
    for name, kw in modes:
        with open(os.devnull, "w") as sink:
            c0 = time.process_time()
            summary = replay(Path(tlog), cfg, Counters(), [JsonLinesSink(sink)], **kw)  # type: ignore[arg-type]
            out[name] = summary["records"] / (time.process_time() - c0)
            out["records"] = summary["records"]
    tr = Translator(cfg.input, Counters())
    n = 0
    c0 = time.process_time()
    with TlogReader(tlog, Counters(), want_ids=Translator.WANTED_IDS) as reader:
        if hasattr(reader, "blocks"):
            from adapters.tlog import PacketDecoder, RecordBlock  # type: ignore[attr-defined]

            decoder = PacketDecoder()
            for x in reader.blocks(Translator.HOT_IDS, (255, 190)):
                if isinstance(x, RecordBlock):
                    _, slow = tr.translate_block(x)
                    for k in slow.tolist():
                        rec = x.record(k, decoder)
                        if rec.msg is not None:
                            tr.translate(rec.msg, rec.time_s)
                    n += len(x)
                else:
                    if x.msg is not None:
                        tr.translate(x.msg, x.time_s)
                    n += 1
        else:
            for rec in reader:
                if rec.msg is not None:
                    tr.translate(rec.msg, rec.time_s)
                n += 1
    out["decode"] = n / (time.process_time() - c0)
    out["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def measure_detect(n: int) -> dict[str, Any]:
    import numpy as np

    from gcs.detection import DetectionParams, detect

    _warm()
    rng = np.random.default_rng(5)
    pos = rng.uniform(-50_000, 50_000, (n, 2))
    heading = rng.uniform(0, 2 * np.pi, n)  # counter-clockwise from east
    speed = rng.uniform(0, 30.0, n)
    vel = np.column_stack((speed * np.cos(heading), speed * np.sin(heading)))
    alt, vs = rng.uniform(0, 1500.0, n), rng.uniform(-5.0, 5.0, n)
    params = DetectionParams(500.0, 100.0, 120.0, 30.0, 5.0)
    detect(pos, vel, alt, vs, params)
    cpu = []
    for _ in range(3):
        c0 = time.process_time()
        found = detect(pos, vel, alt, vs, params)
        cpu.append(time.process_time() - c0)
    return {"cpu_s": sorted(cpu)[1], "conflicts": len(found), "candidates": found.candidates,
            "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _run(code: Path, *argv: str) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=f"{code}:{ROOT / 'bench'}")
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_airspace.py"), *argv], cwd=code, env=env,
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"{argv} under {code} failed:\n{out.stderr[-3000:]}")
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", default="5000,10000,30000")
    ap.add_argument("--duration-s", type=float, default=30.0)
    ap.add_argument("--sparse", type=int, default=100_000)
    ap.add_argument("--throughput", type=int, default=1000)
    ap.add_argument("--before", default=BEFORE)
    ap.add_argument("--section", default=SECTION)
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--measure-replay", nargs=2, metavar=("TLOG", "TOML"), help=argparse.SUPPRESS)
    ap.add_argument("--measure-throughput", nargs=2, metavar=("TLOG", "TOML"), help=argparse.SUPPRESS)
    ap.add_argument("--measure-detect", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure_replay:
        print(json.dumps(measure_replay(*args.measure_replay)))
        return
    if args.measure_detect:
        print(json.dumps(measure_detect(args.measure_detect)))
        return
    if args.measure_throughput:
        print(json.dumps(measure_throughput(*args.measure_throughput)))
        return
    sys.path.insert(0, str(ROOT))
    from sitl_fixtures.airspace import busy_airspace, config_toml
    from sitl_fixtures.record import record_tlog

    before_load = load()
    rows, det_rows, tp_rows = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        old = work / "before"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(old), args.before], cwd=ROOT, check=True)
        try:
            toml = work / "busy.toml"
            text = config_toml()
            assert "[input]" not in text
            toml.write_text(text + "\n[input]\nmax_tracks = 100000  # the default holds 10,000\n")
            for n in [int(x) for x in args.tracks.split(",") if x]:
                tlog = work / f"busy{n}.tlog"
                record_tlog(busy_airspace(n, seed=1, duration_s=args.duration_s), tlog)
                res = {name: _run(code, "--measure-replay", str(tlog), str(toml))
                       for name, code in (("before", old), ("after", ROOT))}
                tlog.unlink()
                for name, r in res.items():
                    log_s = max(r["cycles"], 1)
                    rest = r["cycle_s"] - r["detect_s"]
                    rows.append(f"| {n:,} | {name} | {r['active']:,.0f} | {r['records']:,} | {r['events']:,} | "
                                f"{r['cpu_s']:.1f} | "
                                f"{r['cpu_s'] / log_s:.3f} | {r['detect_s'] / log_s:.3f} | {rest / log_s:.3f} | "
                                f"{rest / max(r['detect_s'], 1e-9):.2f} | {r['records'] / r['cpu_s'] / 1e3:.0f} | "
                                f"{r['rss_mib']:.0f} |")
                    print(rows[-1], flush=True)
            for name, code in (("before", old), ("after", ROOT)) if args.sparse else ():
                r = _run(code, "--measure-detect", str(args.sparse))
                det_rows.append(f"| {args.sparse:,} | {name} | {r['candidates']:,} | {r['conflicts']:,} | "
                                f"{r['cpu_s']:.3f} | {r['rss_mib']:.0f} |")
                print(det_rows[-1], flush=True)
            if args.throughput:
                tlog = work / "sparse.tlog"
                record_tlog(busy_airspace(args.throughput, seed=2, side_m=100_000.0, duration_s=300.0), tlog)
                for name, code in (("before", old), ("after", ROOT)):
                    r = _run(code, "--measure-throughput", str(tlog), str(toml))
                    per = f"{r['replay_per_record'] / 1e3:,.0f}k" if "replay_per_record" in r else "-"
                    tp_rows.append(f"| {args.throughput:,} | {name} | {r['records']:,} | {r['replay'] / 1e3:,.0f}k | "
                                   f"{per} | {r['decode'] / 1e3:,.0f}k |")
                    print(tp_rows[-1], flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, check=False)
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    dirty = subprocess.run(["git", "status", "--porcelain", "gcs", "adapters"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    text = "\n".join([
        args.section, "",
        f"`python bench/bench_airspace.py --tracks {args.tracks} --duration-s {args.duration_s:g} --before "
        f"{args.before}`, {datetime.date.today().isoformat()}, {machine('numpy', 'pymavlink')}. *before* is commit "
        f"{args.before}, *after* {rev.strip()}{' with uncommitted changes' if dirty else ''}, each in its own process "
        f"on the same logs. Load average {before_load} before, {load()} after.", "",
        "Busy traffic (`sitl_fixtures/airspace.py`, seed 1: straight-line ADS-B tracks over a 40 km square, 500 m / "
        f"120 s zone, one report a second per track; `input.max_tracks` 100,000), {args.duration_s:g} s of log, "
        "replayed whole as "
        "`gcs replay LOG --json > /dev/null` runs it. CPU per second of log = CPU of one 1 Hz cycle with its "
        "second of input; *rest / detection* is the per-cycle work after detection (lifecycle, events) over "
        "detection's.", "",
        "| tracks | code | conflicts held (last 10 cycles) | records | events | CPU s | CPU per s of log | "
        "detection per s | rest of the cycle per s | rest / detection | k records/s (CPU) | peak RSS MiB |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |", *rows, "",
        *([f"Detection alone, {args.sparse:,} tracks uniform over a 100 km square (0-30 m/s, altitude 0-1500 m, "
           "+-5 m/s vertically), 500 m / 100 m / 120 s zone, median of 3 calls (CPU):", "",
           "| tracks | code | candidates | conflicts | `detect` CPU s | peak RSS MiB |",
           "| ---: | --- | ---: | ---: | ---: | ---: |", *det_rows, ""] if det_rows else []),
        *([f"Throughput: {args.throughput:,} sparse tracks (busy traffic over a 100 km square, seed 2, 300 s of log), "
           "records per CPU second. *Whole replay* as `gcs replay LOG --json > /dev/null` runs it; *per-record* the "
           "same with `array_decode=False`; *decode stage* the reader and translation alone (after: blocks framed "
           "and CRC-checked in compiled code, decoded as structured arrays into position columns, the other rows "
           "one by one; before: the reader and the per-message translator).", "",
           "| tracks | code | records | whole replay | per-record path | decode stage |",
           "| ---: | --- | ---: | ---: | ---: | ---: |", *tp_rows, ""] if tp_rows else [])])
    emit(args.section, text, args.write)


if __name__ == "__main__":
    main()
