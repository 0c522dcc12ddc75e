"""What the core asks the command uplink to do: the desired state of every vehicle under command.

The core (:mod:`gcs.closed_loop`) decides; an uplink (``adapters/uplink*.py``) only acts.
Each cycle the core hands the uplink a complete :class:`Orders` (it replaces the
previous one atomically); the uplink streams setpoints on its own timer from the
time-indexed :class:`Setpoint` s, so it never waits for the core or for a solve.

Frames and angles: setpoint velocities are on the vehicle's own local north/east axes
(MAVLink NED, ``vel_down`` is always 0: altitude is held); ``course_deg`` is a compass
course, clockwise from true north, which is also the yaw the vehicle is asked to face.
Times are UNIX seconds on the injected clock (the daemon's clock, scaled with
``--time-scale``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol


class Autopilot(StrEnum):
    """Which autopilot family a vehicle runs: it decides the uplink and the mode names."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    OTHER = "other"


class OrderKind(StrEnum):
    COMMAND = "command"  # take over (if not yet) and fly the setpoints
    RELEASE = "release"  # hand back: restore ``restore_mode`` (AUTO / MISSION resumes the mission)
    LET_GO = "let_go"  # stop commanding at once, send nothing more (a pilot has it, or it ignores us)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Fly this horizontal velocity from ``t_start_s`` to ``t_end_s`` (altitude held)."""

    t_start_s: float
    t_end_s: float
    vel_north_mps: float
    vel_east_mps: float
    course_deg: float  # compass, clockwise from north; also the yaw to face
    speed_mps: float
    step: int  # the plan step this is, 0-based


@dataclass(frozen=True, slots=True)
class VehicleOrder:
    """The desired uplink state of one fleet vehicle."""

    sysid: int
    compid: int
    autopilot: Autopilot
    kind: OrderKind
    plan_id: str  # the plan this order belongs to ("" for none)
    restore_mode: str  # the mode to hand the vehicle back in (its mode before the takeover)
    guided_mode: str = "GUIDED"  # the mode we fly it in: GUIDED (ArduPilot) or OFFBOARD (PX4)
    setpoints: tuple[Setpoint, ...] = ()
    link: str | None = None  # the link that last carried its telemetry (None: any)

    def setpoint_at(self, t_s: float) -> Setpoint | None:
        """The setpoint in force at ``t_s``; None before the first or after the last."""
        for sp in self.setpoints:
            if sp.t_start_s <= t_s < sp.t_end_s:
                return sp
        return None

    @property
    def end_s(self) -> float | None:
        """When the last setpoint ends (None without setpoints)."""
        return self.setpoints[-1].t_end_s if self.setpoints else None


@dataclass(frozen=True, slots=True)
class Orders:
    """Every fleet vehicle the uplink must act on, as of ``time_s``; absent vehicles are left alone."""

    time_s: float
    vehicles: Mapping[int, VehicleOrder] = field(default_factory=dict)


class CommandSink(Protocol):
    """An uplink: takes the desired state, acts on it on its own thread.

    ``apply`` never blocks (it swaps in the new orders).  An uplink also has ``start`` and
    ``stop`` (and is a context manager); ``stop`` hands back every vehicle it still commands.
    It must refuse any system that is not in the fleet it was built with.
    """

    def apply(self, orders: Orders) -> None: ...
