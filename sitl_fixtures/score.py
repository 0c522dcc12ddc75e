"""Score a gcs event stream against ground truth.

``python -m sitl_fixtures.score EVENTS.jsonl TRUTH.json`` prints the verdict and exits
non-zero when a true conflict was missed, an entry time was off by more than the
tolerance, or a reported conflict matches no true one (a false alarm).

A reported conflict event predicts the interval ``[time + t_in_s, time + t_out_s]``.
A true conflict (from :mod:`sitl_fixtures.truth`) is *reported* when some event of its
pair predicts an interval that overlaps it; its entry error is that of the first such
event (true conflicts already open when the log starts have no entry to compare).
An event whose prediction overlaps no true conflict of its pair is a false alarm, unless
it predicts an entry after the end of the truth window (the log ended first: nothing to
judge it by); those are counted as ``beyond_window``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Score:
    true_conflicts: int = 0
    reported: int = 0
    missed: list[dict[str, Any]] = field(default_factory=list)
    late_or_wrong: list[dict[str, Any]] = field(default_factory=list)  # entry error > tolerance
    false_alarms: list[dict[str, Any]] = field(default_factory=list)
    max_entry_error_s: float = 0.0
    beyond_window: int = 0

    @property
    def ok(self) -> bool:
        return not (self.missed or self.late_or_wrong or self.false_alarms)

    def summary(self) -> str:
        return (f"true conflicts {self.true_conflicts}, reported {self.reported}, missed {len(self.missed)}, "
                f"entry error > tol {len(self.late_or_wrong)}, false alarms {len(self.false_alarms)}, "
                f"max entry error {self.max_entry_error_s:.3f} s, beyond the truth window {self.beyond_window}")


def _pair(a: str, b: str) -> tuple[str, str]:
    return (a, b) if a < b else (b, a)


def score(events: Iterable[Mapping[str, Any]], truth: Mapping[str, Any], tolerance_s: float = 0.3) -> Score:
    by_pair: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for ev in events:
        if ev.get("event") == "conflict":
            by_pair.setdefault(_pair(ev["a"], ev["b"]), []).append(ev)
    true_by_pair: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for c in truth["conflicts"]:
        true_by_pair.setdefault(_pair(c["a"], c["b"]), []).append(c)

    def overlaps(ev: Mapping[str, Any], c: Mapping[str, Any]) -> bool:
        t0, t1 = ev["time"] + ev["t_in_s"], ev["time"] + ev["t_out_s"]
        return t0 <= c["t_out_unix_s"] + tolerance_s and t1 >= c["t_in_unix_s"] - tolerance_s

    s = Score(true_conflicts=len(truth["conflicts"]))
    for pair, conflicts in sorted(true_by_pair.items()):
        for c in conflicts:
            hits = [ev for ev in by_pair.get(pair, []) if overlaps(ev, c)]
            if not hits:
                s.missed.append(dict(c))
                continue
            s.reported += 1
            if c.get("open_at_start"):
                continue
            first = min(hits, key=lambda ev: ev["time"])
            err = abs(first["time"] + first["t_in_s"] - c["t_in_unix_s"])
            s.max_entry_error_s = max(s.max_entry_error_s, err)
            if err > tolerance_s:
                s.late_or_wrong.append({**c, "reported_t_in_unix_s": first["time"] + first["t_in_s"],
                                        "error_s": err})
    end_s = truth.get("end_unix_s", float("inf"))
    for pair, evs in sorted(by_pair.items()):
        for ev in evs:
            if ev["time"] + ev["t_in_s"] > end_s:
                s.beyond_window += 1
            elif not any(overlaps(ev, c) for c in true_by_pair.get(pair, [])):
                s.false_alarms.append(dict(ev))
    return s


def read_events(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("{"):
            out.append(json.loads(line))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_fixtures.score", description=__doc__.splitlines()[0])
    p.add_argument("events", type=Path, help="gcs --json output (JSON lines)")
    p.add_argument("truth", type=Path, help="truth JSON from sitl_fixtures")
    p.add_argument("--tolerance-s", type=float, default=0.3)
    args = p.parse_args(argv)
    s = score(read_events(args.events), json.loads(args.truth.read_text()), args.tolerance_s)
    print(s.summary())
    for kind, items in (("missed", s.missed), ("entry error", s.late_or_wrong), ("false alarm", s.false_alarms)):
        for item in items[:20]:
            print(f"  {kind}: {json.dumps(item)}")
    return 0 if s.ok else 1


if __name__ == "__main__":
    sys.exit(main())
