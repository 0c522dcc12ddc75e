"""The MAVLink messages a simulated ArduCopter sends, built from model states.

Model states are in the station's local frame (:mod:`sitl_fixtures.motion`); this
module converts them to the wire: WGS84 through :class:`gcs.geodesy.LocalFrame`
(vectorised over many states at once), velocities onto each target's own
north/east/down axes, degE7, mm, cm/s and centidegrees clockwise from north.

* HEARTBEAT: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, armed, custom mode
  GUIDED (4) or AUTO (3), MAV_STATE_ACTIVE.
* GLOBAL_POSITION_INT: vz positive down; hdg = course, UINT16_MAX when still.
* ADSB_VEHICLE: heading = course, ver_velocity positive up, flags as valid as the
  scenario allows (``invalid_flags`` clears bits).
* POSITION_TARGET_GLOBAL_INT: the guided goal of a GUIDED vehicle with a ``goal_m``, at
  the vehicle's current altitude, frame MAV_FRAME_GLOBAL_INT (alt in metres above MSL),
  type_mask ignoring velocity, acceleration, yaw and yaw rate (a position target only).
  A vehicle without a goal, or not in GUIDED, reports none.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from adapters.mav import mavlink
from gcs.geodesy import LocalFrame
from sitl_fixtures.motion import STILL_SPEED_MPS, State
from sitl_fixtures.scenario import ALTITUDE_TYPES, MODES, Station, TrafficSpec, VehicleSpec

UINT16_MAX = 0xFFFF
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
BASE_MODE = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
             | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
POSITION_TARGET_MASK = (  # a position target: everything else ignored
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
_FLAG_BITS = {
    "coords": mavlink.ADSB_FLAGS_VALID_COORDS,
    "altitude": mavlink.ADSB_FLAGS_VALID_ALTITUDE,
    "heading": mavlink.ADSB_FLAGS_VALID_HEADING,
    "velocity": mavlink.ADSB_FLAGS_VALID_VELOCITY,
    "callsign": mavlink.ADSB_FLAGS_VALID_CALLSIGN,
    "squawk": mavlink.ADSB_FLAGS_VALID_SQUAWK,
    "vertical_velocity": mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID,
}


@dataclass(frozen=True, slots=True)
class Geo:
    """A state on the wire's axes: WGS84 position, velocity on the target's own N/E/U axes."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    vn_mps: float
    ve_mps: float
    vu_mps: float

    @property
    def course_cdeg(self) -> int | None:
        """Course in centidegrees clockwise from north, None when (nearly) still."""
        if np.hypot(self.vn_mps, self.ve_mps) < STILL_SPEED_MPS:
            return None
        return round(float(np.degrees(np.arctan2(self.ve_mps, self.vn_mps))) % 360.0 * 100.0) % 36000


def to_geo(frame: LocalFrame, states: Sequence[State]) -> list[Geo]:
    """Convert many local states at once (one pyproj call per batch)."""
    if not states:
        return []
    e, n, z, ve, vn, vu = (np.array([getattr(s, k) for s in states]) for k in
                           ("east_m", "north_m", "alt_m", "ve_mps", "vn_mps", "vu_mps"))
    lat, lon = frame.geodetic_at_altitude(e, n, z)
    # The model's vu is the altitude rate, not the rate of the station's "up": the point
    # keeps its altitude over a curved earth.  Add the station-up velocity w that makes
    # the target's own vertical velocity equal vu (rotations are linear in w).
    n0, e0, u0 = frame.velocity_from_frame(lat, lon, ve, vn, 0.0)
    n1, e1, u1 = frame.velocity_from_frame(lat, lon, 0.0, 0.0, 1.0)
    w = (vu - u0) / u1
    own_n, own_e, own_u = n0 + w * n1, e0 + w * e1, vu
    return [Geo(*vals) for vals in zip(lat.tolist(), lon.tolist(), z.tolist(), own_n.tolist(), own_e.tolist(),
                                       own_u.tolist(), strict=True)]


def guided_goal(v: VehicleSpec) -> tuple[float, float] | None:
    """The goal (east, north m) a vehicle reports as its position target: ``goal_m`` in GUIDED, else None."""
    return v.motion.goal_m if v.mode == "GUIDED" else None


def goal_state(state: State, goal_m: tuple[float, float]) -> State:
    """The goal as a still state at the vehicle's altitude (``state``), to convert with :func:`to_geo`."""
    return State(state.t_s, goal_m[0], goal_m[1], state.alt_m, 0.0, 0.0, 0.0)


def station_frame(station: Station) -> LocalFrame:
    return LocalFrame(station.lat_deg, station.lon_deg, station.alt_m)


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))


def heartbeat(mode: str) -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, BASE_MODE, MODES[mode],
        mavlink.MAV_STATE_ACTIVE, 3)


def global_position_int(g: Geo, time_boot_s: float, home_alt_m: float) -> mavlink.MAVLink_global_position_int_message:
    course = g.course_cdeg
    return mavlink.MAVLink_global_position_int_message(
        round(time_boot_s * 1000.0) & 0xFFFFFFFF, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
        round(g.alt_m * 1000.0), round((g.alt_m - home_alt_m) * 1000.0),
        _i16(g.vn_mps * 100.0), _i16(g.ve_mps * 100.0), _i16(-g.vu_mps * 100.0),
        UINT16_MAX if course is None else course)


def position_target_global_int(g: Geo, time_boot_s: float) -> mavlink.MAVLink_position_target_global_int_message:
    """The position target at ``g`` (a :func:`goal_state` converted), altitude above MSL."""
    return mavlink.MAVLink_position_target_global_int_message(
        round(time_boot_s * 1000.0) & 0xFFFFFFFF, mavlink.MAV_FRAME_GLOBAL_INT, POSITION_TARGET_MASK,
        round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), g.alt_m, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def adsb_vehicle(t: TrafficSpec, g: Geo) -> mavlink.MAVLink_adsb_vehicle_message:
    course = g.course_cdeg
    flags = sum(bit for name, bit in _FLAG_BITS.items() if name not in t.invalid_flags)
    if course is None:
        flags &= ~mavlink.ADSB_FLAGS_VALID_HEADING
    if t.altitude_type == "pressure":
        flags |= mavlink.ADSB_FLAGS_BARO_VALID
    return mavlink.MAVLink_adsb_vehicle_message(
        t.icao, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), ALTITUDE_TYPES.index(t.altitude_type),
        round(g.alt_m * 1000.0), 0 if course is None else course,
        min(UINT16_MAX, round(float(np.hypot(g.vn_mps, g.ve_mps)) * 100.0)), _i16(g.vu_mps * 100.0),
        t.callsign.encode("ascii"), t.emitter_type, t.tslc_s, flags, t.squawk)


def command_ack(command: int, result: int, target_system: int,
                target_component: int) -> mavlink.MAVLink_command_ack_message:
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component)


class Packer:
    """Encodes messages as one MAVLink system/component, with its own sequence numbers."""

    def __init__(self, sysid: int, compid: int = COMPONENT_ID) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        buf = bytes(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf


# ---- the live simulator's further messages (canned logs use none of these) ----------------

#: ArduCopter's POSITION_TARGET_GLOBAL_INT type_mask (GCS_MAVLink_Copter.cpp): velocity,
#: acceleration, yaw and yaw rate ignored, plus the top four bits set.
ARDUPILOT_TARGET_MASK = POSITION_TARGET_MASK | 0xF000
PARAM_INDEX_NONE = 0xFFFF  # PARAM_VALUE.param_index of an unsolicited value (-1 as uint16)


def target_global_int(g: Geo, time_boot_s: float, frame: int = mavlink.MAV_FRAME_GLOBAL,
                      type_mask: int = ARDUPILOT_TARGET_MASK) -> mavlink.MAVLink_position_target_global_int_message:
    """A position target at ``g`` (altitude above MSL, in metres) as ArduCopter sends it:
    frame MAV_FRAME_GLOBAL, the target's own altitude."""
    return mavlink.MAVLink_position_target_global_int_message(
        round(time_boot_s * 1000.0) & 0xFFFFFFFF, frame, type_mask, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
        g.alt_m, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def param_value(name: str, value: float, param_type: int, count: int,
                index: int) -> mavlink.MAVLink_param_value_message:
    """PARAM_VALUE; ``index`` -1 (sent as 65535) for a value not asked for by index."""
    return mavlink.MAVLink_param_value_message(name.encode("ascii"), float(value), param_type, count,
                                               PARAM_INDEX_NONE if index < 0 else index)


def extended_sys_state(landed_state: int) -> mavlink.MAVLink_extended_sys_state_message:
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state)


def mission_ack(target_system: int, target_component: int, result: int,
                mission_type: int = 0) -> mavlink.MAVLink_mission_ack_message:
    return mavlink.MAVLink_mission_ack_message(target_system, target_component, result, mission_type)
