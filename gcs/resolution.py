"""The resolution seam: a confirmed conflict among fleet vehicles becomes a plan.

:class:`ResolutionHandler` implements :class:`gcs.monitor.ConfirmedConflictHandler`.
In the cycle where pairs become confirmed it

1. groups the active confirmed conflicts into clusters (connected components);
2. for each cluster that holds at least one fleet vehicle and a newly confirmed pair,
   builds a resolver :class:`~gcs.resolver.Problem`: the cluster's fleet vehicles are
   planned; every other track that could come within reach during the plan's horizon
   (ADS-B traffic, vehicles not in the fleet, and fleet vehicles outside the cluster,
   which fly on unperturbed) is an intruder the plan must keep clear of: at constant
   velocity, or, for another station's vehicle with a live published plan (intent,
   :mod:`gcs.intents`), along that plan's path.
   If no conflict-free plan exists that way, the fleet vehicles among those intruders
   join the cluster and the problem is solved again, jointly;
3. solves it and emits a :class:`PlanEvent`.

Frames and angles: positions are the station's ENU metres; the resolver works in the
seed's convention (heading counter-clockwise from +x/east); the plan event carries
both that ``heading_deg`` and the compass ``course_deg`` (clockwise from north) that
MAVLink guidance uses.  A vehicle's goal is its reported position target
(POSITION_TARGET_GLOBAL_INT) when known, otherwise the point it would reach flying on
at its current velocity for the plan's horizon (so the delay is the deviation from its
present course).

Determinism: each plan's seed is derived from the configured seed, the cluster's ids
and the cycle time; in replay no deadline applies (``now_s`` is None), so a replay
reproduces its plans exactly.  Live, ``deadline_s`` bounds each solve and 2 x ``deadline_s``
each cycle's solving.  Replay is bounded the same way by work, counted, not timed
(:mod:`gcs.resolver.work`: separation evaluations): ``replay_solve_evals`` per solve,
``replay_cycle_evals`` and ``replay_cycle_plans`` per cycle, so that a replay is both exact
(the same on every run, at any speed) and bounded.  A solve cut short says ``stop_reason``
"deadline" (live) or "budget" (replay); its plan is checked exactly all the same.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs.config import Config
from gcs.events import Event
from gcs.geodesy import seed_to_compass_deg
from gcs.intents import IntentBook, intent_intruder
from gcs.lifecycle import ActiveConflict
from gcs.model import IntentReport, vehicle_track_id
from gcs.resolver import Hint, Intruder, Plan, Problem, Resolver, UavState, make_resolver
from gcs.tracks import TrackSnapshot

_log = logging.getLogger("gcs.resolution")
_MIN_SOLVE_S = 0.05  # a solve gets at least this much wall time
_MIN_SOLVE_SHARE = 0.05  # replay: a solve gets at least this share of replay_solve_evals (as live: 50 ms of 1 s)

Vec2 = tuple[float, float]


def _r(x: float, nd: int = 3) -> float:
    return round(float(x), nd)


@dataclass(frozen=True, eq=False)
class PlanEvent:
    """A joint escape plan for one conflict cluster, from the cycle at ``time_s``."""

    time_s: float
    cluster: tuple[str, ...]  # the fleet vehicles planned, sorted
    intruders: tuple[str, ...]  # tracks kept clear of, flying on at constant velocity (or along ``intents``)
    trigger: tuple[tuple[str, str], ...]  # the confirmed conflicts of the cluster
    step_s: float
    plan: Plan
    plan_id: str = ""  # closed loop: the plan's id (cluster@time); "" when only advising
    reason: str = ""  # closed loop: why it was planned (conflict, new_conflict, conformance, ...)
    start_s: float | None = None  # closed loop: when step 0 starts (UNIX s); None: at time_s
    intents: tuple[str, ...] = ()  # the intruders kept clear of along their station's published plan
    # the intruders as the plan modelled them (positions relative to t0_s), ``intruders`` order; not in to_dict
    models: tuple[Intruder, ...] = ()

    @property
    def t0_s(self) -> float:
        return self.time_s if self.start_s is None else self.start_s

    def to_dict(self) -> dict[str, Any]:
        body = self.plan.to_dict(digits=3, history=False)
        for u in body["uavs"]:  # also the compass course (clockwise from north) that guidance flies
            u["course_deg"] = [round(float(c), 3) for c in np.atleast_1d(seed_to_compass_deg(
                np.asarray(u["heading_deg"], dtype=np.float64)))]
        head: dict[str, Any] = {"event": "plan", "time": _r(self.time_s)}
        if self.plan_id:
            head.update(plan_id=self.plan_id, reason=self.reason, start=_r(self.t0_s))
        return {**head, "cluster": list(self.cluster),
                "intruders": list(self.intruders),
                **({"intents": list(self.intents)} if self.intents else {}),
                "trigger": [list(t) for t in self.trigger], "step_s": self.step_s, **body}


def fallback_separation_m(config: Config) -> float | None:
    """The separation a second solve keeps when none keeps ``resolver.separation_m`` (None: no second solve).

    ``resolution.fallback_separation_m``; 0 (the default) means a third of the way from the alert
    zone (``detection.horizontal_separation_m``) to ``resolver.separation_m``.
    """
    d_hor, sep = config.detection.horizontal_separation_m, config.resolver.separation_m
    value = config.resolution.fallback_separation_m or d_hor + (sep - d_hor) / 3.0
    return value if d_hor < value < sep else None


def shifted(snap: TrackSnapshot, dt_s: float) -> TrackSnapshot:
    """``snap`` extrapolated ``dt_s`` further at constant velocity (and climb rate)."""
    if dt_s == 0.0:
        return snap
    pos, alt, age = snap.pos_m + snap.vel_mps * dt_s, snap.alt_m + snap.vs_mps * dt_s, snap.age_s + dt_s
    for a in (pos, alt, age):
        a.flags.writeable = False
    return TrackSnapshot(snap.time_s + dt_s, snap.ids, pos, alt, snap.vel_mps, snap.vs_mps, age, snap.dropped)


def clusters(conflicts: Sequence[ActiveConflict]) -> list[tuple[str, ...]]:
    """Connected components of the confirmed conflicts, each sorted, in a stable order."""
    parent: dict[str, str] = {}

    def find(x: str) -> str:
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for c in conflicts:
        if c.confirmed:
            ra, rb = find(c.a), find(c.b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[str, list[str]] = {}
    for x in parent:
        groups.setdefault(find(x), []).append(x)
    return sorted(tuple(sorted(g)) for g in groups.values())


class ResolutionHandler:
    """Plans for confirmed conflicts that involve fleet vehicles."""

    def __init__(self, config: Config, now_s: Callable[[], float] | None = None,
                 intents: IntentBook | None = None) -> None:
        self.config = config
        self.fleet = frozenset(vehicle_track_id(s) for s in config.fleet.sysids)
        # other stations' published plans (the monitor's book, through use_intents, when there is one)
        self.intents = intents if intents is not None else IntentBook.from_config(config)
        self.resolver = make_resolver(config.resolution.algorithm, config.resolver)
        # When no plan keeps resolver.separation_m, one that keeps less, but still more than the
        # alert zone, beats a best-effort plan that enters it.
        fallback = fallback_separation_m(config)
        self.fallback = None if fallback is None else make_resolver(
            config.resolution.algorithm, dataclasses.replace(config.resolver, separation_m=fallback))
        self.now_s = now_s  # monotonic seconds for the live deadline; None in replay
        self._budget_end_s: float | None = None  # live: when this cycle's solving time runs out
        self.plans = 0
        # Work spent, in separation evaluations (gcs.resolver.work), counted live and in replay alike.
        self.work_evals = 0  # every solve so far
        self.solves = 0
        self.cycle_work_evals = 0  # this cycle's solves (since begin_cycle)
        self.cycle_plans = 0  # plans made this cycle
        self.max_cycle_work_evals = 0  # the most any cycle spent
        self.max_cycle_plans = 0
        self.skipped = 0  # advisory clusters not planned because their cycle's budget was spent
        self._in_cycle = False

    def use_intents(self, book: IntentBook) -> None:
        """Keep clear of foreign vehicles along the intents in ``book`` (the monitor's)."""
        self.intents = book

    def on_confirmed(self, time_s: float, newly_confirmed: Sequence[ActiveConflict],
                     active: Sequence[ActiveConflict], snapshot: TrackSnapshot,
                     goals_m: Mapping[str, Vec2] | None = None) -> Sequence[Event]:
        if not self.config.resolution.enabled or not self.fleet:
            return ()
        fresh = {x for c in newly_confirmed for x in (c.a, c.b)}
        present = set(snapshot.ids)
        events: list[Event] = []
        self.begin_cycle()
        for members in clusters(active):
            if not fresh.intersection(members):
                continue
            ours = [m for m in members if m in self.fleet and m in present]
            if not ours:
                _log.info("conflict cluster %s has no fleet vehicle: nothing to plan", ", ".join(members))
                continue
            if self.out_of_budget():
                self.skipped += 1
                _log.warning("this cycle's planning budget is spent: no plan for cluster %s (advice only)",
                             ", ".join(members))
                continue
            trigger = tuple((c.a, c.b) for c in active if c.confirmed and c.a in members and c.b in members)
            ev = self._plan(time_s, tuple(ours), trigger, snapshot, goals_m or {})
            if ev is None:
                _log.info("conflict cluster %s: its fleet vehicles hold position with no target; nothing to plan",
                          ", ".join(members))
            else:
                events.append(ev)
        return events

    def begin_cycle(self) -> None:
        """A new cycle's budget: live, ``2 x resolution.deadline_s`` of solving, all plans together;
        in replay, ``resolution.replay_cycle_evals`` separation evaluations and ``replay_cycle_plans`` plans."""
        self._budget_end_s = None if self.now_s is None else self.now_s() + 2.0 * self.config.resolution.deadline_s
        self.cycle_work_evals = self.cycle_plans = 0
        self._in_cycle = True

    def out_of_budget(self) -> bool:
        """This cycle's solving budget is spent: live its time, in replay its work or its plans."""
        if self.now_s is not None:
            end = self._budget_end_s
            return end is not None and self.now_s() >= end - _MIN_SOLVE_S
        res = self.config.resolution
        return self._in_cycle and (self.cycle_plans >= res.replay_cycle_plans
                                   or self.cycle_work_evals >= res.replay_cycle_evals - self._min_solve_evals())

    def _deadline_s(self) -> float | None:
        """A solve's budget: ``resolution.deadline_s``, within what is left of the cycle's (live only)."""
        if self.now_s is None:
            return None
        end = self._budget_end_s
        left = math.inf if end is None else end - self.now_s()
        return max(_MIN_SOLVE_S, min(self.config.resolution.deadline_s, left))

    def _min_solve_evals(self) -> int:
        return math.ceil(_MIN_SOLVE_SHARE * self.config.resolution.replay_solve_evals)

    def _work_limit_evals(self) -> int | None:
        """A solve's work budget in replay: ``replay_solve_evals``, within what is left of the cycle's
        ``replay_cycle_evals`` (but at least 5 % of ``replay_solve_evals``); None live (the deadline rules)."""
        if self.now_s is not None:
            return None
        res = self.config.resolution
        left = res.replay_cycle_evals - self.cycle_work_evals if self._in_cycle else res.replay_solve_evals
        return max(self._min_solve_evals(), min(res.replay_solve_evals, left))

    def _solve(self, resolver: Resolver, problem: Problem, seed: int) -> Plan:
        """One solve within its budget (deadline live, work in replay), its work counted."""
        plan = resolver.solve(problem, seed=seed, deadline_s=self._deadline_s(), now_s=self.now_s,
                                    work_evals=self._work_limit_evals())
        self.solves += 1
        self.work_evals += plan.work_evals
        self.cycle_work_evals += plan.work_evals
        self.max_cycle_work_evals = max(self.max_cycle_work_evals, self.cycle_work_evals)
        return plan

    def plan_cluster(self, time_s: float, members: Sequence[str], trigger: tuple[tuple[str, str], ...],
                     snapshot: TrackSnapshot, goals_m: Mapping[str, Vec2], *, start_s: float | None = None,
                     plannable: Callable[[str], bool] | None = None,
                     max_speed_mps: Mapping[str, float] | None = None,
                     hints: Sequence[Hint] = (), traffic: Mapping[str, Intruder] | None = None) -> PlanEvent | None:
        """Plan the fleet vehicles ``members`` (the closed loop's entry point).

        ``start_s``: step 0 starts then (every track extrapolated to it); ``plannable``:
        which fleet vehicles may be planned (others are kept clear of, as traffic);
        ``max_speed_mps``: per-vehicle speed limits; ``hints``: routes to start the search
        from (the plans in flight, shifted to ``start_s``), used for the members planned;
        ``traffic``: how the caller knows some tracks will fly, from ``start_s`` (fleet vehicles
        being handed back, straight to their goals), in place of their constant velocity.
        """
        snap = snapshot if start_s is None else shifted(snapshot, start_s - snapshot.time_s)
        ok = plannable or (lambda t: True)
        return self._plan(time_s, tuple(m for m in members if ok(m)), trigger, snap, goals_m,
                          plannable=ok, max_speed_mps=max_speed_mps or {}, hints=tuple(hints), traffic=traffic or {})

    def _plan(self, time_s: float, ours: tuple[str, ...], trigger: tuple[tuple[str, str], ...],
              snapshot: TrackSnapshot, goals_m: Mapping[str, Vec2], *,
              plannable: Callable[[str], bool] = lambda t: True,
              max_speed_mps: Mapping[str, float] | None = None, hints: tuple[Hint, ...] = (),
              traffic: Mapping[str, Intruder] | None = None) -> PlanEvent | None:
        params = self.config.resolver
        cluster = ours
        caps = max_speed_mps or {}
        for _ in range(3):  # at most: alone, then with the fleet intruders that block a plan
            goals = {t: self._goal(t, snapshot, goals_m) for t in cluster}
            # A fleet vehicle holding position with no target is not planned (the resolver does not
            # hover): it stays where it is, a stationary obstacle the others keep clear of.
            holding = [t for t in cluster if goals[t] is None]
            cluster = tuple(t for t in cluster if goals[t] is not None)
            if not cluster:
                return None
            intents = {t: r for t, r in self.intents.live(snapshot.time_s).items()
                       if t in snapshot.ids and t not in self.fleet}
            others = sorted(set(self._within_reach(cluster, snapshot, intents)) | set(holding))
            known = traffic or {}
            models = tuple(known[t] if t in known else self._intruder(t, snapshot, intents.get(t)) for t in others)
            problem = Problem(uavs=tuple(self._uav(t, snapshot, g, caps.get(t)) for t, g in goals.items()
                                         if g is not None),
                              intruders=models, params=params, hints=tuple(h for h in hints if h.id in cluster))
            seed = (self.config.resolution.seed + zlib.crc32((",".join(cluster) + f"@{time_s:.3f}").encode())) \
                % (2**31)
            plan = self._solve(self.resolver, problem, seed)
            blocking = tuple(t for t in others if t in self.fleet and t not in holding and plannable(t))
            if plan.feasible or not blocking:
                break
            _log.info("no conflict-free plan for %s with %s flying on: planning them jointly",
                      ", ".join(cluster), ", ".join(blocking))
            cluster = tuple(sorted(set(cluster) | set(blocking)))
        if not plan.feasible and self.fallback is not None:
            second = self._solve(self.fallback, problem, seed)
            if second.feasible or second.min_separation_m > plan.min_separation_m:
                _log.warning("no plan for %s keeps %.0f m: flying one that keeps %.0f m (%s)", ", ".join(cluster),
                             params.separation_m, second.min_separation_m,
                             "conflict-free at the fallback separation" if second.feasible else "best effort")
                plan = second
        self.plans += 1
        self.cycle_plans += 1
        self.max_cycle_plans = max(self.max_cycle_plans, self.cycle_plans)
        _log.log(logging.INFO if plan.feasible else logging.WARNING,
                 "plan for %s: %s, total delay %.0f m, min separation %.0f m, %d iterations (%s)",
                 ", ".join(cluster), "conflict-free" if plan.feasible else "NOT conflict-free",
                 plan.total_delay_m, plan.min_separation_m, plan.iterations_run, plan.stop_reason)
        return PlanEvent(time_s, cluster, tuple(others), trigger, params.step_s, plan,
                         intents=tuple(x.id for x in problem.intruders if x.id in intents), models=problem.intruders)

    def _goal(self, track_id: str, snap: TrackSnapshot, goals_m: Mapping[str, Vec2]) -> Vec2 | None:
        """Where a fleet vehicle is going; None when it holds position with no target elsewhere."""
        k = snap.index(track_id)
        x, y = (float(v) for v in snap.pos_m[k])
        goal = goals_m.get(track_id)
        if goal is not None and math.hypot(goal[0] - x, goal[1] - y) >= 1.0:
            return (float(goal[0]), float(goal[1]))
        ve, vn = (float(v) for v in snap.vel_mps[k])
        if math.hypot(ve, vn) < 0.1:
            return None
        horizon = self.config.resolver.horizon_s
        return (x + ve * horizon, y + vn * horizon)

    @staticmethod
    def _uav(track_id: str, snap: TrackSnapshot, goal: Vec2, max_speed_mps: float | None = None) -> UavState:
        k = snap.index(track_id)
        x, y = (float(v) for v in snap.pos_m[k])
        ve, vn = (float(v) for v in snap.vel_mps[k])
        speed = math.hypot(ve, vn)
        # seed convention: counter-clockwise from +x (east)
        heading = math.atan2(vn, ve) if speed >= 0.1 else math.atan2(goal[1] - y, goal[0] - x)
        return UavState(track_id, (x, y), goal, heading, speed, max_speed_mps=max_speed_mps)

    def _intruder(self, track_id: str, snap: TrackSnapshot, intent: IntentReport | None = None) -> Intruder:
        """The track at the problem's t0 (``snap.time_s``): at constant velocity, or along ``intent``."""
        k = snap.index(track_id)
        pos = (float(snap.pos_m[k, 0]), float(snap.pos_m[k, 1]))
        vel = (float(snap.vel_mps[k, 0]), float(snap.vel_mps[k, 1]))
        if intent is None:
            return Intruder(track_id, pos, vel)
        return intent_intruder(track_id, pos, vel, snap.time_s, intent, self.config.resolver.horizon_s)

    def _within_reach(self, cluster: tuple[str, ...], snap: TrackSnapshot,
                      intents: Mapping[str, IntentReport] | None = None) -> list[str]:
        """Tracks outside the cluster that could come within separation of it during the horizon.

        Horizontally: closer than separation + horizon x (the fastest planned speed + the
        track's speed, or the fastest speed of its published plan if that is more).
        Vertically: their altitudes may come within D_ver (the resolver is horizontal, so a
        target that stays vertically clear is no constraint).
        """
        if not len(snap):
            return []
        params = self.config.resolver
        horizon = params.horizon_s
        idx = np.array([snap.index(t) for t in cluster])
        speed = np.hypot(snap.vel_mps[:, 0], snap.vel_mps[:, 1])
        for t, r in (intents or {}).items():
            k = snap.index(t)
            speed[k] = max(float(speed[k]), max(r.speed_mps, default=0.0))
        reach = params.separation_m + horizon * (max(params.speeds_mps) + speed)
        d = np.min(np.hypot(snap.pos_m[:, None, 0] - snap.pos_m[None, idx, 0],
                            snap.pos_m[:, None, 1] - snap.pos_m[None, idx, 1]), axis=1)
        dz = np.min(np.abs(snap.alt_m[:, None] - snap.alt_m[None, idx])
                    - horizon * np.abs(snap.vs_mps[:, None] - snap.vs_mps[None, idx]), axis=1)
        near = (d < reach) & (dz < self.config.detection.vertical_separation_m)
        near[idx] = False
        return [snap.ids[k] for k in np.flatnonzero(near)]
