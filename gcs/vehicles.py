"""The vehicle registry: the one place that knows each MAVLink vehicle.

One :class:`Vehicle` per system id heard: its component, autopilot family, flight
mode, armed and landed state, the link it was last heard on, its limits (read from its
parameters), its goal and when it was last heard.  Everything that asks "is this a
vehicle", "may we command it", "where is it going" asks here.

* **Is it a vehicle?** :func:`is_vehicle_heartbeat` is the one rule: a HEARTBEAT from
  an autopilot (not MAV_AUTOPILOT_INVALID) of a type that flies (not a ground station,
  gimbal, ADS-B receiver or onboard computer), from a component that can be an autopilot:
  1-99 (MAV_COMP_ID_AUTOPILOT1 and the user ids), never 0 (the broadcast id: no packet comes
  from it) nor 100 and above (cameras, servos, gimbals, ground stations, bridges, ...).
  A heartbeat that fails it never replaces one that passed.
* **Limits**, in SI: ArduPilot WPNAV_SPEED (cm/s) and WPNAV_ACCEL (cm/s²); PX4
  MPC_XY_VEL_MAX (m/s) and MPC_ACC_HOR (m/s²).
* **Goal.** A vehicle's goal is its mission's current waypoint, from
  POSITION_TARGET_GLOBAL_INT (which ArduPilot sends in AUTO, and stops sending under
  guided velocity control).  It is recorded explicitly: :meth:`VehicleRegistry.hold_goal`
  freezes it at a takeover, so that nothing seen while the vehicle is under command
  replaces it, and :meth:`VehicleRegistry.free_goal` lets it follow the vehicle again.

Pure: no I/O, times are the report times (the injected clock).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from math import isfinite
from typing import Any

from gcs.model import HeartbeatReport, LandedReport, MissionCurrentReport, ParamReport, Report, TargetReport
from gcs.orders import Autopilot

# MAVLink enum values the rule needs (the core does not import pymavlink).
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPE_GIMBAL = 26
MAV_TYPE_ADSB = 27
MAX_AUTOPILOT_COMPID = 99  # MAV_COMP_ID_USER75; 100 (MAV_COMP_ID_CAMERA) and above name other components
_NOT_VEHICLE_TYPES = frozenset({MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, MAV_TYPE_GIMBAL, MAV_TYPE_ADSB})

# parameter name -> (limit field, scale to SI)
_LIMIT_PARAMS: dict[str, tuple[str, float]] = {
    "WPNAV_SPEED": ("max_speed_mps", 0.01),
    "WPNAV_ACCEL": ("max_accel_mps2", 0.01),
    "MPC_XY_VEL_MAX": ("max_speed_mps", 1.0),
    "MPC_ACC_HOR": ("max_accel_mps2", 1.0),
}
LIMIT_PARAMS: dict[Autopilot, tuple[str, ...]] = {
    Autopilot.ARDUPILOT: ("WPNAV_SPEED", "WPNAV_ACCEL"),
    Autopilot.PX4: ("MPC_XY_VEL_MAX", "MPC_ACC_HOR"),
}


def is_vehicle_heartbeat(vehicle_type: int, autopilot: int, compid: int) -> bool:
    """The one rule for "this HEARTBEAT is a vehicle's autopilot" (see the module docstring)."""
    return autopilot != MAV_AUTOPILOT_INVALID and vehicle_type not in _NOT_VEHICLE_TYPES \
        and 1 <= compid <= MAX_AUTOPILOT_COMPID


def autopilot_family(autopilot: int) -> Autopilot:
    return {MAV_AUTOPILOT_ARDUPILOTMEGA: Autopilot.ARDUPILOT, MAV_AUTOPILOT_PX4: Autopilot.PX4}.get(
        autopilot, Autopilot.OTHER)


@dataclass(frozen=True, slots=True)
class VehicleLimits:
    """What a vehicle can fly, from its parameters; None: not known (yet)."""

    max_speed_mps: float | None = None
    max_accel_mps2: float | None = None


@dataclass(frozen=True, slots=True)
class Goal:
    """Where a vehicle is going: WGS84, altitude above MSL when known."""

    lat_deg: float
    lon_deg: float
    alt_m: float | None
    time_s: float  # when it was reported
    source: str  # "position_target"


@dataclass(frozen=True, slots=True)
class Vehicle:
    track_id: str
    sysid: int
    compid: int
    autopilot: Autopilot
    vehicle_type: int
    mode: str
    armed: bool
    system_status: int
    link: str | None
    last_heard_s: float
    limits: VehicleLimits = VehicleLimits()
    landed_state: str | None = None  # from EXTENDED_SYS_STATE; None: never reported
    goal: Goal | None = None
    goal_held: bool = False  # frozen at a takeover
    mission_seq: int | None = None

    @property
    def airborne(self) -> bool:
        """Flying: EXTENDED_SYS_STATE says in the air, or (never reported) armed."""
        if self.landed_state is not None:
            return self.landed_state == "in_air"
        return self.armed


class VehicleRegistry:
    """Every vehicle heard, by track id (``sys:<sysid>``)."""

    def __init__(self) -> None:
        self._vehicles: dict[str, Vehicle] = {}

    def __len__(self) -> int:
        return len(self._vehicles)

    def __iter__(self) -> Iterator[Vehicle]:
        return iter(self._vehicles.values())

    def __contains__(self, track_id: object) -> bool:
        return track_id in self._vehicles

    def get(self, track_id: str) -> Vehicle | None:
        return self._vehicles.get(track_id)

    def view(self) -> Mapping[str, Vehicle]:
        """A copy: the vehicles are frozen, the mapping is the caller's."""
        return dict(self._vehicles)

    def ingest(self, report: Report) -> bool:
        """Take a report about a vehicle; False if it was not one the registry keeps."""
        if isinstance(report, HeartbeatReport):
            return self._heartbeat(report)
        v = self._vehicles.get(report.track_id)
        if v is None:
            return False  # a parameter, target or state before any heartbeat: nothing to attach it to
        if isinstance(report, TargetReport):
            if v.goal_held or not (isfinite(report.lat_deg) and isfinite(report.lon_deg)):
                return False
            if v.goal is not None and report.time_s <= v.goal.time_s:
                return False
            self._vehicles[v.track_id] = replace(v, goal=Goal(report.lat_deg, report.lon_deg, report.alt_m,
                                                               report.time_s, "position_target"))
            return True
        if isinstance(report, ParamReport):
            spec = _LIMIT_PARAMS.get(report.name)
            if spec is None or not isfinite(report.value) or report.value <= 0:
                return False
            limits = replace(v.limits, **{spec[0]: report.value * spec[1]})
            self._vehicles[v.track_id] = replace(v, limits=limits)
            return True
        if isinstance(report, MissionCurrentReport):
            self._vehicles[v.track_id] = replace(v, mission_seq=report.seq)
            return True
        if isinstance(report, LandedReport):
            self._vehicles[v.track_id] = replace(v, landed_state=report.landed_state)
            return True
        return False

    def _heartbeat(self, hb: HeartbeatReport) -> bool:
        if not is_vehicle_heartbeat(hb.vehicle_type, hb.autopilot, hb.compid):
            return False
        old = self._vehicles.get(hb.track_id)
        if old is not None and hb.time_s < old.last_heard_s:
            return False
        fields: dict[str, Any] = {"sysid": hb.sysid, "compid": hb.compid, "autopilot": autopilot_family(hb.autopilot),
                  "vehicle_type": hb.vehicle_type, "mode": hb.mode, "armed": hb.armed,
                  "system_status": hb.system_status, "link": hb.link if hb.link is not None else (
                      old.link if old is not None else None), "last_heard_s": hb.time_s}
        self._vehicles[hb.track_id] = Vehicle(hb.track_id, **fields) if old is None else replace(old, **fields)
        return True

    def hold_goal(self, track_id: str) -> None:
        """Freeze the goal (at a takeover): later targets do not replace it."""
        v = self._vehicles.get(track_id)
        if v is not None:
            self._vehicles[track_id] = replace(v, goal_held=True)

    def free_goal(self, track_id: str) -> None:
        v = self._vehicles.get(track_id)
        if v is not None:
            self._vehicles[track_id] = replace(v, goal_held=False)

    def forget(self, track_ids: Iterable[str]) -> None:
        for t in track_ids:
            self._vehicles.pop(t, None)
