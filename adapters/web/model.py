"""The view's model: the station's JSON objects in, one frame per cycle out (``docs/view.md``).

:class:`ViewModel` reads only what every reader of the station reads: the event objects of
``--json``, the track samples and the health sample (:mod:`adapters.feed`).  A local view
feeds it from each cycle's view, a remote view (``gcs view``) from the station's Zenoh keys,
so both draw the same picture from the same objects.  Pure: no clock, no I/O; the frame's
time is the health sample's (the run's clock, the log's in replay).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from adapters.feed import FeedState

FRAME_SCHEMA = 1
ALARMS_KEPT = 20
TRAIL_TRACKS_MAX = 500  # above this many tracks, frames carry no trails (they would dwarf the rest)
PLANNED_SUBSTEPS = 4  # planned distances per plan step (the plan's motion is linear within a step: exact there)


@dataclass(frozen=True)
class ViewOptions:
    """What the operator chose for the picture (``[view]``): rings (empty: automatic), tiles, trails."""

    range_rings_m: tuple[float, ...] = ()
    tile_url: str = ""
    trail_s: float = 60.0


def nice_rings(r_max_m: float, n: int = 5) -> list[float]:
    """``n`` evenly spaced rings, the step 1, 2, 2.5 or 5 x 10^k, the outermost at or beyond ``r_max_m``."""
    want = max(r_max_m, 10.0) / n
    k = 10.0 ** math.floor(math.log10(want))
    step = next(m * k for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * k >= want - 1e-9)
    return [round(step * i, 6) for i in range(1, n + 1)]


def _r(x: float, nd: int = 1) -> float:
    return round(float(x), nd)


class ViewModel:
    """One station's picture, updated from its objects; :meth:`on_health` closes a cycle and
    returns its frame (a ``dict``, ``docs/view.md``)."""

    def __init__(self, mode: str, station: str, options: ViewOptions = ViewOptions()) -> None:
        self.mode, self.station, self.options = mode, station, options
        self.feed = FeedState()
        self.tracks: dict[str, dict[str, Any]] = {}
        self.trails: dict[str, deque[tuple[float, float, float]]] = {}
        self.first_seen: dict[tuple[str, str], float] = {}
        self.alarms: deque[dict[str, Any]] = deque(maxlen=ALARMS_KEPT)
        self.info: dict[str, Any] = {}
        self.vehicles: list[dict[str, Any]] = []
        self.seq = 0
        self._cluster: tuple[str, ...] = ()
        self._cluster_plan: dict[str, Any] | None = None
        self._series: dict[tuple[str, str], tuple[list[float], list[float]]] = {}
        self._planned: list[dict[str, Any]] = []  # the cluster plan's pairwise distances (made once per plan)

    # -- input ------------------------------------------------------------------------------
    def on_event(self, d: Mapping[str, Any]) -> None:
        kind = d.get("event")
        self.feed.on_event(d)
        if kind == "conflict":
            self.first_seen.setdefault((d["a"], d["b"]), float(d["time"]))
        elif kind == "conflict_cleared":
            self.first_seen.pop((d["a"], d["b"]), None)
        elif kind == "track_lost":
            self.tracks.pop(d["track"], None)
            self.trails.pop(d["track"], None)
        elif kind == "alarm":
            self.alarms.append(dict(d))
        elif kind == "plan":
            cluster = tuple(d["cluster"])
            if cluster != self._cluster:
                self._cluster, self._series = cluster, {}
            self._cluster_plan = dict(d)
            self._planned = _planned_distances(d)

    def on_track(self, d: Mapping[str, Any]) -> None:
        tid = d["track"]
        self.tracks[tid] = dict(d)
        trail = self.trails.get(tid)
        if trail is None:
            trail = self.trails[tid] = deque()
        t = float(d["time"])
        if not trail or t > trail[-1][0]:
            trail.append((t, float(d["east_m"]), float(d["north_m"])))
        while trail and trail[0][0] < t - self.options.trail_s:
            trail.popleft()

    def on_tracks(self, samples: Iterable[Mapping[str, Any]]) -> None:
        for d in samples:
            self.on_track(d)

    def on_health(self, d: Mapping[str, Any]) -> dict[str, Any]:
        """The cycle at ``d['time']`` is complete: its frame."""
        self.info = dict(d.get("station") or {})
        self.vehicles = list(d.get("vehicles") or [])
        commanded = {v["id"] for v in self.vehicles if v.get("commanded")}
        self.feed.retire(commanded)
        self.seq += 1
        return self._frame(float(d["time"]), d, commanded)

    # -- output -----------------------------------------------------------------------------
    def _frame(self, t: float, health: Mapping[str, Any], commanded: set[str]) -> dict[str, Any]:
        fleet_ids = {v["id"] for v in self.vehicles if v.get("in_fleet")}
        conflicts = self._conflicts(t)
        in_conflict = {x for c in conflicts for x in (c["a"], c["b"])}
        with_trails = len(self.tracks) <= TRAIL_TRACKS_MAX
        tracks = []
        for tid in sorted(self.tracks):
            s = self.tracks[tid]
            role = "commanded" if tid in commanded else "fleet" if tid in fleet_ids else "traffic"
            trail = [[_r(e), _r(n)] for _, e, n in self.trails.get(tid, ())] if with_trails else []
            tracks.append({"id": tid, "callsign": s.get("callsign"), "east_m": _r(s["east_m"]),
                           "north_m": _r(s["north_m"]), "alt_m": _r(s["alt_m"]),
                           "vel_east_mps": _r(s["vel_east_mps"], 2), "vel_north_mps": _r(s["vel_north_mps"], 2),
                           "source": s.get("source"), "role": role, "in_conflict": tid in in_conflict,
                           "trail_m": trail})
        # Automatic rings follow this frame's farthest track (a nice step: they move rarely), so that any
        # two views of the same cycle draw the same rings, whenever they started.
        r_far = max((math.hypot(s["east_m"], s["north_m"]) for s in self.tracks.values()), default=0.0)
        rings = list(self.options.range_rings_m) or nice_rings(r_far)
        plans = self._plans(t)
        return {
            "kind": "frame", "schema": FRAME_SCHEMA, "station": self.info.get("name", self.station),
            "mode": self.mode, "time": round(t, 3), "seq": self.seq, "origin": self.info.get("origin"),
            "view": {"range_rings_m": rings, "separation_m": self.info.get("horizontal_separation_m"),
                     "plan_separation_m": self.info.get("plan_separation_m"),
                     "tile_url": self.options.tile_url or None, "trail_s": self.options.trail_s},
            "sector": self._sector(),
            "tracks": tracks,
            "conflicts": conflicts,
            "plans": plans,
            "alarms": list(self.alarms),
            "fleet": [v for v in self.vehicles if v.get("in_fleet")],
            "distances": self._distances(t, plans),
            "health": {"cycle_s": health.get("cycle_s"), "tracks": health.get("tracks", len(tracks)),
                       "conflicts": health.get("conflicts", len(conflicts))},
            "counters": dict(health.get("counters") or {}),
        }

    def _conflicts(self, t: float) -> list[dict[str, Any]]:
        out = []
        for c in self.feed.open_conflicts():
            at = float(c["time"])
            a, b = self.tracks.get(c["a"]), self.tracks.get(c["b"])
            t_cpa = at + float(c["t_cpa_s"])
            row = {"a": c["a"], "b": c["b"], "confirmed": bool(c["confirmed"]),
                   "t_in_s": _r(at + float(c["t_in_s"]) - t), "t_out_s": _r(at + float(c["t_out_s"]) - t),
                   "t_cpa_s": _r(t_cpa - t), "d_cpa_m": _r(c["d_cpa_m"]),
                   "cpa_a_m": _at(a, t_cpa), "cpa_b_m": _at(b, t_cpa),
                   "since": self.first_seen.get((c["a"], c["b"]), at)}
            out.append(row)
        out.sort(key=lambda r: (r["t_in_s"], r["d_cpa_m"], r["a"], r["b"]))
        return out

    def _plans(self, t: float) -> list[dict[str, Any]]:
        out = []
        for p in self.feed.active_plans():
            steps = len(p["uavs"][0]["speed_mps"]) if p.get("uavs") else 0
            start = float(p.get("start") or p["time"])
            step_s = float(p["step_s"])
            current = None if t < start else min(steps, int((t - start) // step_s))
            out.append({"id": _plan_id(p), "cluster": list(p["cluster"]),
                        "reason": p.get("reason"), "feasible": p.get("feasible"), "start": start,
                        "step_s": step_s, "steps": steps, "current_step": current,
                        "uavs": [{"id": u["id"], "path_m": u["path_m"]} for u in p.get("uavs", ())]})
        return out

    def _sector(self) -> dict[str, Any] | None:
        v = self.info.get("sector_deg") or []
        origin = self.info.get("origin")
        if not v or origin is None:
            return None
        if len(v) == 4:  # a lat/lon box
            v = [v[0], v[1], v[0], v[3], v[2], v[3], v[2], v[1]]
        lat0, lon0 = math.radians(origin["lat_deg"]), origin["lon_deg"]
        # Display only: a local equirectangular approximation (the page draws tiles the same way).
        r = 6_371_008.8
        poly = [[_r(math.radians(v[k + 1] - lon0) * r * math.cos(lat0)), _r(math.radians(v[k] - origin["lat_deg"]) * r)]
                for k in range(0, len(v), 2)]
        return {"polygon_m": poly}

    def _distances(self, t: float, plans: list[dict[str, Any]]) -> dict[str, Any] | None:
        plan = self._cluster_plan
        if plan is None:
            return None
        members = list(self._cluster)
        t0 = float(plan["time"])
        for i, a in enumerate(members):
            for b in members[i + 1:]:
                sa, sb = self.tracks.get(a), self.tracks.get(b)
                if sa is None or sb is None:
                    continue
                ts, ds = self._series.setdefault((a, b), ([], []))
                if not ts or t - t0 > ts[-1]:
                    ts.append(_r(t - t0, 2))
                    ds.append(_r(math.hypot(sa["east_m"] - sb["east_m"], sa["north_m"] - sb["north_m"])))
        active = any(p["id"] == _plan_id(plan) for p in plans)
        return {"cluster": members, "plan": plan.get("plan_id"), "active": active, "t0": t0,
                "separation_m": self.info.get("plan_separation_m"), "alert_m": self.info.get("horizontal_separation_m"),
                "series": [{"a": a, "b": b, "t_s": ts, "d_m": ds} for (a, b), (ts, ds) in sorted(self._series.items())],
                "planned": self._planned}


def _at(s: Mapping[str, Any] | None, t: float) -> list[float] | None:
    """Where the track of sample ``s`` is at ``t`` at its present velocity (None without a sample)."""
    if s is None:
        return None
    dt = t - float(s["time"])
    return [_r(s["east_m"] + s["vel_east_mps"] * dt), _r(s["north_m"] + s["vel_north_mps"] * dt)]


def _plan_id(p: Mapping[str, Any]) -> str:
    return str(p.get("plan_id") or "+".join(p["cluster"]))


def _planned_distances(plan: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Each pair's planned distance, :data:`PLANNED_SUBSTEPS` points a step (the plan's motion is linear
    within a step), times in seconds from the plan's ``time``."""
    members = list(plan["cluster"])
    paths = {u["id"]: u["path_m"] for u in plan.get("uavs", ())}
    t0 = float(plan["time"])
    start, step_s = float(plan.get("start") or t0), float(plan["step_s"])
    planned = []
    for i, a in enumerate(members):
        for b in members[i + 1:]:
            if a not in paths or b not in paths:
                continue
            pts_t, pts_d = [], []
            pa, pb = paths[a], paths[b]
            n = min(len(pa), len(pb))
            for j in range(n - 1):
                for k in range(PLANNED_SUBSTEPS + (j == n - 2)):
                    f = k / PLANNED_SUBSTEPS
                    dx = (pa[j][0] + (pa[j + 1][0] - pa[j][0]) * f) - (pb[j][0] + (pb[j + 1][0] - pb[j][0]) * f)
                    dy = (pa[j][1] + (pa[j + 1][1] - pa[j][1]) * f) - (pb[j][1] + (pb[j + 1][1] - pb[j][1]) * f)
                    pts_t.append(_r(start - t0 + (j + f) * step_s, 2))
                    pts_d.append(_r(math.hypot(dx, dy)))
            planned.append({"a": a, "b": b, "t_s": pts_t, "d_m": pts_d})
    return planned
