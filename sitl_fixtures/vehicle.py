"""The live simulator's vehicle physics: fixed ticks, acceleration-limited velocity, exact tracks.

Sim time is cut into ticks of :data:`TICK_S` (0.05 s).  Within a tick a vehicle's velocity
is constant, so its position is *exactly* piecewise linear in continuous time: each tick is
a :class:`~sitl_fixtures.motion.Leg` (start time, position, velocity), and the state at any
time inside a tick is that leg's linear extrapolation.  Messages emitted between ticks and
the truth written out are computed from the same legs, so they agree to the last bit.

At the start of each tick the flight mode (see :mod:`sitl_fixtures.ardupilot`) asks for a
desired velocity; :func:`step` moves the actual velocity toward it by at most
``accel_mps2 × dt`` as a horizontal *vector* change (no instant turns or speed steps) and
``accel_z_mps2 × dt`` vertically.  The flight mode caps what it asks for (WPNAV_SPEED,
WPNAV_SPEED_UP / _DN); a velocity already above a lowered cap decays at the acceleration limit.

Guidance helpers, used by the flight modes:

* :func:`stop_speed_mps`: the largest speed from which braking at ``a`` per tick ends exactly
  ``d`` metres on (the discrete-time form of ``sqrt(2 a d)``);
* :func:`toward`: fly a straight 3D line to a point at a cruise speed, horizontal and
  vertical arriving together, optionally slowing to stop on it;
* :func:`cap_horizontal`: scale a velocity down to a horizontal speed cap.

Everything here is pure (no clock, no I/O).  Angles: none; velocities are east / north / up.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from sitl_fixtures.motion import Leg, State

TICKS_PER_S = 20
TICK_S = 1.0 / TICKS_PER_S  # tick k starts at k / TICKS_PER_S (the double nearest the decimal time)
#: A velocity change smaller than this (m/s) keeps the current leg: a vehicle cruising on a
#: straight line stays on one exact analytic leg instead of accumulating rounding.
SAME_VELOCITY_MPS = 1e-9
#: Below this horizontal distance (m) a 3D target is treated as straight above / below.
VERTICAL_ONLY_M = 0.01


@dataclass(frozen=True, slots=True)
class Limits:
    """Kinematic limits of one vehicle (SI; ArduCopter's parameters in brackets)."""

    speed_mps: float = 10.0  # WPNAV_SPEED: horizontal speed for waypoints and guided
    accel_mps2: float = 2.5  # WPNAV_ACCEL: horizontal acceleration (a vector limit)
    speed_up_mps: float = 2.5  # WPNAV_SPEED_UP
    speed_dn_mps: float = 1.5  # WPNAV_SPEED_DN
    accel_z_mps2: float = 1.0  # WPNAV_ACCEL_Z


@dataclass(frozen=True, slots=True)
class Velocity:
    """A desired velocity: east, north, up (m/s)."""

    ve_mps: float
    vn_mps: float
    vu_mps: float = 0.0

    @property
    def horizontal_mps(self) -> float:
        return math.hypot(self.ve_mps, self.vn_mps)


STILL = Velocity(0.0, 0.0, 0.0)


def cap_horizontal(v: Velocity, cap_mps: float) -> Velocity:
    """``v`` with its horizontal part scaled down to at most ``cap_mps`` (the vertical kept)."""
    speed = v.horizontal_mps
    if speed <= cap_mps or speed == 0.0:
        return v
    k = cap_mps / speed
    return Velocity(v.ve_mps * k, v.vn_mps * k, v.vu_mps)


def stop_speed_mps(distance_m: float, accel_mps2: float, dt_s: float = TICK_S) -> float:
    """The largest speed from which braking by ``accel × dt`` per tick ends exactly at ``distance_m``.

    Braking over ``m`` ticks at speeds ``r, r + a·dt, …, r + (m−1)·a·dt`` (the last tick at
    ``r`` ≤ ``a·dt``, landing on the point) covers ``dt·(m·r + a·dt·m(m−1)/2)``; for a distance
    ``d`` take the fewest ticks ``m`` that can cover it and solve for ``r``.  The curve is
    self-consistent: one tick at ``v(d)`` leaves ``d'`` with ``v(d') = v(d) − a·dt``, so a vehicle
    that follows it stops exactly on the point; it is the discrete form of ``sqrt(2·a·d)``
    (equal to ``m·a·dt`` at ``d = a·dt²·m(m+1)/2``).
    """
    if distance_m <= 0.0:
        return 0.0
    step_mps = accel_mps2 * dt_s
    x = distance_m / (step_mps * dt_s)
    m = max(1, math.ceil((math.sqrt(1.0 + 8.0 * x) - 1.0) / 2.0 - 1e-9))
    r = (distance_m / dt_s - step_mps * m * (m - 1) / 2.0) / m
    if r <= 0.0 and m > 1:  # rounding at a boundary
        m -= 1
        r = (distance_m / dt_s - step_mps * m * (m - 1) / 2.0) / m
    return r + (m - 1) * step_mps


def _vertical_rate(dz_m: float, limits: Limits, dt_s: float) -> float:
    """Climb (> 0) or descent rate toward a height ``dz_m`` above, stopping on it."""
    cap = limits.speed_up_mps if dz_m > 0.0 else limits.speed_dn_mps
    return math.copysign(min(cap, stop_speed_mps(abs(dz_m), limits.accel_z_mps2, dt_s)), dz_m)


def toward(state: State, target_m: tuple[float, float, float], speed_mps: float, limits: Limits,
           stop: bool = True, dt_s: float = TICK_S) -> Velocity:
    """Desired velocity along the straight 3D line from ``state`` to ``target_m`` (east, north, alt).

    Horizontal speed ``min(speed_mps, limits.speed_mps)``, lowered so that the climb or descent
    the line needs stays within WPNAV_SPEED_UP / _DN, and (``stop``) so as to stop on the
    target (:func:`stop_speed_mps`).  The vertical rate is the one that keeps the vehicle on the
    line, so horizontal and vertical arrive together; a target straight above or below
    (closer than :data:`VERTICAL_ONLY_M` horizontally) is climbed or descended to directly.
    """
    de, dn, dz = target_m[0] - state.east_m, target_m[1] - state.north_m, target_m[2] - state.alt_m
    dh = math.hypot(de, dn)
    if dh < VERTICAL_ONLY_M:  # (nearly) straight above or below: close the last millimetres, climb apart
        k = 0.0 if dh == 0.0 else stop_speed_mps(dh, limits.accel_mps2, dt_s) / dh
        return Velocity(de * k, dn * k, _vertical_rate(dz, limits, dt_s))
    h = min(speed_mps, limits.speed_mps)
    if dz > 0.0:
        h = min(h, limits.speed_up_mps * dh / dz)
    elif dz < 0.0:
        h = min(h, limits.speed_dn_mps * dh / -dz)
    if stop:
        h = min(h, stop_speed_mps(dh, limits.accel_mps2, dt_s))
    k = h / dh
    return Velocity(de * k, dn * k, dz * k)


def step(state: State, desired: Velocity, limits: Limits) -> tuple[float, float, float]:
    """The velocity (east, north, up) of the tick starting at ``state``: ``state``'s velocity moved
    toward ``desired`` by at most ``accel_mps2 × TICK_S`` (horizontal vector) and
    ``accel_z_mps2 × TICK_S`` (vertical)."""
    dve, dvn = desired.ve_mps - state.ve_mps, desired.vn_mps - state.vn_mps
    dv = math.hypot(dve, dvn)
    max_dv = limits.accel_mps2 * TICK_S
    if dv <= SAME_VELOCITY_MPS and (desired.ve_mps, desired.vn_mps) != (0.0, 0.0):
        ve, vn = state.ve_mps, state.vn_mps  # (a stop is exact: never a residual creep)
    elif dv <= max_dv:
        ve, vn = desired.ve_mps, desired.vn_mps
    else:
        ve, vn = state.ve_mps + dve * max_dv / dv, state.vn_mps + dvn * max_dv / dv
    dvu = desired.vu_mps - state.vu_mps
    max_dvu = limits.accel_z_mps2 * TICK_S
    if abs(dvu) <= SAME_VELOCITY_MPS and desired.vu_mps != 0.0:
        vu = state.vu_mps
    else:
        vu = desired.vu_mps if abs(dvu) <= max_dvu else state.vu_mps + math.copysign(max_dvu, dvu)
    return ve, vn, vu


class Track:
    """The recent legs of one vehicle: the exact state at any time of the last ``keep_s`` seconds.

    :meth:`advance` adds the leg of a new tick; a tick that keeps the velocity of the one before
    extends the current leg (so straight flight stays one exact leg).  Times before the oldest
    leg kept are extrapolated from it.
    """

    def __init__(self, first: Leg, keep_s: float = 10.0) -> None:
        self._legs: list[Leg] = [first]
        self._starts: list[float] = [first.t0_s]
        self.keep_s = keep_s

    @property
    def current(self) -> Leg:
        return self._legs[-1]

    def state_at(self, t_s: float) -> State:
        i = max(bisect.bisect_right(self._starts, t_s) - 1, 0)
        return self._legs[i].at(t_s)

    def advance(self, t_s: float, velocity: tuple[float, float, float]) -> bool:
        """Start the tick at ``t_s`` with ``velocity``; returns whether the velocity changed."""
        last = self._legs[-1]
        if (last.ve_mps, last.vn_mps, last.vu_mps) == velocity:
            return False
        s = last.at(t_s)
        leg = Leg(t_s, s.east_m, s.north_m, s.alt_m, *velocity)
        if last.t0_s == t_s:
            self._legs[-1] = leg
        else:
            self._legs.append(leg)
            self._starts.append(t_s)
        if len(self._legs) > 64 and self._starts[32] < t_s - self.keep_s:
            del self._legs[:32], self._starts[:32]
        return True
