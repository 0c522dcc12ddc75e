"""Problem, parameters and plan of the ant-colony conflict resolver (seed Sections 2-3).

Frame and conventions, everywhere in :mod:`gcs.resolver`:

* positions in local metres, ``x`` east, ``y`` north; velocities in m/s (``vx`` east,
  ``vy`` north);
* headings in the SEED CONVENTION: counter-clockwise from +x (east).  ``heading_rad``
  in :class:`UavState`, ``heading_deg`` in :class:`UavPlan`.  (MAVLink and ADS-B measure
  clockwise from north; converting is the adapters' job.)
* time starts at the problem's ``t0_s`` = 0; step ``k`` spans ``[k, k + 1] * step_s``.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from gcs.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
ComplexArray = npt.NDArray[np.complex128]
Vec2 = tuple[float, float]


@dataclass(frozen=True)
class ResolverParams:
    """Every knob of the resolver; the defaults are the seed's where it gives one.

    Seed (Section 3.1): 20 steps, speeds 5/10/15 m/s, yaw 30 deg, M = 80 ants, rho = 0.3,
    Q = 100, C_max = 200.  The step length (90 s) and separation (1 km) are the
    issue's choice for Table 1.  The rest are ours (see docs/resolver.md).
    """

    steps: int = 20
    step_s: float = 90.0
    speeds_mps: tuple[float, ...] = (5.0, 10.0, 15.0)
    yaw_deg: float = 30.0
    separation_m: float = 1000.0
    ants: int = 80  # M = n x m: m = ants // n joint plans per iteration
    iterations: int = 200  # C_max
    evaporation: float = 0.3  # rho, Eq. 12 / 17
    deposit: float = 100.0  # Q, Eq. 16 / 18
    # --- ours ---
    gamma: int = 4  # ranked system: the best gamma joint plans deposit (Eq. 17-18)
    angle_weight: float = 1.0  # improved: exponent on the angle information (Fig. 4)
    progress_weight: float = 8.0  # improved+: exponent on the progress-to-goal heuristic
    initial_pheromone: float = 1.0  # phi, Step 1
    patience: int = 40  # stop after this many iterations without improvement (0 = never)
    redraws: int = 16  # Step 3: fresh joint choices tried per batch and step before giving up
    delay_floor_m: float = 100.0  # deposit is Q / (f + floor): a zero-delay plan deposits finitely
    violation_weight: float = 10.0  # best-effort score = objective + weight * separation shortfall
    local_search_rounds: int = 30  # improved+: at most this many local-search moves per polish
    local_search_window: int = 5  # improved+: longest span (steps) of a two-step move on a conflict-free plan
    polish_after: int = 10  # improved+: polish the best plan once it has stood this many iterations
    beam_width: int = 100  # improved+: beam of the prioritised warm start and re-planning (0 = neither)
    warm_starts: int = 4  # improved+: this many prioritised warm starts (1 to 4, gcs.resolver.sequential), the best kept
    min_batches: int = 24  # improved+: at least this many joint plans per iteration (grows M for big clusters)
    lns_tries: int = 2000  # improved+: at most this many large-neighbourhood tries on a conflict-free plan (0 = none)
    lns_patience: int = 120  # improved+: end a large-neighbourhood search after this many tries without gain
    lns_free: int = 4  # improved+: at most this many UAVs freed per large-neighbourhood try
    lns_beam: int = 80  # improved+: beam of the large-neighbourhood search's re-planning
    lns_batch: int = 4  # improved+: large-neighbourhood tries run together (one search for all), the best kept
    search_threads: int = 2  # improved+: threads that run independent beam searches (the plan does not depend on it)

    def __post_init__(self) -> None:
        checks: dict[str, tuple[bool, str]] = {
            "steps": (self.steps >= 1, "must be >= 1"),
            "step_s": (self.step_s > 0, "must be > 0"),
            "speeds_mps": (len(self.speeds_mps) >= 1 and all(v > 0 and math.isfinite(v) for v in self.speeds_mps),
                           "must be a non-empty list of positive speeds"),
            "yaw_deg": (0 < self.yaw_deg < 180, "must be in (0, 180)"),
            "separation_m": (self.separation_m > 0, "must be > 0"),
            "ants": (self.ants >= 1, "must be >= 1"),
            "iterations": (self.iterations >= 1, "must be >= 1"),
            "evaporation": (0 < self.evaporation < 1, "must be in (0, 1)"),
            "deposit": (self.deposit > 0, "must be > 0"),
            "gamma": (self.gamma >= 1, "must be >= 1"),
            "angle_weight": (self.angle_weight >= 0, "must be >= 0"),
            "progress_weight": (self.progress_weight >= 0, "must be >= 0"),
            "initial_pheromone": (self.initial_pheromone > 0, "must be > 0"),
            "patience": (self.patience >= 0, "must be >= 0"),
            "redraws": (self.redraws >= 0, "must be >= 0"),
            "delay_floor_m": (self.delay_floor_m > 0, "must be > 0"),
            "violation_weight": (self.violation_weight >= 0, "must be >= 0"),
            "local_search_rounds": (self.local_search_rounds >= 0, "must be >= 0"),
            "local_search_window": (self.local_search_window >= 1, "must be >= 1"),
            "polish_after": (self.polish_after >= 0, "must be >= 0"),
            "beam_width": (self.beam_width >= 0, "must be >= 0"),
            "warm_starts": (1 <= self.warm_starts <= 4, "must be 1, 2, 3 or 4"),
            "min_batches": (self.min_batches >= 1, "must be >= 1"),
            "lns_tries": (self.lns_tries >= 0, "must be >= 0"),
            "lns_patience": (self.lns_patience >= 1, "must be >= 1"),
            "lns_free": (self.lns_free >= 1, "must be >= 1"),
            "lns_beam": (self.lns_beam >= 1, "must be >= 1"),
            "lns_batch": (1 <= self.lns_batch <= 256, "must be in 1..256"),
            "search_threads": (1 <= self.search_threads <= 64, "must be in 1..64"),
        }
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"resolver.{f.name}", "must be finite", "resolver parameters")
            ok, problem = checks[f.name]
            if not ok:
                raise ConfigError(f"resolver.{f.name}", f"{problem} (got {value!r})", "resolver parameters")

    @property
    def horizon_s(self) -> float:
        return self.steps * self.step_s


@dataclass(frozen=True)
class UavState:
    """A cooperative UAV to plan: where it is, where it goes, how fast it may fly.

    ``heading_rad`` is in the seed convention (counter-clockwise from +x/east).
    ``speed_mps`` is its current speed (used for the do-nothing baseline only; the plan
    picks its speeds from :meth:`speed_options`).  ``priority`` is w_i of Section 3.3.
    ``max_speed_mps`` is the vehicle's own speed limit (e.g. ArduPilot's WPNAV_SPEED);
    None means no limit.  A plan never gives the UAV a speed above it.
    """

    id: str
    start_m: Vec2
    goal_m: Vec2
    heading_rad: float
    speed_mps: float
    priority: float = 1.0
    max_speed_mps: float | None = None

    def __post_init__(self) -> None:
        limit = self.max_speed_mps
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, numbers.Real)
                                  or not math.isfinite(limit) or limit <= 0):
            raise ValueError(f"UAV {self.id!r}: max_speed_mps must be None or a finite speed > 0, got {limit!r}")

    def speed_options(self, speeds_mps: tuple[float, ...]) -> tuple[float, ...]:
        """The configured ``speeds_mps`` this UAV may fly: those at or below its limit, in their order.

        Without a limit, all of them; when none is at or below the limit, the limit alone.
        """
        limit = self.max_speed_mps
        if limit is None:
            return tuple(speeds_mps)
        allowed = tuple(v for v in speeds_mps if v <= limit)
        return allowed or (float(limit),)


Leg = tuple[float, Vec2]  # (t_s after the problem's t0, the velocity flown from then on)


@dataclass(frozen=True)
class Intruder:
    """Traffic we do not plan but keep clear of: at ``start_m`` at the problem's t0, flying
    ``velocity_mps`` (vx east, vy north).

    Without ``legs`` it flies on at that constant velocity (the default: non-cooperative
    traffic).  With ``legs`` its path is piecewise linear: each leg ``(t_s, velocity)``
    is the velocity it flies from ``t_s`` seconds after t0 until the next leg (the last
    leg for ever); ``velocity_mps`` is flown from t0 to the first leg.  That is, for
    example, another station's vehicle flying its published plan (:mod:`gcs.intents`).
    Leg times are finite, > 0 and strictly increasing; a bad leg raises ``ValueError``.
    """

    id: str
    start_m: Vec2
    velocity_mps: Vec2
    legs: tuple[Leg, ...] = ()

    def __post_init__(self) -> None:
        last = 0.0
        for i, leg in enumerate(self.legs):
            t, v = leg
            if not (math.isfinite(t) and t > last and len(v) == 2 and all(math.isfinite(c) for c in v)):
                raise ValueError(f"intruder {self.id!r}: legs[{i}] = {leg!r}: needs a finite time after "
                                 f"{last!r} s (times > 0, increasing) and a finite (vx, vy)")
            last = t

    def breakpoints(self) -> tuple[tuple[float, Vec2, Vec2], ...]:
        """``(t_s, position, velocity)`` at t0 and at each leg: the path is linear between them."""
        out = [(0.0, (float(self.start_m[0]), float(self.start_m[1])),
                (float(self.velocity_mps[0]), float(self.velocity_mps[1])))]
        for t, v in self.legs:
            t0, (x, y), (vx, vy) = out[-1]
            out.append((float(t), (x + vx * (t - t0), y + vy * (t - t0)), (float(v[0]), float(v[1]))))
        return tuple(out)

    def position_at(self, t_s: float) -> Vec2:
        """Where it is ``t_s`` (>= 0) seconds after t0."""
        t0, (x, y), (vx, vy) = next(b for b in reversed(self.breakpoints()) if b[0] <= t_s or b[0] == 0.0)
        return x + vx * (t_s - t0), y + vy * (t_s - t0)


@dataclass(frozen=True)
class Hint:
    """A route for UAV ``id`` to start the search from: per step from t0, the heading (seed
    convention, radians) and speed to fly.  For example the plan in flight, shifted to the new
    t0 (the closed loop's replans).  Only a start: ``improved+`` flies it in its own step model
    (each heading change rounded to the nearest of -yaw, 0, +yaw, each speed to the nearest
    option) and keeps it when it ranks best; after the hint's last step, and for a UAV with no
    hint, the route turns towards the goal at the top speed.  The seed's variants ignore it.
    """

    id: str
    heading_rad: tuple[float, ...]
    speed_mps: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.heading_rad) != len(self.speed_mps) or not all(
                math.isfinite(x) for x in (*self.heading_rad, *self.speed_mps)):
            raise ValueError(f"hint {self.id!r}: needs as many finite headings as speeds")


@dataclass(frozen=True)
class Problem:
    """A conflict cluster to resolve, at time ``t0_s`` (the plan's time origin); ``hints``: routes to start
    from (:class:`Hint`, at most one per UAV)."""

    uavs: tuple[UavState, ...]
    intruders: tuple[Intruder, ...] = ()
    params: ResolverParams = ResolverParams()
    t0_s: float = 0.0
    hints: tuple[Hint, ...] = ()


@dataclass(frozen=True, eq=False)
class UavPlan:
    """One UAV's planned route.

    ``path_m`` has ``steps + 1`` points, the first the start; once the UAV has arrived
    (``arrived_step`` = the step in which it reached its goal) the points stay on the goal.
    ``speed_mps[k]`` and ``heading_deg[k]`` (seed convention) are the setpoints flown
    during step ``k``; after arrival the speed is 0 and the heading is the arrival heading.
    ``delay_m`` is D_i (Eq. 8): the distance left to the goal after the last step.
    """

    id: str
    delay_m: float
    path_m: FloatArray
    speed_mps: FloatArray
    heading_deg: FloatArray
    arrived_step: int | None


@dataclass(frozen=True, eq=False)
class Plan:
    """The resolver's answer.

    ``feasible`` means every pair (UAV-UAV and UAV-intruder) stays strictly more than
    ``separation_m`` apart at every moment of the horizon (by at least 1 um, so that another
    computation's rounding cannot disagree); ``min_separation_m`` is that
    continuous minimum (``inf`` with nothing to separate).  ``total_delay_m`` is the plain
    sum of D_i; ``objective`` the priority-weighted one (Eq. 7 with Section 3.3's weights).
    ``best_history[c]`` is the objective of the best plan found after iteration ``c``
    (of the best-effort plan while none is feasible).
    """

    algorithm: str
    seed: int
    feasible: bool
    total_delay_m: float
    objective: float
    min_separation_m: float
    iterations_run: int
    best_history: tuple[float, ...]
    uavs: tuple[UavPlan, ...]
    stop_reason: str = "iterations"  # "iterations", "converged", "stalled", "zero_delay", "deadline" or "budget"
    work_evals: int = 0  # separation evaluations the solve spent (gcs.resolver.work); not in to_dict

    def to_dict(self, digits: int | None = None, history: bool = True) -> dict[str, Any]:
        """The JSON form (``gcs resolve --json`` and the daemon's plan event).

        Numbers are rounded to ``digits`` decimals when given; ``min_separation_m`` is
        None when there was nothing to separate.  Headings are in the seed convention.
        """

        def r(x: float) -> float:
            return float(x) if digits is None else round(float(x), digits)

        out: dict[str, Any] = {
            "algorithm": self.algorithm, "seed": self.seed, "feasible": self.feasible,
            "total_delay_m": r(self.total_delay_m), "objective": r(self.objective),
            "min_separation_m": r(self.min_separation_m) if math.isfinite(self.min_separation_m) else None,
            "iterations_run": self.iterations_run, "stop_reason": self.stop_reason,
        }
        if history:
            out["best_history"] = [r(f) for f in self.best_history]
        out["uavs"] = [{"id": u.id, "delay_m": r(u.delay_m), "arrived_step": u.arrived_step,
                        "path_m": [[r(x), r(y)] for x, y in u.path_m],
                        "speed_mps": [r(v) for v in u.speed_mps],
                        "heading_deg": [r(h) for h in u.heading_deg]} for u in self.uavs]
        return out


class Resolver(Protocol):
    """A conflict-resolution strategy.

    ``deadline_s`` is a time budget in seconds from the call, measured with ``now_s``
    (monotonic seconds; the caller injects e.g. ``time.perf_counter``); ``work_evals`` a
    budget of separation evaluations (:mod:`gcs.resolver.work`: counted, so reproducible).
    With a budget the resolver returns the best plan found when it runs out (at least one
    iteration runs, except in ``improved+`` once its deadline has passed with a plan in hand), with
    ``stop_reason`` "deadline" or "budget".
    """

    def solve(self, problem: Problem, *, seed: int, deadline_s: float | None = None,
              now_s: Callable[[], float] | None = None, work_evals: int | None = None) -> Plan: ...
