"""The vehicle model: piecewise-linear motion in the station's local frame.

Positions are metres east / north of the station and altitude above MSL; velocities
are east / north / up in m/s.  Time is simulation seconds (0 = scenario start).
A :class:`Motion` is a list of constant-velocity :class:`Leg` s; the state at any time
is computed analytically from the leg in force, never accumulated, so it is exact.

This is the *analytic* model of scenario files (canned logs, :mod:`sitl_fixtures.truth`).
The live simulator flies the same lines with acceleration limits and flight modes: see
:mod:`sitl_fixtures.vehicle` (its physics reuses :class:`Leg` and :class:`State`).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

#: Below this horizontal speed a course is undefined (GLOBAL_POSITION_INT hdg = UINT16_MAX).
STILL_SPEED_MPS = 0.1


@dataclass(frozen=True, slots=True)
class State:
    """Position and velocity at one time, in the local frame."""

    t_s: float
    east_m: float
    north_m: float
    alt_m: float
    ve_mps: float
    vn_mps: float
    vu_mps: float

    @property
    def horizontal_speed_mps(self) -> float:
        return math.hypot(self.ve_mps, self.vn_mps)

    @property
    def course_deg(self) -> float:
        """Direction of horizontal motion, degrees clockwise from north, in [0, 360)."""
        return math.degrees(math.atan2(self.ve_mps, self.vn_mps)) % 360.0


@dataclass(frozen=True, slots=True)
class Leg:
    """Constant-velocity motion from ``t0_s`` on, starting at the given position."""

    t0_s: float
    east_m: float
    north_m: float
    alt_m: float
    ve_mps: float
    vn_mps: float
    vu_mps: float

    def at(self, t_s: float) -> State:
        dt = t_s - self.t0_s
        return State(t_s, self.east_m + self.ve_mps * dt, self.north_m + self.vn_mps * dt,
                     self.alt_m + self.vu_mps * dt, self.ve_mps, self.vn_mps, self.vu_mps)


def constant_velocity(start_m: tuple[float, float], alt_m: float, velocity_mps: tuple[float, float],
                      climb_mps: float = 0.0) -> tuple[Leg, ...]:
    """One endless leg from ``start_m`` (east, north) at t = 0."""
    return (Leg(0.0, start_m[0], start_m[1], alt_m, velocity_mps[0], velocity_mps[1], climb_mps),)


def fly_to_goal(start_m: tuple[float, float], alt_m: float, goal_m: tuple[float, float], speed_mps: float,
                climb_mps: float = 0.0) -> tuple[Leg, ...]:
    """Straight to ``goal_m`` at ``speed_mps`` (climbing at ``climb_mps``), then hold position."""
    de, dn = goal_m[0] - start_m[0], goal_m[1] - start_m[1]
    dist = math.hypot(de, dn)
    if dist == 0.0:
        return (Leg(0.0, start_m[0], start_m[1], alt_m, 0.0, 0.0, 0.0),)
    arrive_s = dist / speed_mps
    first = Leg(0.0, start_m[0], start_m[1], alt_m, de / dist * speed_mps, dn / dist * speed_mps, climb_mps)
    return first, Leg(arrive_s, goal_m[0], goal_m[1], alt_m + climb_mps * arrive_s, 0.0, 0.0, 0.0)


def fly_waypoints(start_m: tuple[float, float], alt_m: float, waypoints_m: Sequence[tuple[float, float]],
                  speed_mps: float, climb_mps: float = 0.0) -> tuple[Leg, ...]:
    """Straight from waypoint to waypoint at ``speed_mps`` (turning instantly), then hold at the last."""
    legs: list[Leg] = []
    t, (e, n), z = 0.0, start_m, alt_m
    for we, wn in waypoints_m:
        dist = math.hypot(we - e, wn - n)
        if dist == 0.0:
            continue
        legs.append(Leg(t, e, n, z, (we - e) / dist * speed_mps, (wn - n) / dist * speed_mps, climb_mps))
        t += dist / speed_mps
        e, n, z = we, wn, alt_m + climb_mps * t
    legs.append(Leg(t, e, n, z, 0.0, 0.0, 0.0))
    return tuple(legs)


class Motion:
    """Piecewise-linear motion: each leg holds from its ``t0_s`` to the next leg's.

    The first leg is also extrapolated before its start and the last one runs forever.
    """

    def __init__(self, legs: Sequence[Leg]) -> None:
        if not legs:
            raise ValueError("a Motion needs at least one leg")
        if any(b.t0_s <= a.t0_s for a, b in itertools.pairwise(legs)):
            raise ValueError("legs must start at strictly increasing times")
        self._legs = list(legs)
        self._starts = [leg.t0_s for leg in legs]

    @property
    def legs(self) -> tuple[Leg, ...]:
        return tuple(self._legs)

    def state_at(self, t_s: float) -> State:
        i = max(bisect.bisect_right(self._starts, t_s) - 1, 0)
        return self._legs[i].at(t_s)

    def set_velocity(self, t_s: float, ve_mps: float, vn_mps: float, vu_mps: float = 0.0) -> None:
        """From ``t_s`` on, move at the given velocity (drops any leg planned after ``t_s``)."""
        s = self.state_at(t_s)
        keep = bisect.bisect_left(self._starts, t_s)
        self._legs[keep:] = [Leg(t_s, s.east_m, s.north_m, s.alt_m, ve_mps, vn_mps, vu_mps)]
        self._starts[keep:] = [t_s]

    def hold(self, t_s: float) -> None:
        """Stop where the vehicle is at ``t_s`` (speed 0)."""
        self.set_velocity(t_s, 0.0, 0.0, 0.0)
