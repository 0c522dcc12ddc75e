"""Ground truth: the exact conflict intervals of every pair of tracks of a scenario.

Two tracks are in conflict while their horizontal distance (east/north in the local
frame) is below ``D_hor`` *and* their altitude difference is below ``D_ver``; the zone
is open, so exactly ``D`` apart is not a conflict.  Motion is piecewise linear, so on
each piece between breakpoints the relative motion is linear and the interval is the
root interval of a quadratic (horizontal) intersected with that of a linear function
(vertical) — no sampling.  Intervals that touch across a breakpoint are merged.

CLI: ``python -m sitl_fixtures.truth SCENARIO.toml --d-hor-m 1000 --d-ver-m 100``
prints the truth JSON (see :meth:`Truth.to_json`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from gcs.errors import GcsError
from sitl_fixtures.motion import Leg, Motion
from sitl_fixtures.scenario import Scenario, load_scenario

_MERGE_GAP_S = 1e-9


@dataclass(frozen=True, slots=True)
class TrueConflict:
    """One conflict interval of tracks ``a`` < ``b``; times in simulation seconds."""

    a: str
    b: str
    t_in_s: float
    t_out_s: float
    t_cpa_s: float  # time of the smallest horizontal distance within [t_in, t_out]
    d_cpa_m: float  # that distance
    open_at_start: bool  # already in conflict when the log starts (t_in clipped)
    open_at_end: bool  # still in conflict when the log ends (t_out clipped)


@dataclass(frozen=True)
class Truth:
    """Every conflict of a scenario over ``[0, duration_s]`` for one protection zone."""

    scenario: str
    start_unix_s: float
    duration_s: float
    horizontal_separation_m: float
    vertical_separation_m: float
    tracks: tuple[str, ...]
    conflicts: tuple[TrueConflict, ...]

    def pairs(self) -> set[tuple[str, str]]:
        return {(c.a, c.b) for c in self.conflicts}

    def to_json(self) -> str:
        """JSON with absolute UNIX times: ``{..., "conflicts": [{"a", "b", "t_in_unix_s", ...}]}``."""
        t0 = self.start_unix_s
        doc = {
            "scenario": self.scenario,
            "start_unix_s": t0,
            "end_unix_s": t0 + self.duration_s,
            "horizontal_separation_m": self.horizontal_separation_m,
            "vertical_separation_m": self.vertical_separation_m,
            "tracks": list(self.tracks),
            "conflicts": [
                {"a": c.a, "b": c.b, "t_in_unix_s": round(t0 + c.t_in_s, 6), "t_out_unix_s": round(t0 + c.t_out_s, 6),
                 "t_cpa_unix_s": round(t0 + c.t_cpa_s, 6), "d_cpa_m": round(c.d_cpa_m, 3),
                 "open_at_start": c.open_at_start, "open_at_end": c.open_at_end}
                for c in self.conflicts
            ],
        }
        return json.dumps(doc, indent=1) + "\n"


@dataclass(frozen=True, slots=True)
class _Piece:
    """Relative motion of b with respect to a on [ta, tb]: p + v (t - ta)."""

    ta: float
    tb: float
    p: tuple[float, float, float]
    v: tuple[float, float, float]


def _pieces(la: Sequence[Leg], lb: Sequence[Leg], t0: float, t1: float) -> Iterator[_Piece]:
    ma, mb = Motion(la), Motion(lb)
    cuts = sorted({t0, t1} | {leg.t0_s for leg in (*la, *lb) if t0 < leg.t0_s < t1})
    for ta, tb in itertools.pairwise(cuts):
        sa, sb = ma.state_at(ta), mb.state_at(ta)
        yield _Piece(ta, tb, (sb.east_m - sa.east_m, sb.north_m - sa.north_m, sb.alt_m - sa.alt_m),
                     (sb.ve_mps - sa.ve_mps, sb.vn_mps - sa.vn_mps, sb.vu_mps - sa.vu_mps))


def _inside(pc: _Piece, d_hor: float, d_ver: float) -> tuple[float, float] | None:
    """The open sub-interval of the piece where both separations are violated, if any."""
    (px, py, pz), (vx, vy, vz) = pc.p, pc.v
    lo, hi = 0.0, pc.tb - pc.ta
    a, b, c = vx * vx + vy * vy, px * vx + py * vy, px * px + py * py - d_hor * d_hor
    if a == 0.0:
        if c >= 0.0:
            return None
    else:
        disc = b * b - a * c
        if disc <= 0.0:
            return None
        root = math.sqrt(disc)
        lo, hi = max(lo, (-b - root) / a), min(hi, (-b + root) / a)
    if vz == 0.0:
        if abs(pz) >= d_ver:
            return None
    else:
        z1, z2 = sorted(((-d_ver - pz) / vz, (d_ver - pz) / vz))
        lo, hi = max(lo, z1), min(hi, z2)
    return (pc.ta + lo, pc.ta + hi) if lo < hi else None


def _closest(pc: _Piece, t_lo: float, t_hi: float) -> tuple[float, float]:
    """(time, horizontal distance) of the closest approach on the piece within [t_lo, t_hi]."""
    (px, py, _), (vx, vy, _) = pc.p, pc.v
    a = vx * vx + vy * vy
    tau = 0.0 if a == 0.0 else -(px * vx + py * vy) / a
    tau = min(max(tau, t_lo - pc.ta), t_hi - pc.ta)
    return pc.ta + tau, math.hypot(px + vx * tau, py + vy * tau)


def pair_conflicts(a: str, b: str, la: Sequence[Leg], lb: Sequence[Leg], t0_s: float, t1_s: float,
                   d_hor_m: float, d_ver_m: float) -> list[TrueConflict]:
    """The conflict intervals of one pair over ``[t0_s, t1_s]``."""
    spans: list[list[float]] = []  # [t_in, t_out, t_cpa, d_cpa]
    for pc in _pieces(la, lb, t0_s, t1_s):
        hit = _inside(pc, d_hor_m, d_ver_m)
        if hit is None:
            continue
        t_cpa, d_cpa = _closest(pc, *hit)
        if spans and hit[0] - spans[-1][1] <= _MERGE_GAP_S:
            last = spans[-1]
            last[1] = hit[1]
            if d_cpa < last[3]:
                last[2], last[3] = t_cpa, d_cpa
        else:
            spans.append([hit[0], hit[1], t_cpa, d_cpa])
    return [TrueConflict(a, b, s[0], s[1], s[2], s[3], s[0] <= t0_s, s[1] >= t1_s) for s in spans]


Box = tuple[float, float, float, float, float, float]  # east, north, altitude: min, max


def _bbox(legs: Sequence[Leg], t0: float, t1: float) -> Box:
    m = Motion(legs)
    times = [t0, t1, *(leg.t0_s for leg in legs if t0 < leg.t0_s < t1)]
    states = [m.state_at(t) for t in times]
    es, ns, zs = [s.east_m for s in states], [s.north_m for s in states], [s.alt_m for s in states]
    return min(es), max(es), min(ns), max(ns), min(zs), max(zs)


def _pair_if_near(ta: tuple[str, Sequence[Leg]], tb: tuple[str, Sequence[Leg]], ba: Box, bb: Box, t0_s: float,
                  t1_s: float, d_hor_m: float, d_ver_m: float) -> list[TrueConflict]:
    if (bb[0] - ba[1] >= d_hor_m or ba[0] - bb[1] >= d_hor_m or bb[2] - ba[3] >= d_hor_m
            or ba[2] - bb[3] >= d_hor_m or bb[4] - ba[5] >= d_ver_m or ba[4] - bb[5] >= d_ver_m):
        return []  # the boxes swept over the interval are already separated
    (ida, la), (idb, lb) = sorted((ta, tb), key=lambda track: track[0])
    return pair_conflicts(ida, idb, la, lb, t0_s, t1_s, d_hor_m, d_ver_m)


def conflicts(tracks: Sequence[tuple[str, Sequence[Leg]]], t0_s: float, t1_s: float, d_hor_m: float,
              d_ver_m: float, others: Sequence[tuple[str, Sequence[Leg]]] = ()) -> list[TrueConflict]:
    """Every conflict among ``tracks`` over ``[t0_s, t1_s]``, and between them and ``others``
    (not among ``others``); sorted by (a, b, t_in), with a < b."""
    boxes = [_bbox(legs, t0_s, t1_s) for _, legs in tracks]
    other_boxes = [_bbox(legs, t0_s, t1_s) for _, legs in others]
    found: list[TrueConflict] = []
    for i, ta in enumerate(tracks):
        for j in range(i + 1, len(tracks)):
            found += _pair_if_near(ta, tracks[j], boxes[i], boxes[j], t0_s, t1_s, d_hor_m, d_ver_m)
        for tb, bb in zip(others, other_boxes, strict=True):
            found += _pair_if_near(ta, tb, boxes[i], bb, t0_s, t1_s, d_hor_m, d_ver_m)
    return sorted(found, key=lambda c: (c.a, c.b, c.t_in_s))


def scenario_truth(s: Scenario, d_hor_m: float, d_ver_m: float, duration_s: float | None = None,
                   start_unix_s: float | None = None) -> Truth:
    """The truth of a scenario over ``[0, duration_s]`` (the scenario's own by default)."""
    duration = s.duration_s if duration_s is None else duration_s
    tracks = s.tracks()
    return Truth(s.name, s.start_unix_s if start_unix_s is None else start_unix_s, duration, d_hor_m, d_ver_m,
                 tuple(tid for tid, _ in tracks), tuple(conflicts(tracks, 0.0, duration, d_hor_m, d_ver_m)))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl_fixtures.truth", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--d-hor-m", type=float, required=True, help="D_hor, horizontal separation (m)")
    ap.add_argument("--d-ver-m", type=float, required=True, help="D_ver, vertical separation (m)")
    ap.add_argument("--duration-s", type=float, help="judge over [0, this] (default: the scenario's)")
    ap.add_argument("--start-unix-s", type=float, help="UNIX time of t = 0 (default: the scenario's)")
    args = ap.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
    except GcsError as exc:
        print(f"truth: {exc}", file=sys.stderr)
        return 2
    truth = scenario_truth(scenario, args.d_hor_m, args.d_ver_m, args.duration_s, args.start_unix_s)
    print(truth.to_json(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
