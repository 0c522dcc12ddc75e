"""The PX4 personality: a multicopter as PX4 (1.14+) shows itself to a ground station and to MAVSDK.

Identity: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, component 1; HEARTBEAT base_mode =
CUSTOM_MODE_ENABLED (| SAFETY_ARMED when armed, | AUTO_ENABLED in the AUTO modes, |
GUIDED_ENABLED in OFFBOARD and the AUTO modes, | MANUAL_INPUT_ENABLED | STABILIZE_ENABLED in
POSCTL); ``custom_mode`` packs the main mode in bits 16-23 and the sub mode in bits 24-31
(:func:`adapters.modes.px4_custom_mode`).

Modes: MISSION (AUTO.MISSION), HOLD (AUTO.LOITER), OFFBOARD, POSCTL (a pilot), RTL (AUTO.RTL),
LAND (AUTO.LAND).  The flying is ArduCopter's code (:class:`sitl_fixtures.ardupilot.ArduCopter`:
missions, hold, RTL, land, acceleration limits, the mission protocol) under PX4's names, ids,
parameters and rules:

* **OFFBOARD**: entered (DO_SET_MODE main 6) only while the offboard signal is present and has
  been for more than :data:`OFFBOARD_SIGNAL_MIN_S` (1 s: "PX4 enables offboard control only
  after receiving the signal for more than a second"); the signal is any
  SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT addressed to the vehicle, in any mode, less than
  COM_OF_LOSS_T apart.  Otherwise TEMPORARILY_REJECTED, as PX4's commander answers a denied
  transition.  In OFFBOARD it flies the latest setpoint (velocity NED, capped at
  MPC_XY_VEL_MAX, accelerations MPC_ACC_HOR; or a position); setpoints outside OFFBOARD only
  keep the signal alive.  **Setpoint-loss failsafe**: in OFFBOARD, no setpoint for
  COM_OF_LOSS_T (1 s) switches to the COM_OBL_RC_ACT action: 5 Hold (the simulator's
  default; PX4's is 0 Position), 0-2 POSCTL, 3 RTL, 4 LAND.
* **MISSION** resumes the mission at its current item (DO_SET_MODE AUTO.MISSION, as MAVSDK's
  ``Mission.start_mission`` sends, or MAV_CMD_MISSION_START); a vehicle with no mission is
  TEMPORARILY_REJECTED.  After the last item it holds there, still in MISSION (simplified).
* **POSCTL**: the pilot's mode; with centred sticks it brakes and holds position, or flies
  the scenario's ``pilot_velocity_mps``.

Commands (COMMAND_LONG / COMMAND_INT), acknowledged to the sender's own ids (MAVSDK's 245/190):
DO_SET_MODE (param1 must have CUSTOM_MODE_ENABLED, else DENIED; param2 main, param3 sub;
AUTO with sub 0 = MISSION), MISSION_START, NAV_RETURN_TO_LAUNCH, NAV_LAND, and ArduCopter's others (arm, takeoff, change
speed: simplified).  REQUEST_MESSAGE and REQUEST_AUTOPILOT_CAPABILITIES are the simulator's: they
get PX4's AUTOPILOT_VERSION (MAVSDK asks for it at connect and keeps asking until it gets one).

Missions are numbered from 0, as PX4 does (no home item at seq 0): MISSION_COUNT,
MISSION_CURRENT, MISSION_ITEM_REACHED and MISSION_SET_CURRENT use PX4's numbers.  The SET_MODE message takes PX4's packed
``custom_mode``.

Parameters (PARAM_*, INT32 values encoded bytewise as PX4 does): MAV_SYS_ID, MPC_XY_VEL_MAX
(m/s; the scenario's ``wpnav_speed_mps``, default max(12, its speed)), MPC_ACC_HOR (m/s²,
``wpnav_accel_mps2``, default 3), MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN, MPC_ACC_UP_MAX,
NAV_ACC_RAD, RTL_RETURN_ALT, MPC_LAND_SPEED, COM_DISARM_LAND, COM_OF_LOSS_T (1.0 s),
COM_OBL_RC_ACT (5).  A PARAM_SET takes effect at once.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any, ClassVar

from adapters.mav import mavlink
from adapters.modes import PX4_MAIN_AUTO, custom_mode, mode_name, px4_custom_mode
from gcs.orders import Autopilot as Family
from sitl_fixtures import wire
from sitl_fixtures.ardupilot import ArduCopter
from sitl_fixtures.autopilot import INTEGER_PARAM_TYPES, Param, ParamTable, Send, World, register
from sitl_fixtures.mission import MissionItem, MissionServer
from sitl_fixtures.motion import State
from sitl_fixtures.scenario import VehicleSpec
from sitl_fixtures.vehicle import STILL, Velocity

#: PX4 mode name -> the ArduCopter flight code that flies it.
INTERNAL: dict[str, str] = {"MISSION": "AUTO", "HOLD": "LOITER", "OFFBOARD": "GUIDED", "POSCTL": "STABILIZE",
                            "RTL": "RTL", "LAND": "LAND"}
PX4_NAME: dict[str, str] = {inner: name for name, inner in INTERNAL.items()}
OFFBOARD_SIGNAL_MIN_S = 1.0
#: COM_OBL_RC_ACT -> the mode the setpoint-loss failsafe switches to.
LOSS_ACTIONS: dict[int, str] = {0: "POSCTL", 1: "POSCTL", 2: "POSCTL", 3: "RTL", 4: "LAND", 5: "HOLD"}
AUTO_MODES = frozenset({"MISSION", "HOLD", "RTL", "LAND"})
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0, release
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
REJECTED = int(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
ACK = int(mavlink.MAV_RESULT_ACCEPTED)
_SETPOINTS = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")

# PX4 parameter -> (the ArduCopter parameter its flight code reads, scale PX4 -> ArduCopter)
_INTERNAL_PARAMS: dict[str, tuple[str, float]] = {
    "MPC_XY_VEL_MAX": ("WPNAV_SPEED", 100.0), "MPC_ACC_HOR": ("WPNAV_ACCEL", 100.0),
    "NAV_ACC_RAD": ("WPNAV_RADIUS", 100.0), "MPC_Z_VEL_MAX_UP": ("WPNAV_SPEED_UP", 100.0),
    "MPC_Z_VEL_MAX_DN": ("WPNAV_SPEED_DN", 100.0), "MPC_ACC_UP_MAX": ("WPNAV_ACCEL_Z", 100.0),
    "MPC_LAND_SPEED": ("LAND_SPEED", 100.0), "RTL_RETURN_ALT": ("RTL_ALT", 100.0),
    "COM_DISARM_LAND": ("DISARM_DELAY", 1.0),
}


def _bytewise(value: float) -> float:
    """An INT32 parameter as PX4 puts it in PARAM_VALUE.param_value: the int's bytes read as a float."""
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def _from_bytewise(value: float) -> float:
    return float(struct.unpack("<i", struct.pack("<f", value))[0])


class Px4Params(ParamTable):
    """:class:`~sitl_fixtures.autopilot.ParamTable` with PX4's bytewise encoding of integer parameters."""

    def __init__(self, params: list[Param], on_set: Any = None) -> None:
        super().__init__(params, on_set)
        self._types = {p.name: p.param_type for p in params}

    def _value(self, p: Param, index: int) -> mavlink.MAVLink_param_value_message:
        value = _bytewise(p.value) if p.param_type in INTEGER_PARAM_TYPES else p.value
        return wire.param_value(p.name, value, p.param_type, len(self._params), index)

    def handle(self, msg: mavlink.MAVLink_message, reply: Send, broadcast: Send) -> bool | None:
        if msg.get_type() == "PARAM_SET":
            name = msg.param_id.split("\x00", 1)[0] if isinstance(msg.param_id, str) else \
                msg.param_id.decode("ascii", "replace").split("\x00", 1)[0]
            if self._types.get(name) in INTEGER_PARAM_TYPES:
                value = _from_bytewise(msg.param_value)
                if not self.set(name, value):
                    return False
                broadcast(self._value(self._by_name[name], -1))
                return True
        return super().handle(msg, reply, broadcast)


def _px4_params(spec: VehicleSpec) -> list[Param]:
    m = spec.motion
    speed = spec.wpnav_speed_mps
    if speed is None:
        fastest = m.speed_mps if m.speed_mps is not None else math.hypot(*(m.velocity_mps or (0.0, 0.0)))
        speed = max(12.0, fastest)
    real, i32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
    return [
        Param("MAV_SYS_ID", i32, float(spec.sysid)),
        Param("MPC_XY_VEL_MAX", real, speed),
        Param("MPC_ACC_HOR", real, spec.wpnav_accel_mps2 or 3.0),
        Param("MPC_Z_VEL_MAX_UP", real, max(3.0, m.climb_mps)),
        Param("MPC_Z_VEL_MAX_DN", real, max(1.5, -m.climb_mps)),
        Param("MPC_ACC_UP_MAX", real, 4.0),
        Param("NAV_ACC_RAD", real, 10.0),
        Param("RTL_RETURN_ALT", real, 60.0),
        Param("MPC_LAND_SPEED", real, 0.7),
        Param("COM_DISARM_LAND", real, 2.0),
        Param("COM_OF_LOSS_T", real, 1.0),
        Param("COM_OBL_RC_ACT", i32, 5.0),
    ]


class Px4(ArduCopter):
    """PX4 on a multicopter, as a ground station and MAVSDK see it (see the module docstring)."""

    personality: ClassVar[str] = "px4"

    def __init__(self, spec: VehicleSpec, world: World) -> None:
        self.px4_spec = spec
        inner = dataclasses.replace(spec, mode=INTERNAL.get(spec.mode, spec.mode))
        self._signal_start_s: float | None = None  # when the current offboard signal began
        self._signal_last_s = -math.inf
        self._last_setpoint: mavlink.MAVLink_message | None = None
        super().__init__(inner, world)
        self.px4_params = Px4Params(_px4_params(spec), self._px4_set)
        for p in _px4_params(spec):
            self._px4_set(p.name, p.value)
        self.params.set("GUID_TIMEOUT", 5.0)  # OFFBOARD's own loss failsafe (COM_OF_LOSS_T) acts first
        # PX4 numbers the mission from 0 (no home item): the wire sees items[1:], seq - 1
        self.server = MissionServer(lambda: self.items[1:], self._check_item, self._install_px4,
                                    lambda: max(self.cur - 1, 0), busy_until_s=0.0, keep_on_clear=0)

    def _install_px4(self, items: list[MissionItem], t_s: float) -> None:
        self._install([self.items[0], *items], t_s)

    def _px4_set(self, name: str, value: float) -> None:
        inner = _INTERNAL_PARAMS.get(name)
        if inner is not None:
            self.params.set(inner[0], value * inner[1])

    # -- identity ---------------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return PX4_NAME.get(self._mode, self._mode)

    def emit(self, kind: str, t_s: float, **fields: Any) -> None:
        if "mode" in fields:
            fields["mode"] = PX4_NAME.get(fields["mode"], fields["mode"])
        super().emit(kind, t_s, **fields)

    def heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        mode = self.mode
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if mode in AUTO_MODES:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED \
                | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif mode == "OFFBOARD":
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        else:
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_STANDBY if self.landed else mavlink.MAV_STATE_ACTIVE
        try:
            number = custom_mode(Family.PX4, mode)
        except KeyError:  # never: every internal mode has a PX4 name
            number = custom_mode(Family.PX4, "HOLD")
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, number,
                                                 status, 3)

    def mission_current(self) -> mavlink.MAVLink_mission_current_message:
        msg = super().mission_current()
        msg.seq = max(self.cur - 1, 0)
        msg.mission_mode = 1 if self.mode == "MISSION" else 2
        return msg

    def _reached(self, t_s: float, broadcast: Send) -> None:
        broadcast(mavlink.MAVLink_mission_item_reached_message(self.cur - 1))
        self.emit("waypoint", t_s, seq=self.cur - 1)

    def set_current(self, seq: int, t_s: float, state: State) -> bool:
        return super().set_current(seq + 1, t_s, state)

    def message(self, msgid: int, t_s: float) -> mavlink.MAVLink_message | None:
        if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(
                CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)
        return super().message(msgid, t_s)

    # -- modes ------------------------------------------------------------------------------------
    def set_px4_mode(self, name: str, t_s: float, state: State, by: str) -> bool:
        """Switch to PX4 mode ``name``; False when PX4 would refuse."""
        inner = INTERNAL.get(name)
        if inner is None:
            return False
        if name == "OFFBOARD" and by == "command" and not self.offboard_signal(t_s):
            return False
        if name == "MISSION" and len(self.items) <= 1:
            return False
        if not self.set_mode(inner, t_s, state, by):
            return False
        if name == "OFFBOARD" and self._flight == "GUIDED" and self._last_setpoint is not None:
            super()._setpoint(self._last_setpoint, t_s, state)  # it flies the latest setpoint at once
            self.guided.last_s = self._signal_last_s
        elif name == "POSCTL" and self._flight == "STABILIZE":
            self.pilot_velocity = STILL  # centred sticks: brake and hold position
        return True

    def offboard_signal(self, t_s: float) -> bool:
        """The offboard signal is present and has lasted long enough for OFFBOARD to be engaged."""
        return (self._signal_start_s is not None and t_s - self._signal_last_s <= self.px4_params["COM_OF_LOSS_T"]
                and t_s - self._signal_start_s >= OFFBOARD_SIGNAL_MIN_S)

    def pilot_takeover(self, t_s: float, state: State, mode: str, velocity_mps: tuple[float, float] | None) -> None:
        if not self.set_px4_mode(mode, t_s, state, "pilot"):
            self.emit("mode_refused", t_s, mode=mode, by="pilot")
            return
        if mode == "POSCTL" and velocity_mps is not None:
            self.pilot_velocity = Velocity(velocity_mps[0], velocity_mps[1], 0.0)

    # -- flying -----------------------------------------------------------------------------------
    def tick(self, t_s: float, state: State, broadcast: Send) -> Velocity:
        if (self._flight == "GUIDED" and self._mode == "GUIDED"
                and t_s - self._signal_last_s > self.px4_params["COM_OF_LOSS_T"]):
            action = LOSS_ACTIONS.get(int(self.px4_params["COM_OBL_RC_ACT"]), "HOLD")
            if not self.set_px4_mode(action, t_s, state, "failsafe"):
                self.set_px4_mode("HOLD", t_s, state, "failsafe")
        return super().tick(t_s, state, broadcast)

    # -- messages ---------------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, t_s: float, state: State, reply: Send,
               broadcast: Send) -> bool | None:
        kind = msg.get_type()
        if kind in _SETPOINTS:
            if t_s - self._signal_last_s > self.px4_params["COM_OF_LOSS_T"]:
                self._signal_start_s = t_s  # a new stream
            self._signal_last_s = t_s
            self._last_setpoint = msg
            if self._flight != "GUIDED":
                return False  # outside OFFBOARD a setpoint only keeps the signal alive
            return self._setpoint(msg, t_s, state)
        if kind == "SET_MODE":
            ok = False
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                ok = self.set_px4_mode(mode_name(Family.PX4, msg.custom_mode), t_s, state, "command")
                result = ACK if ok else REJECTED
            else:
                result = int(mavlink.MAV_RESULT_DENIED)
            reply(wire.command_ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, msg.get_srcSystem(),
                                   msg.get_srcComponent()))
            return ok
        if kind.startswith("PARAM_"):
            return self.px4_params.handle(msg, reply, broadcast)
        return super().handle(msg, t_s, state, reply, broadcast)

    def _run_command(self, cmd: int, p: tuple[float, ...], t_s: float, state: State, reply: Send,
                     msg: mavlink.MAVLink_message) -> int:
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return int(mavlink.MAV_RESULT_DENIED)
            main, sub = int(p[1]) & 0xFF, int(p[2]) & 0xFF
            if main == PX4_MAIN_AUTO and sub == 0:
                name = "MISSION"
            else:
                name = mode_name(Family.PX4, px4_custom_mode(main, sub))
            return ACK if self.set_px4_mode(name, t_s, state, "command") else REJECTED
        if cmd == mavlink.MAV_CMD_MISSION_START:
            if len(self.items) <= 1:
                return int(mavlink.MAV_RESULT_DENIED)
            return ACK if self.set_px4_mode("MISSION", t_s, state, "command") else REJECTED
        if cmd in (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND):
            name = "RTL" if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH else "LAND"
            return ACK if self.set_px4_mode(name, t_s, state, "command") else REJECTED
        return super()._run_command(cmd, p, t_s, state, reply, msg)


register("px4", Px4)
