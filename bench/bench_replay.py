"""End-to-end replay figures: a canned tlog through the whole daemon pipeline at ``--speed max``.

    python bench/bench_replay.py [--repeat R] [--write]

Reader -> translator -> track store -> detection every cycle -> lifecycle -> (plans) ->
JSON lines into a null sink, in one process; best of ``--repeat`` in CPU time.
``--write`` replaces the ``## Replay`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import io
import time

from benchdoc import emit, load, machine

from adapters.output import JsonLinesSink
from adapters.runner import replay
from gcs.config import load_config
from gcs.counters import Counters
from sitl_fixtures.make_logs import CANNED

SECTION = "## Replay"
LOG = {c.name: c for c in CANNED}


def run(name: str, repeat: int) -> tuple[float, float, dict[str, int]]:
    cfg = load_config(LOG[name].config_path.read_text())
    best_cpu, best_wall, summary = float("inf"), float("inf"), {}
    for _ in range(repeat):
        out = io.StringIO()
        c0, w0 = time.process_time(), time.perf_counter()
        summary = replay(LOG[name].tlog_path, cfg, Counters(), [JsonLinesSink(out)])
        best_cpu = min(best_cpu, time.process_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - w0)
        summary["events"] = out.getvalue().count("\n")
    return best_cpu, best_wall, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    before = load()
    rows = []
    for name, what in (("seed4", "Table 1, 4 UAVs in the fleet, 1800 s (plans included)"),
                       ("busy", "22 vehicles + 296 ADS-B targets, 120 s, detection only")):
        cpu, wall, s = run(name, args.repeat)
        rows.append(f"| `{name}.tlog`: {what} | {s['records']:,} | {s['cycles']:,} | {s['events']:,} | "
                    f"{cpu:.2f} | {wall:.2f} | {s['records'] / cpu / 1e3:.0f} | {s['cycles'] / cpu:,.0f} |")
    text = "\n".join([
        SECTION, "",
        f"`python bench/bench_replay.py --repeat {args.repeat}` (best of {args.repeat}), "
        f"{datetime.date.today().isoformat()}, {machine('numpy', 'pymavlink')}. Load average {before} before, "
        f"{load()} after.", "",
        "| log | records | cycles | events | CPU s | wall s | k records/s (CPU) | cycles/s (CPU) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |", *rows, "",
        "The whole pipeline, as `gcs replay LOG --speed max --json` runs it, minus process start-up and "
        "terminal output.", ""])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
