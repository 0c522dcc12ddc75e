"""The closed loop: plans become commands, commands are watched, vehicles are handed back.

:class:`ClosedLoop` runs once per detection cycle, in the core (pure, on the injected
clock, so a replay of a recorded session makes the same decisions).  It

1. **triggers plans**: a newly confirmed conflict whose cluster holds a fleet vehicle
   that may be commanded is planned (through :class:`gcs.resolution.ResolutionHandler`),
   unless an active plan already covers every track of it;
2. **takes over** each planned vehicle not yet under command (it remembers the mode to
   hand it back in, and freezes its goal in the registry);
3. **watches** each vehicle under command: its mode (a pilot who takes it to any mode we
   may not take over from has it: we let go at once and plan around it), its link (not
   heard for ``link_timeout_s``: lost), its conformance (off its plan by more than
   ``conformance_m`` for ``conformance_cycles`` cycles: replan; again after that replan:
   non-cooperative), the plan's intruders (off their predicted course: replan);
4. **releases** a vehicle when its plan is done (its horizon ends, or it reaches its goal),
   or earlier, when flying straight to its goal from where it is no longer comes within
   ``resolver.separation_m`` of anything within the look-ahead (checked exactly, in
   continuous time, against the others' planned paths, the straight paths of those being
   handed back, and the traffic's constant velocity); a plan whose horizon ends while still in conflict is replanned instead;
5. hands the uplink the complete :class:`~gcs.orders.Orders` for the cycle.

Non-cooperative fleet vehicles (the pilot has them, they ignore commands or refused the
takeover, or their link is lost) are never commanded again while so; they are planned
around as traffic.  A pilot's vehicle becomes cooperative again once it is back in a mode
we may take over from; a lost vehicle once it is heard again (it is then handed back,
since we left it in our guided mode).  One that ignored us or refused stays
non-cooperative for the session.

Plans start ``resolution.lead_s`` after the cycle that asks for them (every track is
extrapolated to then), so that the solve and the uplink's latency do not eat into step 0;
until then a vehicle is asked to keep its present velocity ("bridge" setpoint).

Frames: positions are the station's ENU metres; plan headings are the seed's
(counter-clockwise from east); setpoint courses are compass (clockwise from north).  The
station's north is taken as each vehicle's north (the meridian convergence within tens of
kilometres is below 0.1 degrees).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from gcs.config import Config
from gcs.events import AckEvent, AlarmEvent, CommandEvent, Event, ReleaseEvent
from gcs.intents import intent_intruder
from gcs.lifecycle import ActiveConflict
from gcs.model import AckReport, vehicle_track_id
from gcs.orders import Autopilot, OrderKind, Orders, Setpoint, VehicleOrder
from gcs.resolution import PlanEvent, ResolutionHandler, clusters
from gcs.resolver import Hint, Intruder
from gcs.tracks import TrackSnapshot
from gcs.vehicles import Vehicle, VehicleRegistry

_log = logging.getLogger("gcs.closed_loop")

Vec2 = tuple[float, float]
GUIDED_MODE = {Autopilot.ARDUPILOT: "GUIDED", Autopilot.PX4: "OFFBOARD"}
_STILL_MPS = 0.5
_DEFAULT_ACCEL_MPS2 = 2.5  # ArduCopter's WPNAV_ACCEL default, when the vehicle's is not known
# Telemetry requests the links make of every vehicle: their ACKs are not decisions worth an event.
_STREAM_COMMANDS = frozenset({"MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_REQUEST_MESSAGE"})


class Phase:
    TAKING_OVER = "taking_over"
    ACTIVE = "active"
    RELEASING = "releasing"


@dataclass
class _Commanded:
    """A fleet vehicle under command (mutable bookkeeping of the loop)."""

    track_id: str
    sysid: int
    compid: int
    autopilot: Autopilot
    plan_id: str
    restore_mode: str
    guided_mode: str
    phase: str
    since_s: float
    cruise_mps: float
    link: str | None
    off_cycles: int = 0
    conformance_replans: int = 0
    conforming_since_s: float | None = None
    last_step: int = -2  # -1: the bridge
    suspect: bool = False  # missed its plan once: planned around, and told to keep its velocity
    release_alarmed: bool = False


@dataclass
class _Plan:
    """An active (or past) plan and what the loop derived from it."""

    event: PlanEvent
    status: str  # "active", "superseded", "aborted" or "done"
    request_s: float  # the cycle that asked for it
    t0_s: float  # when step 0 starts
    step_s: float
    steps: int
    paths: dict[str, np.ndarray]  # member -> (steps + 1, 2) east/north
    bridge: dict[str, tuple[Vec2, Vec2]]  # member -> (position at request_s, velocity)
    setpoints: dict[str, tuple[Setpoint, ...]]
    arrive_s: dict[str, float | None]
    intruders: dict[str, tuple[Vec2, Vec2]]  # intruder -> (position at request_s, velocity)
    horizon_replanned: bool = False
    intruder_paths: dict[str, Intruder] = field(default_factory=dict)  # those on a published plan, from t0_s
    intruder_off: dict[str, int] = field(default_factory=dict)
    steady: frozenset[str] = frozenset()  # commanded, but told to keep their velocity (suspected of not following)

    @property
    def id(self) -> str:
        return self.event.plan_id

    @property
    def members(self) -> tuple[str, ...]:
        return self.event.cluster + tuple(sorted(self.steady))

    @property
    def end_s(self) -> float:
        return self.t0_s + self.steps * self.step_s

    def step_at(self, t_s: float) -> int:
        """-1 before step 0 (the bridge), then the step index (``steps`` once over)."""
        if t_s < self.t0_s:
            return -1
        return min(int((t_s - self.t0_s) // self.step_s), self.steps)

    def expected_m(self, member: str, t_s: float) -> Vec2:
        """Where ``member`` should be at ``t_s`` (linear within each step; the bridge before t0)."""
        if t_s < self.t0_s or member in self.steady:
            (x, y), (vx, vy) = self.bridge[member]
            dt = t_s - self.request_s
            return (x + vx * dt, y + vy * dt)
        path = self.paths[member]
        f = (t_s - self.t0_s) / self.step_s
        k = int(f)
        if k >= self.steps:
            return (float(path[-1, 0]), float(path[-1, 1]))
        a, b = path[k], path[k + 1]
        u = f - k
        return (float(a[0] + (b[0] - a[0]) * u), float(a[1] + (b[1] - a[1]) * u))


def _setpoints(plan: PlanEvent, request_s: float, bridge_vel: Mapping[str, Vec2],
               accel_mps2: Mapping[str, float]) -> dict[str, tuple[Setpoint, ...]]:
    """Time-indexed setpoints of every member: the bridge, then one per plan step until arrival.

    Lead for the acceleration limit: a vehicle takes ``|dv| / a`` to change velocity, so each
    new velocity is asked for half that time before its step starts; with a linear ramp the
    vehicle is then where the plan puts it once the change is done, instead of lagging (or
    leading) by ``|dv|^2 / 2a`` at every change of speed or heading.
    """
    out: dict[str, tuple[Setpoint, ...]] = {}
    t0 = plan.t0_s
    step = plan.step_s
    for u in plan.plan.uavs:
        accel = accel_mps2.get(u.id, _DEFAULT_ACCEL_MPS2)
        ve, vn = bridge_vel[u.id]
        vels: list[tuple[float, float, float, int, float]] = []  # east, north, speed, step, nominal start
        last = len(u.speed_mps) if u.arrived_step is None else u.arrived_step
        for k in range(last):
            v = float(u.speed_mps[k])
            h = math.radians(float(u.heading_deg[k]))  # seed convention: counter-clockwise from east
            vels.append((v * math.cos(h), v * math.sin(h), v, k, t0 + k * step))
        starts: list[float] = []
        prev_e, prev_n = ve, vn
        for east, north, _, _, nominal in vels:
            lead = min(math.hypot(east - prev_e, north - prev_n) / accel / 2.0, step / 2.0)
            starts.append(max(request_s, nominal - lead))
            prev_e, prev_n = east, north
        sps: list[Setpoint] = []
        first = starts[0] if starts else t0
        if first > request_s:
            sps.append(Setpoint(request_s, first, vn, ve, _course_deg(ve, vn), math.hypot(ve, vn), -1))
        for i, (east, north, v, k, _) in enumerate(vels):
            end = starts[i + 1] if i + 1 < len(vels) else t0 + (k + 1) * step
            sps.append(Setpoint(starts[i], end, north, east, _course_deg(east, north), v, k))
        out[u.id] = tuple(sps)
    return out


def _course_deg(east: float, north: float) -> float:
    """Compass course (clockwise from north) of a velocity; 0 when still."""
    if math.hypot(east, north) < 1e-9:
        return 0.0
    return math.degrees(math.atan2(east, north)) % 360.0


_TURN_SAMPLE_S = 0.25  # the turn onto the line to the goal is followed through points this far apart
_PLAN_TURN_PIECES = 2  # ... and, as the planner's traffic, in this many straight pieces


@dataclass(frozen=True)
class _Homing:
    """How a vehicle handed back flies to its goal in its mission mode, as gcs expects it.

    From its present velocity it turns onto the line to its goal at its acceleration limit
    (constant acceleration towards the cruise velocity along that line), then flies straight
    to the goal at cruise speed, then holds there.  ``t_s`` (from now, 0 first) and ``pos_m``
    are breakpoints: straight between them after the turn; during the turn they are points
    of its parabola :data:`_TURN_SAMPLE_S` apart, whose chords stay within ``chord_m`` of it.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    chord_m: float

    @classmethod
    def of(cls, pos_m: np.ndarray, vel_mps: np.ndarray, goal: Vec2, cruise_mps: float,
           accel_mps2: float, turn_pieces: int | None = None) -> _Homing:
        p0 = np.asarray(pos_m, dtype=float)
        v0 = np.asarray(vel_mps, dtype=float)
        d = np.asarray(goal, dtype=float) - p0
        dist = float(np.hypot(*d))
        v1 = d * (cruise_mps / dist) if dist > 1e-9 else np.zeros(2)
        dv = v1 - v0
        turn_s = float(np.hypot(*dv)) / accel_mps2
        n = math.ceil(turn_s / _TURN_SAMPLE_S)  # 0: already at the cruise velocity along the line
        if turn_pieces is not None:
            n = min(n, turn_pieces)
        ts = [turn_s * k / n for k in range(n + 1)] if n else [0.0]
        a = dv / turn_s if turn_s > 0 else np.zeros(2)
        pts = [p0 + v0 * t + 0.5 * a * t * t for t in ts]
        rest = np.asarray(goal, dtype=float) - pts[-1]
        left_m = float(np.hypot(*rest))
        if left_m > 1e-9 and cruise_mps > 0:
            ts.append(ts[-1] + left_m / cruise_mps)
            pts.append(np.asarray(goal, dtype=float))
        h = turn_s / n if n else 0.0
        return cls(np.array(ts), np.array(pts), accel_mps2 * h * h / 8.0)

    def at(self, ts: np.ndarray) -> np.ndarray:
        """Positions (len(ts), 2) at ``ts`` s from now (holding at the last breakpoint after it)."""
        return np.column_stack((np.interp(ts, self.t_s, self.pos_m[:, 0]), np.interp(ts, self.t_s, self.pos_m[:, 1])))

    def intruder(self, track_id: str, lead_s: float, horizon_s: float) -> Intruder:
        """The same path as the planner's traffic, from ``lead_s`` s from now (the plan's t0)."""
        t, p = self.t_s, self.pos_m
        vel = [tuple((p[k + 1] - p[k]) / (t[k + 1] - t[k])) for k in range(len(t) - 1)] + [(0.0, 0.0)]
        k0 = int(np.searchsorted(t, lead_s, side="right")) - 1  # the piece flown at the plan's t0
        at = self.at(np.array([lead_s]))[0]
        legs = tuple((float(t[k] - lead_s), (float(vel[k][0]), float(vel[k][1]))) for k in range(k0 + 1, len(t))
                     if t[k] - lead_s < horizon_s)
        first = vel[min(k0, len(vel) - 1)]
        return Intruder(track_id, (float(at[0]), float(at[1])), (float(first[0]), float(first[1])), legs)


def _min_distance(own: np.ndarray, others: np.ndarray) -> float:
    """Exact minimum distance between ``own`` (m + 1, 2) and each of ``others`` (q, m + 1, 2),
    all moving linearly between common sample times."""
    if others.size == 0:
        return math.inf
    r0 = others[:, :-1, :] - own[None, :-1, :]
    r1 = others[:, 1:, :] - own[None, 1:, :]
    d = r1 - r0
    dd = np.sum(d * d, axis=-1)
    u = np.where(dd > 0, np.clip(-np.sum(r0 * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0), 0.0)
    closest = r0 + u[..., None] * d
    return float(np.sqrt(np.min(np.sum(closest * closest, axis=-1))))


class ClosedLoop:
    """The per-cycle controller (see the module docstring)."""

    def __init__(self, config: Config, registry: VehicleRegistry, planner: ResolutionHandler) -> None:
        self.config = config
        self.registry = registry
        self.planner = planner
        self.fleet = frozenset(vehicle_track_id(s) for s in config.fleet.sysids)
        self.res = config.resolution
        self.commanded: dict[str, _Commanded] = {}
        self.noncoop: dict[str, str] = {}  # track id -> why
        self.plans: dict[str, _Plan] = {}
        self._alarmed: set[tuple[str, str]] = set()  # (vehicle, reason) alarms standing
        self._restore_after_loss: dict[str, str] = {}  # lost while commanded: the mode to hand back in
        self._pending_restore: dict[str, str] = {}  # heard again, still in our mode: to hand back when clear
        self._attempts: dict[frozenset[str], float] = {}
        self._deferred: list[tuple[tuple[str, ...], tuple[tuple[str, str], ...], str]] = []  # cluster -> when it was last planned for a left-over  # lost while commanded: the mode to hand back in
        self.plans_made = 0

    # ------------------------------------------------------------------ queries

    def takeover_modes(self, v: Vehicle) -> tuple[str, ...]:
        if v.autopilot is Autopilot.ARDUPILOT:
            return self.config.fleet.takeover_modes_ardupilot
        if v.autopilot is Autopilot.PX4:
            return self.config.fleet.takeover_modes_px4
        return ()

    def why_not_commandable(self, track_id: str, time_s: float) -> str | None:
        """None if gcs may take ``track_id`` over now, else the reason in words."""
        if track_id not in self.fleet:
            return "not in the fleet"
        if track_id in self.noncoop:
            return f"non-cooperative ({self.noncoop[track_id]})"
        v = self.registry.get(track_id)
        if v is None:
            return "no HEARTBEAT heard"
        if v.autopilot is Autopilot.OTHER:
            return "not an ArduPilot or PX4 autopilot"
        if time_s - v.last_heard_s > self.res.link_timeout_s:
            return f"not heard for {time_s - v.last_heard_s:.1f} s"
        if not v.armed:
            return "disarmed"
        if not v.airborne:
            return "not airborne"
        if v.mode not in self.takeover_modes(v):
            return f"in {v.mode}, a mode gcs does not take over from (the pilot has it)"
        return None

    def active_plans(self) -> list[_Plan]:
        return [p for p in self.plans.values() if p.status == "active"]

    # ------------------------------------------------------------------ the cycle

    def on_cycle(self, time_s: float, newly_confirmed: Sequence[ActiveConflict], active: Sequence[ActiveConflict],
                 snapshot: TrackSnapshot, goals_m: Mapping[str, Vec2],
                 acks: Sequence[AckReport] = ()) -> tuple[list[Event], Orders]:
        events: list[Event] = []
        for ack in acks:
            if ack.track_id in self.fleet and ack.command not in _STREAM_COMMANDS:
                events.append(AckEvent(time_s, ack.track_id, ack.command, ack.result))
        replan: dict[str, str] = {}  # plan id -> reason
        self._recover(time_s, events)
        self._supervise(time_s, snapshot, active, goals_m, events, replan)
        requests = self._triggers(time_s, newly_confirmed, active, replan)
        # What waited from the last cycle goes first; a new request for the same vehicles replaces it (its
        # pairs and reason are the latest), so the queue holds each cluster once and cannot grow cycle on cycle.
        newer = {r[0]: r for r in requests}
        requests = [newer.pop(w[0], w) for w in self._deferred] + list(newer.values())
        self._deferred = []
        self.planner.begin_cycle()
        planned_now: set[str] = set()
        for members, trigger, reason in requests:
            if planned_now.issuperset(members):
                continue  # a plan made this cycle already took every one of them in (escalation merged them)
            if self.planner.out_of_budget():
                # The cycle's solving budget (live: time; replay: work and plans) is spent: the rest is
                # planned next cycle, first.
                self._deferred.append((members, trigger, reason))
                continue
            planned_now.update(self._plan(time_s, members, trigger, reason, snapshot, goals_m, events))
        if self._deferred:
            _log.warning("this cycle's planning budget is spent: %d requests wait for the next cycle",
                         len(self._deferred))
        self._retire_plans()
        return events, self._orders(time_s)

    def shutdown(self, time_s: float) -> tuple[list[Event], Orders]:
        """Hand back every vehicle under command (SIGINT/SIGTERM, end of run)."""
        events: list[Event] = []
        for c in list(self.commanded.values()):
            if c.phase != Phase.RELEASING:
                self._release(c, time_s, "shutdown", events)
        return events, self._orders(time_s)

    # ------------------------------------------------------------------ supervision

    def _recover(self, time_s: float, events: list[Event]) -> None:
        """Non-cooperative vehicles that are cooperative again."""
        for t, why in list(self.noncoop.items()):
            v = self.registry.get(t)
            if v is None:
                continue
            if why == "link_lost" and time_s - v.last_heard_s <= self.res.link_timeout_s:
                del self.noncoop[t]
                self._alarmed.discard((t, "link_lost"))
                guided = GUIDED_MODE.get(v.autopilot)
                restore = self._restore_after_loss.pop(t, None)
                if v.mode == guided and restore is not None:
                    # We left it in our guided mode (holding where its setpoints stopped): hand it back once
                    # flying straight to its goal is clear, or plan it again if it is in a conflict.
                    self._pending_restore[t] = restore
                _log.info("%s heard again after its link was lost", t)
            elif why == "pilot_took_over" and v.mode in self.takeover_modes(v) and v.mode != GUIDED_MODE.get(v.autopilot):
                del self.noncoop[t]
                self._alarmed.discard((t, "pilot_took_over"))
                _log.info("%s is back in %s: cooperative again", t, v.mode)

    def _supervise(self, time_s: float, snap: TrackSnapshot, active: Sequence[ActiveConflict],
                   goals_m: Mapping[str, Vec2], events: list[Event], replan: dict[str, str]) -> None:
        in_conflict = {x for c in active if c.confirmed for x in (c.a, c.b)}
        for c in list(self.commanded.values()):
            v = self.registry.get(c.track_id)
            plan = self.plans.get(c.plan_id)
            if v is None or time_s - v.last_heard_s > self.res.link_timeout_s:
                heard = "never" if v is None else f"{time_s - v.last_heard_s:.1f} s ago"
                if c.phase == Phase.RELEASING:
                    self.commanded.pop(c.track_id)
                    self._alarm(events, time_s, c.track_id, "link_lost",
                                f"link lost while being handed back to {c.restore_mode} (last heard {heard})")
                    continue
                self._let_go(c, time_s, "link_lost", f"last heard {heard}; planning around it", events, replan)
                self._restore_after_loss[c.track_id] = c.restore_mode
                continue
            if c.phase == Phase.RELEASING:
                if v.mode == c.restore_mode:
                    self.commanded.pop(c.track_id)
                    self.registry.free_goal(c.track_id)
                    _log.info("%s handed back: in %s", c.track_id, v.mode)
                elif v.mode != c.guided_mode:
                    self.commanded.pop(c.track_id)  # someone else chose its mode: not ours any more
                    self.registry.free_goal(c.track_id)
                elif time_s - c.since_s > self.res.release_timeout_s and not c.release_alarmed:
                    c.release_alarmed = True
                    self._alarm(events, time_s, c.track_id, "release_unconfirmed",
                                f"still in {v.mode} {time_s - c.since_s:.1f} s after the hand-back to {c.restore_mode}")
                continue
            if c.phase == Phase.TAKING_OVER:
                if v.mode == c.guided_mode:
                    c.phase, c.since_s = Phase.ACTIVE, time_s
                elif v.mode not in self.takeover_modes(v):
                    self._let_go(c, time_s, "pilot_took_over", f"switched to {v.mode} during the takeover",
                                 events, replan)
                    continue
                elif time_s - c.since_s > self.res.takeover_timeout_s:
                    self._let_go(c, time_s, "takeover_refused",
                                 f"still in {v.mode} {time_s - c.since_s:.1f} s after asking for {c.guided_mode}",
                                 events, replan)
                    continue
            elif v.mode != c.guided_mode:
                self._let_go(c, time_s, "pilot_took_over", f"switched to {v.mode} while under command", events, replan)
                continue
            if plan is None:
                continue
            self._step_events(c, plan, time_s, events)
            if c.phase == Phase.ACTIVE:
                self._conformance(c, plan, time_s, snap, events, replan)
            if c.track_id not in self.commanded or c.phase == Phase.RELEASING:
                continue
            done_s = plan.arrive_s.get(c.track_id)
            if time_s >= plan.end_s or (done_s is not None and time_s >= done_s):
                if c.track_id in in_conflict and not plan.horizon_replanned and done_s is None:
                    plan.horizon_replanned = True
                    replan.setdefault(plan.id, "horizon")
                else:
                    self._release(c, time_s, "plan_done", events)
            elif (c.phase == Phase.ACTIVE and time_s >= plan.t0_s + plan.step_s
                  and self._straight_is_clear(c, time_s, snap, goals_m)):
                self._release(c, time_s, "clear", events)
        for plan in self.active_plans():
            self._watch_intruders(plan, time_s, snap, replan)
        for t, restore in list(self._pending_restore.items()):
            v = self.registry.get(t)
            if t in self.commanded or v is None or v.mode != GUIDED_MODE.get(v.autopilot):
                del self._pending_restore[t]  # planned again (with this restore mode), or someone else has it
                continue
            probe = _Commanded(t, v.sysid, v.compid, v.autopilot, "", restore, v.mode, Phase.ACTIVE, time_s, 0.0,
                               v.link)
            if self._straight_is_clear(probe, time_s, snap, goals_m):
                del self._pending_restore[t]
                self.commanded[t] = probe
                self._release(probe, time_s, "link_restored", events)

    def _step_events(self, c: _Commanded, plan: _Plan, time_s: float, events: list[Event]) -> None:
        k = plan.step_at(time_s)
        if k == c.last_step or k >= plan.steps:
            return
        c.last_step = k
        sp = next((s for s in plan.setpoints.get(c.track_id, ()) if s.step == k), None)
        if sp is not None and k >= 0:
            events.append(CommandEvent(time_s, c.track_id, "setpoint", plan.id, step=k, course_deg=sp.course_deg,
                                       speed_mps=sp.speed_mps, at_s=sp.t_start_s))

    def _conformance(self, c: _Commanded, plan: _Plan, time_s: float, snap: TrackSnapshot,
                     events: list[Event], replan: dict[str, str]) -> None:
        """Off the plan: too far from where the plan puts it, or (once a setpoint has had time to
        take effect at the vehicle's acceleration limit) flying a velocity other than the setpoint's."""
        if c.track_id not in snap.ids:
            return
        k = snap.index(c.track_id)
        ex, ey = plan.expected_m(c.track_id, time_s)
        err = math.hypot(float(snap.pos_m[k, 0]) - ex, float(snap.pos_m[k, 1]) - ey)
        why = f"{err:.0f} m off its plan" if err > self.res.conformance_m else None
        vel_err = self._velocity_error(c, plan, time_s, snap, k)
        if why is None and vel_err is not None and vel_err > self.res.conformance_speed_mps:
            why = f"{vel_err:.1f} m/s off its setpoint"
        if why is None:
            c.off_cycles = 0
            if c.conforming_since_s is None:
                c.conforming_since_s = time_s
            elif c.conformance_replans and time_s - c.conforming_since_s >= plan.step_s:
                c.conformance_replans = 0  # it follows the new plan: forgive the earlier miss
            return
        c.conforming_since_s = None
        c.off_cycles += 1
        if c.off_cycles < self.res.conformance_cycles:
            return
        c.off_cycles = 0
        if c.conformance_replans == 0:
            c.conformance_replans = 1
            c.suspect = True
            self._alarm(events, time_s, c.track_id, "off_plan",
                        f"{why}: replanning the others around it; it is told to keep its velocity")
            replan.setdefault(plan.id, "conformance")
        else:
            self._let_go(c, time_s, "non_conforming",
                         f"{why} again after a replan: ignoring commands? planning around it", events, replan)

    def _velocity_error(self, c: _Commanded, plan: _Plan, time_s: float, snap: TrackSnapshot, k: int) -> float | None:
        """|velocity - setpoint| once the setpoint in force has had time to take effect; None before."""
        sps = plan.setpoints.get(c.track_id, ())
        now = next((i for i, sp in enumerate(sps) if sp.t_start_s <= time_s < sp.t_end_s), None)
        if now is None:
            return None
        sp = sps[now]
        if now > 0:
            prev = sps[now - 1]
            dv = math.hypot(sp.vel_east_mps - prev.vel_east_mps, sp.vel_north_mps - prev.vel_north_mps)
        else:
            dv = math.hypot(sp.vel_east_mps - float(snap.vel_mps[k, 0]), sp.vel_north_mps - float(snap.vel_mps[k, 1]))
        v = self.registry.get(c.track_id)
        accel = v.limits.max_accel_mps2 if v is not None and v.limits.max_accel_mps2 else _DEFAULT_ACCEL_MPS2
        settle_s = dv / accel + self.res.conformance_settle_s
        if time_s - max(sp.t_start_s, c.since_s) < settle_s:
            return None
        return math.hypot(float(snap.vel_mps[k, 0]) - sp.vel_east_mps, float(snap.vel_mps[k, 1]) - sp.vel_north_mps)

    def _watch_intruders(self, plan: _Plan, time_s: float, snap: TrackSnapshot, replan: dict[str, str]) -> None:
        for t, ((x, y), (vx, vy)) in plan.intruders.items():
            if t not in snap.ids:
                continue
            k = snap.index(t)
            dt = time_s - plan.request_s
            path = plan.intruder_paths.get(t)  # another station's vehicle: where its published plan puts it
            ex, ey = (x + vx * dt, y + vy * dt) if path is None else path.position_at(time_s - plan.t0_s)
            err = math.hypot(float(snap.pos_m[k, 0]) - ex, float(snap.pos_m[k, 1]) - ey)
            if err > self.res.conformance_m:
                plan.intruder_off[t] = plan.intruder_off.get(t, 0) + 1
                if plan.intruder_off[t] >= self.res.conformance_cycles:
                    plan.intruder_off[t] = 0
                    _log.info("%s is %.0f m off the course plan %s assumed: replanning", t, err, plan.id)
                    replan.setdefault(plan.id, "intruder_deviation")
            else:
                plan.intruder_off[t] = 0

    def _straight_is_clear(self, c: _Commanded, time_s: float, snap: TrackSnapshot,
                           goals_m: Mapping[str, Vec2]) -> bool:
        """Would flying home to its goal from here (:class:`_Homing`) keep ``c`` clear of everything within the look-ahead?"""
        goal = goals_m.get(c.track_id)
        if goal is None or c.track_id not in snap.ids:
            return False
        k = snap.index(c.track_id)
        horizon = self.config.detection.lookahead_s
        # Vehicles being handed back (this cycle or before) fly straight to their goals too: each is judged
        # against the others' straight paths, not the plans they are leaving, so two released together
        # cannot each count on the other to stay on its plan.
        going = {m: self._homing_path(o, snap, goals_m[m]) for m, o in self.commanded.items()
                 if o.phase == Phase.RELEASING and m != c.track_id and m in snap.ids and m in goals_m}
        own_path = self._homing_path(c, snap, goal)
        breaks = {0.0, horizon, *(float(t) for h in (own_path, *going.values()) for t in h.t_s if t < horizon)}
        plans = self.active_plans()
        for pl in plans:
            for j in range(pl.steps + 1):
                dt = pl.t0_s + j * pl.step_s - time_s
                if 0.0 < dt < horizon:
                    breaks.add(dt)
            if 0.0 < pl.t0_s - time_s < horizon:
                breaks.add(pl.t0_s - time_s)
        # another station's vehicle flying its published plan: along that plan (its turns are break times)
        along: dict[str, Intruder] = {}
        for t, r in self.planner.intents.live(time_s).items():
            if t in snap.ids and t not in self.fleet:
                i = snap.index(t)
                along[t] = intent_intruder(t, (float(snap.pos_m[i, 0]), float(snap.pos_m[i, 1])),
                                           (float(snap.vel_mps[i, 0]), float(snap.vel_mps[i, 1])), time_s, r, horizon)
        breaks.update(lt for x in along.values() for lt, _ in x.legs)
        ts = np.array(sorted(breaks))
        own = own_path.at(ts)
        chord_m = own_path.chord_m + max((h.chord_m for h in going.values()), default=0.0)
        planned = {m: pl for pl in plans for m in pl.members if m in self.commanded
                   and self.commanded[m].phase != Phase.RELEASING and m != c.track_id}
        d_ver = self.config.detection.vertical_separation_m
        others: list[np.ndarray] = []
        for j, t in enumerate(snap.ids):
            if t == c.track_id:
                continue
            if abs(float(snap.alt_m[j] - snap.alt_m[k])) - horizon * abs(float(snap.vs_mps[j] - snap.vs_mps[k])) >= d_ver:
                continue
            other_plan = planned.get(t)
            if t in going:
                others.append(going[t].at(ts))
            elif other_plan is not None:
                others.append(np.array([other_plan.expected_m(t, time_s + s) for s in ts]))
            elif t in along:
                others.append(np.array([along[t].position_at(float(s)) for s in ts]))
            else:
                others.append(np.column_stack((snap.pos_m[j, 0] + snap.vel_mps[j, 0] * ts,
                                               snap.pos_m[j, 1] + snap.vel_mps[j, 1] * ts)))
        if not others:
            return True
        # the turns are followed through their chords: what the chords may miss is added to the separation
        return _min_distance(own, np.asarray(others, dtype=float)) > self.config.resolver.separation_m + chord_m

    def _homing(self, snap: TrackSnapshot, goals_m: Mapping[str, Vec2], start_s: float) -> dict[str, Intruder]:
        """The vehicles being handed back, as a plan starting at ``start_s`` must expect them to fly.

        Their release was judged on the path of :class:`_Homing` (the turn onto the line to
        their goal, that line at cruise speed, then holding), and that is what their mission mode
        flies; at their present velocity a plan made now would expect them to fly on, past the turn.
        """
        lead_s = start_s - snap.time_s
        horizon_s = self.config.resolver.horizon_s
        # For the planner the turn is two straight pieces (each a leg the resolver measures exactly; a chord
        # misses the parabola by at most a (turn / 2)² / 8, about 1 m, well within the plan's margin over
        # the alert zone), not the release check's fine sampling: every leg costs the search work.
        return {t: self._homing_path(c, snap, goals_m[t], _PLAN_TURN_PIECES).intruder(t, lead_s, horizon_s)
                for t, c in self.commanded.items()
                if c.phase == Phase.RELEASING and t in snap.ids and t in goals_m}

    def _homing_path(self, c: _Commanded, snap: TrackSnapshot, goal: Vec2,
                     turn_pieces: int | None = None) -> _Homing:
        """The path ``c`` flies to ``goal`` once handed back, from where the snapshot has it."""
        k = snap.index(c.track_id)
        v = self.registry.get(c.track_id)
        accel = v.limits.max_accel_mps2 if v is not None and v.limits.max_accel_mps2 else _DEFAULT_ACCEL_MPS2
        return _Homing.of(snap.pos_m[k], snap.vel_mps[k], goal, self._cruise_mps(c), accel, turn_pieces)

    def _cruise_mps(self, c: _Commanded) -> float:
        """The speed ``c`` flies its mission at (capped at its limit)."""
        v = self.registry.get(c.track_id)
        cap = v.limits.max_speed_mps if v is not None else None
        speed = c.cruise_mps if c.cruise_mps >= _STILL_MPS else float(np.median(self.config.resolver.speeds_mps))
        return speed if cap is None else min(speed, cap)

    # ------------------------------------------------------------------ decisions

    def _alarm(self, events: list[Event], time_s: float, vehicle: str | None, reason: str, detail: str) -> None:
        _log.warning("ALARM %s %s: %s", vehicle or "-", reason, detail)
        events.append(AlarmEvent(time_s, vehicle, reason, detail))

    def _let_go(self, c: _Commanded, time_s: float, reason: str, detail: str, events: list[Event],
                replan: dict[str, str]) -> None:
        self.commanded.pop(c.track_id, None)
        self.noncoop[c.track_id] = reason
        self._alarmed.add((c.track_id, reason))
        if reason == "non_conforming":
            # It took the mode but not the setpoints: hand it back to its mission (one mode command,
            # no more setpoints), so that it flies on predictably instead of braking in GUIDED.
            self._alarm(events, time_s, c.track_id, reason, detail + "; gcs hands it back and stops commanding it")
            self.commanded[c.track_id] = c
            self._release(c, time_s, "non_conforming", events)
        else:
            self._alarm(events, time_s, c.track_id, reason, detail + "; gcs stops commanding it")
        plan = self.plans.get(c.plan_id)
        if plan is not None and plan.status == "active" and any(m in self.commanded for m in plan.members):
            replan[plan.id] = "non_cooperative"

    def _release(self, c: _Commanded, time_s: float, reason: str, events: list[Event]) -> None:
        c.phase, c.since_s = Phase.RELEASING, time_s
        events.append(ReleaseEvent(time_s, c.track_id, c.plan_id, c.restore_mode, reason))
        _log.info("releasing %s to %s (%s)", c.track_id, c.restore_mode, reason)

    def _triggers(self, time_s: float, newly: Sequence[ActiveConflict], active: Sequence[ActiveConflict],
                  replan: Mapping[str, str]) -> list[tuple[tuple[str, ...], tuple[tuple[str, str], ...], str]]:
        """What to plan: (fleet members, the cluster's confirmed pairs, reason)."""
        requests: list[tuple[set[str], set[tuple[str, str]], str]] = []
        for pid, reason in replan.items():
            plan = self.plans[pid]
            members = {m for m in plan.members if m in self.commanded}  # those being handed back too
            if any(self.commanded[m].phase != Phase.RELEASING for m in members):
                requests.append((members, set(plan.event.trigger), reason))
        fresh = {x for c in newly for x in (c.a, c.b)}
        for group in clusters(active):
            fleet = {m for m in group if m in self.fleet}
            if not fleet:
                continue
            pairs = {(c.a, c.b) for c in active if c.confirmed and c.a in group and c.b in group}
            touching = {self.commanded[m].plan_id for m in group if m in self.commanded
                        and self.commanded[m].phase != Phase.RELEASING}
            covered = set()
            for pid in touching:
                pl = self.plans.get(pid)
                if pl is not None:
                    covered |= set(pl.members) | set(pl.intruders)
            planned = {m for pid in touching if (pl := self.plans.get(pid)) is not None for m in pl.members}
            uncovered = {(a, b) for a, b in pairs
                         if not ((a in planned and b in covered) or (b in planned and a in covered))}
            if not uncovered:
                continue  # the plans in flight already keep these apart
            # A confirmed conflict no plan covers (new, or left over: a vehicle just handed back, a plan
            # that lost a member) is planned if one of its fleet vehicles can be; a cluster with none
            # is looked at again only when a pair is newly confirmed (to say why it is not planned).
            can = {x for pair in uncovered for x in pair if x in self.fleet
                   and (x in self.commanded or self.why_not_commandable(x, time_s) is None)}
            is_fresh = bool(fresh.intersection(group))
            if not can and not is_fresh:
                continue
            key = frozenset(fleet)
            last = self._attempts.get(key)
            if not is_fresh and last is not None and time_s - last < self.config.resolver.step_s:
                continue  # tried this very cluster a moment ago: give the last answer a step
            self._attempts[key] = time_s
            members = set(fleet)
            for pid in touching:
                pl = self.plans.get(pid)
                if pl is not None:
                    members |= {m for m in pl.members if m in self.commanded}
            requests.append((members, pairs, "new_conflict" if touching else "conflict"))
        merged: list[tuple[set[str], set[tuple[str, str]], str]] = []
        for members, pairs, reason in requests:
            for m in merged:
                if m[0] & members:
                    m[0].update(members)
                    m[1].update(pairs)
                    break
            else:
                merged.append((set(members), set(pairs), reason))
        return [(tuple(sorted(m)), tuple(sorted(p)), r) for m, p, r in merged]

    def _plan(self, time_s: float, members: tuple[str, ...], trigger: tuple[tuple[str, str], ...], reason: str,
              snap: TrackSnapshot, goals_m: Mapping[str, Vec2], events: list[Event]) -> tuple[str, ...]:
        """Plan ``members``; returns the vehicles the new plan commands (none if no plan was made)."""
        suspects = frozenset(t for t in members if t in self.commanded and self.commanded[t].suspect
                             and self.commanded[t].phase != Phase.RELEASING and t in snap.ids)

        def plannable(t: str) -> bool:
            if t in suspects:
                return False
            if t in self.commanded:
                # Being handed back: its mode change is in flight, so it is traffic until it is confirmed;
                # a conflict it is still in is then planned again (a left-over), from its mission mode.
                return self.commanded[t].phase != Phase.RELEASING
            return self.why_not_commandable(t, time_s) is None

        for t in members:
            why = None if plannable(t) or t in suspects else self.why_not_commandable(t, time_s)
            if why is not None and t not in self.noncoop and (t, "not_commandable") not in self._alarmed:
                self._alarmed.add((t, "not_commandable"))
                self._alarm(events, time_s, t, "not_commandable", f"in conflict but {why}: planning around it")
        if not any(plannable(t) for t in members if t in snap.ids):
            return ()
        caps = {}
        for t in members:
            v = self.registry.get(t)
            if v is not None and v.limits.max_speed_mps is not None:
                caps[t] = v.limits.max_speed_mps
        start_s = time_s + self.res.lead_s
        self.plans_made += 1
        homing = self._homing(snap, goals_m, start_s)
        ev = self.planner.plan_cluster(time_s, members, trigger, snap, goals_m, start_s=start_s,
                                       plannable=plannable, max_speed_mps=caps, hints=self._hints(members, start_s),
                                       traffic=homing)
        if ev is None:
            return ()
        plan_id = f"{'+'.join(ev.cluster)}@{time_s:.3f}"
        ev = dataclasses.replace(ev, plan_id=plan_id, reason=reason, start_s=start_s)
        if not ev.plan.feasible:
            self._alarm(events, time_s, None, "infeasible",
                        f"no conflict-free plan for {', '.join(ev.cluster)} within the deadline (min separation "
                        f"{ev.plan.min_separation_m:.0f} m); "
                        + ("holding position" if self.res.on_infeasible == "hold" else "flying the best-effort plan"))
        bridge_vel: dict[str, Vec2] = {}
        bridge: dict[str, tuple[Vec2, Vec2]] = {}
        for t in ev.cluster:
            k = snap.index(t)
            vel = (float(snap.vel_mps[k, 0]), float(snap.vel_mps[k, 1]))
            bridge_vel[t] = vel
            bridge[t] = ((float(snap.pos_m[k, 0]), float(snap.pos_m[k, 1])), vel)
        accel = {t: v.limits.max_accel_mps2 for t in ev.cluster
                 if (v := self.registry.get(t)) is not None and v.limits.max_accel_mps2}
        setpoints = _setpoints(ev, time_s, bridge_vel, accel)
        if not ev.plan.feasible and self.res.on_infeasible == "hold":
            setpoints = {t: (Setpoint(time_s, start_s + ev.plan.uavs[0].path_m.shape[0] * ev.step_s, 0.0, 0.0,
                                      _course_deg(*bridge_vel[t]), 0.0, 0),) for t in ev.cluster}
        steps = len(ev.plan.uavs[0].speed_mps) if ev.plan.uavs else 0
        arrive = {u.id: (None if u.arrived_step is None else start_s + u.arrived_step * ev.step_s)
                  for u in ev.plan.uavs}
        intruders = {}
        for t in ev.intruders:
            if t in snap.ids:
                k = snap.index(t)
                intruders[t] = ((float(snap.pos_m[k, 0]), float(snap.pos_m[k, 1])),
                                (float(snap.vel_mps[k, 0]), float(snap.vel_mps[k, 1])))
        for t in suspects:  # told to keep the velocity they fly; the others were planned around them
            k = snap.index(t)
            vel = (float(snap.vel_mps[k, 0]), float(snap.vel_mps[k, 1]))
            bridge[t] = ((float(snap.pos_m[k, 0]), float(snap.pos_m[k, 1])), vel)
            setpoints[t] = (Setpoint(time_s, start_s + steps * ev.step_s, vel[1], vel[0], _course_deg(*vel),
                                     math.hypot(*vel), 0),)
            arrive[t] = None
        plan = _Plan(ev, "active", time_s, start_s, ev.step_s, steps,
                     {u.id: np.asarray(u.path_m, dtype=float) for u in ev.plan.uavs}, bridge, setpoints, arrive,
                     intruders, steady=suspects,
                     intruder_paths={x.id: x for x in ev.models if x.id in ev.intents or x.id in homing})
        for old in self.active_plans():
            if set(old.members) & (set(ev.cluster) | suspects):
                old.status = "superseded"
        self.plans[plan_id] = plan
        events.append(ev)
        for t in (*ev.cluster, *sorted(suspects)):
            c = self.commanded.get(t)
            if c is None:
                v = self.registry.get(t)
                assert v is not None
                k = snap.index(t)
                guided = GUIDED_MODE[v.autopilot]
                restore = self._pending_restore.pop(t, v.mode)  # a vehicle we left in GUIDED goes back to AUTO
                c = _Commanded(t, v.sysid, v.compid, v.autopilot, plan_id, restore, guided,
                               Phase.ACTIVE if v.mode == guided else Phase.TAKING_OVER, time_s,
                               float(np.hypot(*snap.vel_mps[k])), v.link)
                self.commanded[t] = c
                self.registry.hold_goal(t)
                events.append(CommandEvent(time_s, t, "takeover", plan_id, mode=guided, restore_mode=restore))
            elif c.phase == Phase.RELEASING:  # being handed back, and needed again
                v = self.registry.get(t)
                mode = v.mode if v is not None else c.restore_mode
                c.plan_id, c.off_cycles, c.last_step, c.release_alarmed = plan_id, 0, -2, False
                c.phase = Phase.ACTIVE if mode == c.guided_mode else Phase.TAKING_OVER
                c.since_s = time_s
                events.append(CommandEvent(time_s, t, "takeover", plan_id, mode=c.guided_mode,
                                           restore_mode=c.restore_mode))
            else:
                c.plan_id, c.off_cycles, c.last_step = plan_id, 0, -2
            if not ev.plan.feasible and self.res.on_infeasible == "hold":
                events.append(CommandEvent(time_s, t, "hold", plan_id))
        return (*ev.cluster, *sorted(suspects))

    def _hints(self, members: tuple[str, ...], start_s: float) -> tuple[Hint, ...]:
        """The plan each member is flying, from the step nearest ``start_s`` to its arrival: a replan's start.

        A replan's step 0 starts at ``start_s``; step ``k`` of the hint is the old plan's step
        ``round((start_s - t0) / step_s) + k`` (headings in the seed convention, as planned).
        None for a member told to keep its velocity, or with no active plan.
        """
        out = []
        for t in members:
            c = self.commanded.get(t)
            plan = None if c is None else self.plans.get(c.plan_id)
            if plan is None or plan.status != "active" or t in plan.steady:
                continue
            u = next((u for u in plan.event.plan.uavs if u.id == t), None)
            if u is None:
                continue
            first = max(0, round((start_s - plan.t0_s) / plan.step_s))
            last = len(u.speed_mps) if u.arrived_step is None else u.arrived_step + 1
            if first < last:
                out.append(Hint(t, tuple(math.radians(float(h)) for h in u.heading_deg[first:last]),
                                tuple(float(v) for v in u.speed_mps[first:last])))
        return tuple(out)

    def _retire_plans(self) -> None:
        for plan in self.active_plans():
            if not any(m in self.commanded and self.commanded[m].plan_id == plan.id
                       and self.commanded[m].phase != Phase.RELEASING for m in plan.members):
                plan.status = "done"
        if len(self.plans) > 64:  # keep the recent history only
            for pid in [p for p, pl in self.plans.items() if pl.status != "active"][:-16]:
                del self.plans[pid]

    # ------------------------------------------------------------------ orders

    def _orders(self, time_s: float) -> Orders:
        out: dict[int, VehicleOrder] = {}
        for c in self.commanded.values():
            if c.track_id not in self.fleet:  # never: the fleet is the only source of commanded vehicles
                continue
            plan = self.plans.get(c.plan_id)
            if c.phase == Phase.RELEASING:
                out[c.sysid] = VehicleOrder(c.sysid, c.compid, c.autopilot, OrderKind.RELEASE, c.plan_id,
                                            c.restore_mode, c.guided_mode, (), c.link)
            else:
                sps = plan.setpoints.get(c.track_id, ()) if plan is not None else ()
                out[c.sysid] = VehicleOrder(c.sysid, c.compid, c.autopilot, OrderKind.COMMAND, c.plan_id,
                                            c.restore_mode, c.guided_mode, sps, c.link)
        for t in self.noncoop:
            v = self.registry.get(t)
            if v is not None and t in self.fleet and v.sysid not in out:
                out[v.sysid] = VehicleOrder(v.sysid, v.compid, v.autopilot, OrderKind.LET_GO, "", v.mode,
                                            GUIDED_MODE.get(v.autopilot, ""), (), v.link)
        return Orders(time_s, out)
