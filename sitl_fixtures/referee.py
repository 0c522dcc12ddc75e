"""The independent referee of closed-loop runs: judges the simulator's own truth file.

``python -m sitl_fixtures.sim ... --truth-out run.jsonl`` writes what really happened
(:mod:`sitl_fixtures.truthlog`); this module reads it back and answers what a closed-loop test
asks: how close did any two tracks come (exactly, in continuous time), who arrived, in which
mode did each vehicle end, which commands reached which systems.  It imports nothing from
``gcs`` (nor from the simulator): a referee that shares no code with what it judges.

Exactness.  A track's positions are linear between consecutive state samples (the simulator's
velocity is constant within a tick).  For a pair, both tracks are resampled onto the union of
their sample times within the common interval; on each sub-interval their difference is linear,
so the closest horizontal approach is the minimum of a quadratic, found in closed form — also
when it falls between samples.  With ``max_vertical_m`` only the parts of each sub-interval where
the altitudes differ by less than that count (the vertical difference is linear there too).

CLI: ``python -m sitl_fixtures.referee RUN.jsonl [--max-vertical-m 30] [--json]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TrackSamples:
    """One id's state samples: times (s, increasing) and positions (m east / north, altitude)."""

    t_s: FloatArray
    e_m: FloatArray
    n_m: FloatArray
    alt_m: FloatArray
    modes: tuple[str | None, ...] = ()

    def at(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Positions at ``t_s`` (inside the sampled span), linear between samples."""
        return (np.interp(t_s, self.t_s, self.e_m), np.interp(t_s, self.t_s, self.n_m),
                np.interp(t_s, self.t_s, self.alt_m))


@dataclass(frozen=True)
class RunTruth:
    """A truth file read back: its header, every id's samples, every event in file order."""

    header: dict[str, Any]
    tracks: dict[str, TrackSamples]
    events: list[dict[str, Any]] = field(default_factory=list)
    bad_lines: int = 0  # lines that were not JSON objects (e.g. the last one of a killed run)

    @property
    def vehicles(self) -> list[str]:
        return [v["id"] for v in self.header.get("vehicles", [])]

    @property
    def traffic(self) -> list[str]:
        return [t["id"] for t in self.header.get("traffic", [])]

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("kind") == kind]


@dataclass(frozen=True)
class Closest:
    """The smallest horizontal distance between ``a`` and ``b`` (a < b), at sim time ``t_s``."""

    distance_m: float
    t_s: float
    a: str
    b: str


def load_truth(path: str | Path) -> RunTruth:
    """Read a truth file; a line that is not a JSON object is counted in ``bad_lines`` and skipped."""
    header: dict[str, Any] = {}
    rows: dict[str, list[tuple[float, float, float, float, str | None]]] = {}
    events: list[dict[str, Any]] = []
    bad = 0
    with Path(path).open(encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                bad += 1
                continue
            if not isinstance(doc, dict):
                bad += 1
                continue
            kind = doc.get("kind")
            if kind == "header":
                header = doc
            elif kind == "state":
                try:
                    rows.setdefault(str(doc["id"]), []).append(
                        (float(doc["t_s"]), float(doc["e"]), float(doc["n"]), float(doc["alt"]), doc.get("mode")))
                except (KeyError, TypeError, ValueError):
                    bad += 1
            else:
                events.append(doc)
    tracks = {}
    for track_id, samples in rows.items():
        samples.sort(key=lambda r: r[0])
        dedup: list[tuple[float, float, float, float, str | None]] = []
        for r in samples:  # a repeated time keeps its last sample
            if dedup and dedup[-1][0] == r[0]:
                dedup[-1] = r
            else:
                dedup.append(r)
        tracks[track_id] = TrackSamples(np.array([r[0] for r in dedup]), np.array([r[1] for r in dedup]),
                                        np.array([r[2] for r in dedup]), np.array([r[3] for r in dedup]),
                                        tuple(r[4] for r in dedup))
    return RunTruth(header, tracks, events, bad)


def _span(a: TrackSamples, b: TrackSamples, t0_s: float | None, t1_s: float | None) -> FloatArray | None:
    lo = max(a.t_s[0], b.t_s[0], -np.inf if t0_s is None else t0_s)
    hi = min(a.t_s[-1], b.t_s[-1], np.inf if t1_s is None else t1_s)
    if hi < lo:
        return None
    times = np.concatenate([a.t_s, b.t_s, [lo, hi]])
    return np.unique(times[(times >= lo) & (times <= hi)])


def pair_distances(truth: RunTruth, a: str, b: str) -> tuple[FloatArray, FloatArray]:
    """Horizontal distance between ``a`` and ``b`` at every sample time of either (for plots)."""
    ta, tb = truth.tracks[a], truth.tracks[b]
    times = _span(ta, tb, None, None)
    if times is None:
        return np.array([]), np.array([])
    ea, na, _ = ta.at(times)
    eb, nb, _ = tb.at(times)
    return times, np.hypot(eb - ea, nb - na)


def closest_approach(truth: RunTruth, a: str, b: str, t0_s: float | None = None, t1_s: float | None = None,
                     max_vertical_m: float | None = None) -> Closest | None:
    """The exact closest horizontal approach of two tracks over their common time (within [t0, t1]);
    with ``max_vertical_m``, only while their altitudes differ by less.  None: no common time (or
    never that close vertically)."""
    if a > b:
        a, b = b, a
    ta, tb = truth.tracks[a], truth.tracks[b]
    times = _span(ta, tb, t0_s, t1_s)
    if times is None:
        return None
    ea, na, za = ta.at(times)
    eb, nb, zb = tb.at(times)
    x, y, z = eb - ea, nb - na, zb - za
    if len(times) == 1:
        if max_vertical_m is not None and abs(z[0]) >= max_vertical_m:
            return None
        return Closest(float(np.hypot(x[0], y[0])), float(times[0]), a, b)
    x0, y0, z0 = x[:-1], y[:-1], z[:-1]
    dx, dy, dz = np.diff(x), np.diff(y), np.diff(z)
    lo, hi = np.zeros_like(x0), np.ones_like(x0)
    if max_vertical_m is not None:  # the part of [0, 1] where |z0 + dz s| < D_ver
        with np.errstate(divide="ignore", invalid="ignore"):
            s1, s2 = (-max_vertical_m - z0) / dz, (max_vertical_m - z0) / dz
        flat, inside = dz == 0.0, np.abs(z0) < max_vertical_m
        lo = np.where(flat, np.where(inside, 0.0, np.inf), np.maximum(0.0, np.minimum(s1, s2)))
        hi = np.where(flat, np.where(inside, 1.0, -np.inf), np.minimum(1.0, np.maximum(s1, s2)))
    ok = lo <= hi
    if not np.any(ok):
        return None
    vv = dx * dx + dy * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(vv > 0.0, -(x0 * dx + y0 * dy) / vv, 0.0)
    s = np.clip(s, np.where(ok, lo, 0.0), np.where(ok, hi, 1.0))
    d = np.hypot(x0 + dx * s, y0 + dy * s)
    d = np.where(ok, d, np.inf)
    k = int(np.argmin(d))
    t = times[k] + s[k] * (times[k + 1] - times[k])
    return Closest(float(d[k]), float(t), a, b)


def min_separation(truth: RunTruth, ids: Collection[str] | None = None, t0_s: float | None = None,
                   t1_s: float | None = None, max_vertical_m: float | None = None,
                   pairs: Iterable[tuple[str, str]] | None = None) -> Closest | None:
    """The closest approach over every pair of ``ids`` (default: every id in the file), or over ``pairs``."""
    if pairs is None:
        chosen = sorted(truth.tracks if ids is None else (i for i in ids if i in truth.tracks))
        pairs = itertools.combinations(chosen, 2)
    best: Closest | None = None
    for a, b in pairs:
        c = closest_approach(truth, a, b, t0_s, t1_s, max_vertical_m)
        if c is not None and (best is None or c.distance_m < best.distance_m):
            best = c
    return best


def arrivals(truth: RunTruth) -> dict[str, float]:
    """Sim time of each vehicle's first ``mission_complete`` (vehicles that never completed are absent)."""
    out: dict[str, float] = {}
    for e in truth.of_kind("mission_complete"):
        out.setdefault(str(e["id"]), float(e["t_s"]))
    return out


def final_modes(truth: RunTruth) -> dict[str, str]:
    """Each vehicle's last reported mode (its last mode event)."""
    out: dict[str, str] = {}
    for e in truth.of_kind("mode"):
        out[str(e["id"])] = str(e["mode"])
    return out


def received(truth: RunTruth, msg: str | None = None, command: int | None = None,
             target_system: int | None = None) -> list[dict[str, Any]]:
    """The ``received`` events, filtered by message name, command number and target system."""
    return [e for e in truth.of_kind("received")
            if (msg is None or e.get("msg") == msg) and (command is None or e.get("command") == command)
            and (target_system is None or e.get("target_system") == target_system)]


def summary(truth: RunTruth, max_vertical_m: float | None = None) -> dict[str, Any]:
    worst = min_separation(truth, max_vertical_m=max_vertical_m)
    return {
        "scenario": truth.header.get("scenario"),
        "min_separation": None if worst is None else {"distance_m": round(worst.distance_m, 3),
                                                      "t_s": round(worst.t_s, 3), "a": worst.a, "b": worst.b},
        "arrivals": arrivals(truth),
        "final_modes": final_modes(truth),
        "received": len(truth.of_kind("received")),
        "bad_lines": truth.bad_lines,
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl_fixtures.referee", description=__doc__.split("\n\n")[0])
    ap.add_argument("truth", help="truth JSON lines written by the simulator's --truth-out")
    ap.add_argument("--max-vertical-m", type=float, help="count closeness only within this altitude difference")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    a = ap.parse_args(argv)
    try:
        truth = load_truth(a.truth)
    except OSError as exc:
        print(f"referee: reading {a.truth}: {exc}", file=sys.stderr)
        return 2
    doc = summary(truth, a.max_vertical_m)
    if a.json:
        print(json.dumps(doc))
        return 0
    worst = doc["min_separation"]
    print("min separation: " + ("none (no common time)" if worst is None else
                                f"{worst['distance_m']} m between {worst['a']} and {worst['b']} at t = {worst['t_s']} s"))
    for vid in truth.vehicles:
        arrived = doc["arrivals"].get(vid)
        print(f"{vid}: {'arrived at t = ' + format(arrived, '.2f') + ' s' if arrived is not None else 'not arrived'}, "
              f"final mode {doc['final_modes'].get(vid, '?')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
