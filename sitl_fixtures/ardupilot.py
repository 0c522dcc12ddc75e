"""The ArduCopter personality: flight modes, commands, missions and parameters as ArduCopter 4.x has them.

Built from ArduPilot's documented behaviour and source (GCS_MAVLink, AP_Mission,
ArduCopter mode_*.cpp); what is simplified is said where it is done and listed in
``docs/sitl_fixtures.md``.

Identity: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, component 1.  HEARTBEAT base_mode
= CUSTOM_MODE_ENABLED | STABILIZE_ENABLED | MANUAL_INPUT_ENABLED, | GUIDED_ENABLED while a
position-controlled mode flies, | SAFETY_ARMED when armed; custom_mode = the mode number;
system_status STANDBY on the ground, ACTIVE in the air.

Modes (custom_mode): STABILIZE 0, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9.

* GUIDED: entered braking to a stop (velocity control, target zero; no position target).
  SET_POSITION_TARGET_LOCAL_NED (frames LOCAL_NED, LOCAL_OFFSET_NED; a BODY frame or any
  other stops the vehicle, as ArduCopter does for a frame it does not take) and
  SET_POSITION_TARGET_GLOBAL_INT (GLOBAL, RELATIVE_ALT, TERRAIN_ALT: terrain taken as flat at
  home) set a target: a position (flown at WPNAV_SPEED, or the DO_CHANGE_SPEED speed, stopping
  on it; reported as POSITION_TARGET_GLOBAL_INT) or a velocity (NED, capped at WPNAV_SPEED,
  vz = 0 holds altitude; no position target).  ``type_mask``: any of X/Y/Z ignore bits = no
  position, any of VX/VY/VZ = no velocity (ArduCopter's reading); position + velocity flies to
  the position; acceleration-only targets are ignored (simplified); yaw is ignored (no yaw
  model).  GUID_TIMEOUT (3 s) after the last velocity setpoint, it brakes to zero and holds.
  Setpoints outside GUIDED are ignored.  MAV_CMD_NAV_TAKEOFF (armed, on the ground): climbs
  at WPNAV_SPEED_UP to param7 m above home, then holds there as a position target.
* AUTO: the mission (seq 0 = home).  NAV_WAYPOINT flown at min(mission speed, WPNAV_SPEED)
  (DO_CHANGE_SPEED items and commands set the mission speed), straight at the waypoint, passed
  within WPNAV_RADIUS (3D) unless it is the last one or has a hold time (param1), which are
  stopped on; then MISSION_ITEM_REACHED on every link.  NAV_TAKEOFF climbs to its altitude
  (done at once if already above); NAV_LOITER_UNLIM flies to its point and holds forever;
  other nav commands are skipped (simplified).  After the last item: mission complete, holds
  there, still AUTO (ArduCopter's AUTO loiter), no position target.  Entering AUTO needs a
  mission (more than home) and, armed on the ground, a first NAV_TAKEOFF; it resumes at the
  current item (MIS_RESTART = 0; a completed mission restarts from the first item).
  Simplified: the mission speed survives leaving and re-entering AUTO.
* LOITER: brakes and holds position.  STABILIZE: a pilot flies; the vehicle holds the velocity
  it had (or the scenario pilot's), no speed cap.  RTL: climbs to RTL_ALT above home if lower,
  flies home, descends at LAND_SPEED, lands, disarms.  LAND: brakes, descends, lands, disarms.

Commands (COMMAND_LONG and COMMAND_INT), answered with COMMAND_ACK to the sender: DO_SET_MODE
(param1 needs CUSTOM_MODE_ENABLED else DENIED; param2 the mode; refused: FAILED), the SET_MODE
message (ACK command 11), COMPONENT_ARM_DISARM (arm on the ground in STABILIZE / GUIDED /
LOITER; disarm on the ground; disarming in the air is FAILED, even forced: simplified),
NAV_TAKEOFF, DO_CHANGE_SPEED (param2 m/s, GUIDED / AUTO / RTL), MISSION_START,
DO_SET_MISSION_CURRENT, NAV_RETURN_TO_LAUNCH, NAV_LAND (the simulator itself answers
SET_MESSAGE_INTERVAL, REQUEST_MESSAGE and REQUEST_AUTOPILOT_CAPABILITIES);
anything else UNSUPPORTED.  MISSION_SET_CURRENT answers with MISSION_CURRENT.

Parameters (PARAM_* through :class:`~sitl_fixtures.autopilot.ParamTable`): SYSID_THISMAV,
WPNAV_SPEED (cm/s, 1000), WPNAV_ACCEL (cm/s², 250), WPNAV_RADIUS (cm, 200), WPNAV_SPEED_UP
(250), WPNAV_SPEED_DN (150), WPNAV_ACCEL_Z (100), GUID_TIMEOUT (s, 3), DISARM_DELAY (s, 10),
RTL_ALT (cm, 1500), LAND_SPEED (cm/s, 50), MIS_RESTART (0), FS_GCS_ENABLE (0: no GCS failsafe,
ArduCopter's default, so a lost link changes nothing).  A PARAM_SET takes effect at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from adapters.mav import mavlink
from sitl_fixtures import wire
from sitl_fixtures.autopilot import Autopilot, Param, ParamTable, Point, Send, World, register
from sitl_fixtures.mission import GLOBAL_FRAMES, MissionItem, MissionServer
from sitl_fixtures.motion import STILL_SPEED_MPS, Leg, State
from sitl_fixtures.scenario import MODES, VehicleSpec
from sitl_fixtures.vehicle import STILL, Limits, Velocity, cap_horizontal, stop_speed_mps, toward

MODE_NAMES = {number: name for name, number in MODES.items()}
#: Modes flown by the position controller (base_mode GUIDED_ENABLED while flying).
POSITION_MODES = frozenset({"AUTO", "GUIDED", "LOITER", "RTL", "LAND"})
ARMABLE_MODES = frozenset({"STABILIZE", "GUIDED", "LOITER"})
FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that forces
LANDED_M = 0.01  # within this of the ground, slow and descending-or-still: landed
ARRIVED_M = 0.05  # a vertical target (takeoff) is reached within this
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
NAV_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM,
                          mavlink.MAV_CMD_NAV_LOITER_TURNS, mavlink.MAV_CMD_NAV_LOITER_TIME,
                          mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND,
                          mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT,
                          mavlink.MAV_CMD_NAV_LOITER_TO_ALT, mavlink.MAV_CMD_NAV_DELAY})
RELATIVE_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                             mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_ACC_IGNORE = 0b111 << 6
ACK = mavlink.MAV_RESULT_ACCEPTED


def _params(spec: VehicleSpec) -> list[Param]:
    m = spec.motion
    speed = spec.wpnav_speed_mps
    if speed is None:  # a scenario faster than the default cap raises it, so that it flies as written
        fastest = m.speed_mps if m.speed_mps is not None else math.hypot(*(m.velocity_mps or (0.0, 0.0)))
        speed = max(10.0, fastest)
    real, i8, i16, i32 = (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16,
                          mavlink.MAV_PARAM_TYPE_INT32)
    return [
        Param("SYSID_THISMAV", i16, float(spec.sysid)),
        Param("WPNAV_SPEED", real, speed * 100.0),
        Param("WPNAV_ACCEL", real, (spec.wpnav_accel_mps2 or 2.5) * 100.0),
        Param("WPNAV_RADIUS", real, 200.0),
        Param("WPNAV_SPEED_UP", real, max(250.0, m.climb_mps * 100.0)),
        Param("WPNAV_SPEED_DN", real, max(150.0, -m.climb_mps * 100.0)),
        Param("WPNAV_ACCEL_Z", real, 100.0),
        Param("GUID_TIMEOUT", real, 3.0),
        Param("DISARM_DELAY", i16, 10.0),
        Param("RTL_ALT", i32, 1500.0),
        Param("LAND_SPEED", i16, 50.0),
        Param("MIS_RESTART", i8, 0.0),
        Param("FS_GCS_ENABLE", i8, 0.0),
    ]


@dataclass
class _Guided:
    """GUIDED's target: a velocity (``last_s`` None: scripted by the scenario, no timeout), a
    position, or a takeoff altitude."""

    kind: str = "velocity"  # "velocity" | "position" | "takeoff"
    velocity: Velocity = STILL
    target: Point | None = None
    last_s: float | None = None


class ArduCopter(Autopilot):
    """ArduCopter 4.x, as far as a ground station sees it (see the module docstring)."""

    personality: ClassVar[str] = "ardupilot"
    extra_streams: ClassVar[frozenset[int]] = frozenset({
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION})

    def __init__(self, spec: VehicleSpec, world: World) -> None:
        super().__init__(spec, world)
        m = spec.motion
        self.home: Point = (m.start_m[0], m.start_m[1], world.station.alt_m)
        self.params = ParamTable(_params(spec))
        self.armed = not spec.on_ground
        self.landed = spec.on_ground
        self.taking_off = False
        self._armed_s = 0.0
        self._mode = spec.mode  # what it reports
        self._flight = spec.mode  # what it flies (differs only for ignore_commands)
        self.guided = _Guided()
        self.guided_speed_mps: float | None = None  # DO_CHANGE_SPEED in GUIDED
        self.pilot_velocity = STILL
        self.rtl_phase = ""
        self.rtl_alt_m = 0.0
        # the mission
        self.items: list[MissionItem] = [self._home_item()]
        self.cur = 0  # current nav item (0: none yet)
        self.mission_state = "idle"  # idle (never started), running, stopped, complete
        self.mission_speed_mps: float | None = None
        self.nav_target: Point | None = None
        self.reached_s: float | None = None
        self.server = MissionServer(lambda: self.items, self._check_item, self._install, lambda: self.cur,
                                    busy_until_s=world.mission_ready_s)
        self._setup(spec)
        self.emit("mode", 0.0, mode=spec.mode, by="scenario")

    # -- the scenario's start -----------------------------------------------------------------
    def _home_item(self) -> MissionItem:
        e, n, alt = self.home
        lat, lon = self.world.frame.geodetic_at_altitude(e, n, alt)
        return MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL, x=round(float(lat) * 1e7),
                           y=round(float(lon) * 1e7), z=alt, local_m=self.home)

    def _waypoint(self, e: float, n: float, alt: float) -> MissionItem:
        lat, lon = self.world.frame.geodetic_at_altitude(e, n, alt)
        return MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           x=round(float(lat) * 1e7), y=round(float(lon) * 1e7), z=alt - self.home[2],
                           local_m=(e, n, alt))

    def _setup(self, spec: VehicleSpec) -> None:
        m = spec.motion
        first = m.legs()[0]
        if spec.mode == "AUTO":
            items = [self.items[0]]
            if spec.on_ground:
                items.append(MissionItem(mavlink.MAV_CMD_NAV_TAKEOFF, z=m.alt_m - self.home[2]))
            if m.speed_mps is not None:
                items.append(MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_FRAME_MISSION, 1.0, m.speed_mps,
                                         -1.0))
            if m.goal_m is not None:
                t, (e, n) = 0.0, m.start_m
                for we, wn in m.waypoints_m:
                    t += math.hypot(we - e, wn - n) / (m.speed_mps or 1.0)
                    e, n = we, wn
                    items.append(self._waypoint(we, wn, m.alt_m + (0.0 if spec.on_ground else m.climb_mps * t)))
            else:  # a velocity: one waypoint far along it, beyond the end of the scenario
                horizon_s = self.world.duration_s + 600.0
                items.append(self._waypoint(m.start_m[0] + first.ve_mps * horizon_s,
                                            m.start_m[1] + first.vn_mps * horizon_s, m.alt_m + m.climb_mps * horizon_s))
                if math.hypot(first.ve_mps, first.vn_mps) > 0.0:
                    items.insert(1, MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_FRAME_MISSION, 1.0,
                                                math.hypot(first.ve_mps, first.vn_mps), -1.0))
            self.items = items
            if not spec.on_ground:
                self._start_mission(0.0, first.at(0.0))
        elif spec.mode == "GUIDED" and not spec.on_ground:
            if m.goal_m is not None:
                arrive_s = math.hypot(m.goal_m[0] - m.start_m[0], m.goal_m[1] - m.start_m[1]) / (m.speed_mps or 1.0)
                self.guided = _Guided("position", target=(m.goal_m[0], m.goal_m[1], m.alt_m + m.climb_mps * arrive_s))
                self.guided_speed_mps = m.speed_mps
            else:  # scripted: as if a companion computer kept streaming it
                self.guided = _Guided("velocity", Velocity(first.ve_mps, first.vn_mps, first.vu_mps))
        elif spec.mode == "STABILIZE":
            self.pilot_velocity = Velocity(first.ve_mps, first.vn_mps, first.vu_mps)

    def initial_leg(self) -> Leg:
        if self.spec.on_ground:
            return Leg(0.0, self.home[0], self.home[1], self.home[2], 0.0, 0.0, 0.0)
        return self.spec.motion.legs()[0]

    # -- reports --------------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self._mode

    def heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if self._mode in POSITION_MODES and not self.landed:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_STANDBY if self.landed else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base, MODES[self._mode], status, 3)

    def limits(self) -> Limits:
        p = self.params
        return Limits(max(p["WPNAV_SPEED"], 20.0) / 100.0, max(p["WPNAV_ACCEL"], 50.0) / 100.0,
                      max(p["WPNAV_SPEED_UP"], 10.0) / 100.0, max(abs(p["WPNAV_SPEED_DN"]), 10.0) / 100.0,
                      max(p["WPNAV_ACCEL_Z"], 50.0) / 100.0)

    def position_target(self) -> Point | None:
        if self._flight == "GUIDED" and self.guided.kind == "position":
            return self.guided.target
        if (self._flight == "AUTO" and self.mission_state == "running"
                and self.items[self.cur].command == mavlink.MAV_CMD_NAV_WAYPOINT):
            return self.nav_target
        return None

    def landed_state(self) -> int:
        if self.taking_off:
            return int(mavlink.MAV_LANDED_STATE_TAKEOFF)
        if self.landed:
            return int(mavlink.MAV_LANDED_STATE_ON_GROUND)
        if self._flight == "LAND" or (self._flight == "RTL" and self.rtl_phase == "land"):
            return int(mavlink.MAV_LANDED_STATE_LANDING)
        return int(mavlink.MAV_LANDED_STATE_IN_AIR)

    def mission_current(self) -> mavlink.MAVLink_mission_current_message:
        if len(self.items) <= 1:
            state, total = mavlink.MISSION_STATE_NO_MISSION, 0xFFFF
        else:
            total = len(self.items) - 1
            state = {"idle": mavlink.MISSION_STATE_NOT_STARTED, "running": mavlink.MISSION_STATE_ACTIVE,
                     "stopped": mavlink.MISSION_STATE_PAUSED, "complete": mavlink.MISSION_STATE_COMPLETE
                     }[self.mission_state]
        return mavlink.MAVLink_mission_current_message(self.cur, total, state, 1 if self._mode == "AUTO" else 2)

    def message(self, msgid: int, t_s: float) -> mavlink.MAVLink_message | None:
        if msgid == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.mission_current()
        if msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return wire.extended_sys_state(self.landed_state())
        if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(
                CAPABILITIES, (4 << 24) | (5 << 16) | (0 << 8) | 255, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                self.sysid)
        return None

    # -- modes ------------------------------------------------------------------------------------
    def set_mode(self, mode: str, t_s: float, state: State, by: str) -> bool:
        """Switch to ``mode``; False when ArduCopter would refuse (the mode stays)."""
        if mode not in MODES:
            return False
        if mode == self._mode:
            return True
        if by == "command" and self.spec.ignore_commands:  # a broken autopilot: reports it, flies on
            self._mode = mode
            self.emit("mode", t_s, mode=mode, by=by)
            return True
        if mode == "AUTO":
            if len(self.items) <= 1:
                return False
            if self.armed and self.landed and self._first_nav().command != mavlink.MAV_CMD_NAV_TAKEOFF:
                return False  # "Auto: Missing Takeoff Cmd"
        if self._flight == "AUTO" and self.mission_state == "running":
            self.mission_state = "stopped"
        self._mode = self._flight = mode
        if mode == "GUIDED":
            self.guided = _Guided()
            self.guided_speed_mps = None
        elif mode == "AUTO":
            if self.mission_state in ("idle", "complete") or self.params["MIS_RESTART"] != 0:
                self._start_mission(t_s, state)
            else:
                self.mission_state = "running"
                self._start_nav(state)
        elif mode == "STABILIZE":
            self.pilot_velocity = Velocity(state.ve_mps, state.vn_mps, 0.0)
        elif mode == "RTL":
            self.rtl_phase = "climb"
            self.rtl_alt_m = max(state.alt_m, self.home[2] + self.params["RTL_ALT"] / 100.0)
        self.emit("mode", t_s, mode=mode, by=by)
        return True

    def pilot_takeover(self, t_s: float, state: State, mode: str, velocity_mps: tuple[float, float] | None) -> None:
        if not self.set_mode(mode, t_s, state, "pilot"):
            self.emit("mode_refused", t_s, mode=mode, by="pilot")
            return
        if mode == "STABILIZE":
            self.pilot_velocity = (Velocity(state.ve_mps, state.vn_mps, 0.0) if velocity_mps is None
                                   else Velocity(velocity_mps[0], velocity_mps[1], 0.0))

    # -- the mission ------------------------------------------------------------------------------
    def _first_nav(self) -> MissionItem:
        for item in self.items[1:]:
            if item.command in NAV_COMMANDS:
                return item
        return self.items[0]

    def _check_item(self, item: MissionItem) -> MissionItem | int:
        if item.command in NAV_COMMANDS and item.command != mavlink.MAV_CMD_NAV_TAKEOFF:
            if item.frame not in GLOBAL_FRAMES:
                return int(mavlink.MAV_MISSION_UNSUPPORTED_FRAME)
            if not (-90e7 <= item.x <= 90e7 and -180e7 <= item.y <= 180e7):
                return int(mavlink.MAV_MISSION_INVALID_PARAM5_X)
        return item

    def _install(self, items: list[MissionItem], t_s: float) -> None:
        """A new mission (seq 0 kept as home, as ArduPilot does)."""
        self.items = [self.items[0], *items[1:]]
        if self.cur >= len(self.items):
            self.cur = 0
            if self.mission_state == "running":
                self._complete(t_s)
            else:
                self.mission_state = "idle"
        elif self.mission_state == "running":
            self.nav_target = None  # the current item is re-read (ArduCopter restarts the command)
            self.reached_s = None

    def _alt_of(self, item: MissionItem, state: State) -> float:
        if item.frame in RELATIVE_FRAMES or item.frame == mavlink.MAV_FRAME_MISSION:
            return state.alt_m if item.z == 0.0 else self.home[2] + item.z
        return item.z

    def _start_nav(self, state: State) -> None:
        """Resolve the current nav item's target from where the vehicle is."""
        item = self.items[self.cur]
        self.reached_s = None
        if item.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt = self._alt_of(item, state) if item.z != 0.0 else state.alt_m
            self.nav_target = (state.east_m, state.north_m, max(alt, state.alt_m + (1.0 if self.landed else 0.0)))
            if self.landed:
                self.landed, self.taking_off = False, True
            return
        if item.local_m is not None:
            self.nav_target = item.local_m
        elif item.x == 0 and item.y == 0:
            self.nav_target = (state.east_m, state.north_m, self._alt_of(item, state))
        else:
            alt = self._alt_of(item, state)
            self.nav_target = (*self.to_local(item.x * 1e-7, item.y * 1e-7, alt), alt)

    def _run_do(self, item: MissionItem) -> None:
        if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0.0 and item.param1 in (0.0, 1.0):
            self.mission_speed_mps = item.param2

    def _advance_from(self, first: int, t_s: float, state: State) -> None:
        """Run DO items from ``first`` on to the next nav item and start it; none left: complete."""
        for i in range(max(first, 1), len(self.items)):
            item = self.items[i]
            if item.command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF,
                                mavlink.MAV_CMD_NAV_LOITER_UNLIM):
                self.cur = i
                self._start_nav(state)
                return
            if item.command not in NAV_COMMANDS:
                self._run_do(item)
            # other nav commands: skipped (simplified)
        self._complete(t_s)

    def _start_mission(self, t_s: float, state: State) -> None:
        self.mission_state = "running"
        self.mission_speed_mps = None
        self._advance_from(1, t_s, state)

    def _complete(self, t_s: float) -> None:
        self.mission_state = "complete"
        self.nav_target = None
        self.emit("mission_complete", t_s)

    def _mission(self, t_s: float, state: State, broadcast: Send) -> Velocity:
        if self.mission_state != "running":
            return STILL
        if self.nav_target is None:
            self._start_nav(state)
        assert self.nav_target is not None
        item, target, lim = self.items[self.cur], self.nav_target, self.limits()
        speed = min(self.mission_speed_mps or lim.speed_mps, lim.speed_mps)
        if item.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if abs(state.alt_m - target[2]) <= ARRIVED_M and abs(state.vu_mps) < STILL_SPEED_MPS:
                self.taking_off = False
                self._reached(t_s, broadcast)
                self._advance_from(self.cur + 1, t_s, state)
                return self._mission(t_s, state, broadcast) if self.mission_state == "running" else STILL
            return toward(state, target, speed, lim)
        if item.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return toward(state, target, speed, lim)
        last = not any(i.command in NAV_COMMANDS for i in self.items[self.cur + 1:])
        hold_s = max(item.param1, 0.0)
        stop = last or hold_s > 0.0
        if self.reached_s is None:
            d3 = math.dist((state.east_m, state.north_m, state.alt_m), target)
            radius = max(self.params["WPNAV_RADIUS"], 5.0) / 100.0
            slow = math.hypot(state.ve_mps, state.vn_mps) < STILL_SPEED_MPS and abs(state.vu_mps) < STILL_SPEED_MPS
            if d3 <= radius and (slow or not stop):
                self.reached_s = t_s
                self._reached(t_s, broadcast)
        if self.reached_s is not None and t_s - self.reached_s >= hold_s:
            self._advance_from(self.cur + 1, t_s, state)
            return self._mission(t_s, state, broadcast) if self.mission_state == "running" else STILL
        return toward(state, target, speed, lim, stop=stop)

    def _reached(self, t_s: float, broadcast: Send) -> None:
        broadcast(mavlink.MAVLink_mission_item_reached_message(self.cur))
        self.emit("waypoint", t_s, seq=self.cur)

    def set_current(self, seq: int, t_s: float, state: State) -> bool:
        if not 1 <= seq < len(self.items):
            return False
        if self.mission_state == "running" or self._flight == "AUTO":  # in AUTO: fly there now
            self.mission_state = "running"
            self._advance_from(seq, t_s, state)
        else:
            self.cur = seq
            if self.items[seq].command not in NAV_COMMANDS:  # find the nav item it leads to, without flying
                self.cur = next((i for i in range(seq, len(self.items)) if self.items[i].command in NAV_COMMANDS),
                                seq)
            self.mission_state = "stopped"
        return True

    # -- flying -----------------------------------------------------------------------------------
    def tick(self, t_s: float, state: State, broadcast: Send) -> Velocity:
        self.server.tick(t_s)
        if not self.armed:
            return STILL
        if self.landed and not self.taking_off:
            if t_s - self._armed_s >= self.params["DISARM_DELAY"] > 0:
                self._arm(False, t_s)  # ArduCopter disarms a vehicle left idle on the ground
            return STILL
        flight = self._flight
        if flight == "GUIDED":
            return self._guided(t_s, state)
        if flight == "AUTO":
            return self._mission(t_s, state, broadcast)
        if flight == "STABILIZE":
            return self.pilot_velocity
        if flight == "RTL":
            return self._rtl(t_s, state)
        if flight == "LAND":
            return self._land(t_s, state)
        return STILL  # LOITER: brake and hold

    def _guided(self, t_s: float, state: State) -> Velocity:
        g, lim = self.guided, self.limits()
        if g.kind == "takeoff":
            assert g.target is not None
            if abs(state.alt_m - g.target[2]) <= ARRIVED_M and abs(state.vu_mps) < STILL_SPEED_MPS:
                self.taking_off = False
                self.guided = _Guided("position", target=(state.east_m, state.north_m, g.target[2]))
                return STILL
            return toward(state, g.target, lim.speed_mps, lim)
        if g.kind == "position":
            assert g.target is not None
            return toward(state, g.target, min(self.guided_speed_mps or lim.speed_mps, lim.speed_mps), lim)
        if g.last_s is not None and t_s - g.last_s > min(max(self.params["GUID_TIMEOUT"], 0.1), 5.0):
            return STILL  # GUID_TIMEOUT: brake to zero and hold
        v = cap_horizontal(g.velocity, lim.speed_mps)
        return Velocity(v.ve_mps, v.vn_mps, max(-lim.speed_dn_mps, min(lim.speed_up_mps, v.vu_mps)))

    def _descend(self, t_s: float, state: State, speed_mps: float) -> Velocity:
        ground = self.home[2]
        if (state.alt_m - ground <= LANDED_M and abs(state.vu_mps) < STILL_SPEED_MPS
                and math.hypot(state.ve_mps, state.vn_mps) < STILL_SPEED_MPS):
            self.landed = True
            self._arm(False, t_s)
            return STILL
        lim = self.limits()
        rate = min(speed_mps, stop_speed_mps(max(state.alt_m - ground, 0.0), lim.accel_z_mps2))
        return Velocity(0.0, 0.0, -rate)

    def _land(self, t_s: float, state: State) -> Velocity:
        return self._descend(t_s, state, max(self.params["LAND_SPEED"], 30.0) / 100.0)

    def _rtl(self, t_s: float, state: State) -> Velocity:
        lim = self.limits()
        if self.rtl_phase == "climb":
            if state.alt_m >= self.rtl_alt_m - ARRIVED_M:
                self.rtl_phase = "return"
            else:
                return toward(state, (state.east_m, state.north_m, self.rtl_alt_m), lim.speed_mps, lim)
        if self.rtl_phase == "return":
            target = (self.home[0], self.home[1], self.rtl_alt_m)
            if (math.hypot(state.east_m - target[0], state.north_m - target[1]) <= ARRIVED_M
                    and math.hypot(state.ve_mps, state.vn_mps) < STILL_SPEED_MPS):
                self.rtl_phase = "land"
            else:
                return toward(state, target, lim.speed_mps, lim)
        return self._land(t_s, state)

    def _arm(self, armed: bool, t_s: float) -> None:
        if armed != self.armed:
            self.armed = armed
            self._armed_s = t_s
            self.emit("armed", t_s, armed=armed)

    # -- messages ---------------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, t_s: float, state: State, reply: Send,
               broadcast: Send) -> bool | None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            return self._command(msg, t_s, state, reply)
        if kind == "SET_MODE":
            ok = False
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                name = MODE_NAMES.get(msg.custom_mode)
                ok = name is not None and self.set_mode(name, t_s, state, "command")
                result = ACK if ok else mavlink.MAV_RESULT_FAILED
            else:
                result = mavlink.MAV_RESULT_DENIED
            reply(wire.command_ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, msg.get_srcSystem(),
                                   msg.get_srcComponent()))
            return ok
        if kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            return self._setpoint(msg, t_s, state)
        if kind == "MISSION_SET_CURRENT":
            ok = not self.spec.ignore_commands and self.set_current(msg.seq, t_s, state)
            reply(self.mission_current())
            return ok
        taken = self.server.handle(msg, t_s, reply)
        if taken is not None:
            return taken
        return self.params.handle(msg, reply, broadcast)

    def _command(self, msg: mavlink.MAVLink_message, t_s: float, state: State, reply: Send) -> bool:
        cmd = msg.command
        if msg.get_type() == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        result = self._run_command(cmd, p, t_s, state, reply, msg)
        reply(wire.command_ack(cmd, result, msg.get_srcSystem(), msg.get_srcComponent()))
        return result == ACK

    def _run_command(self, cmd: int, p: tuple[float, ...], t_s: float, state: State, reply: Send,
                     msg: mavlink.MAVLink_message) -> int:
        broken = self.spec.ignore_commands
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return int(mavlink.MAV_RESULT_DENIED)
            name = MODE_NAMES.get(int(p[1]))
            return ACK if name is not None and self.set_mode(name, t_s, state, "command") else mavlink.MAV_RESULT_FAILED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                if not self.armed:
                    if not self.landed or self._mode not in ARMABLE_MODES:
                        return int(mavlink.MAV_RESULT_FAILED)
                    self._arm(True, t_s)
                return ACK
            if p[0] == 0.0:
                if self.armed and not self.landed:
                    return int(mavlink.MAV_RESULT_FAILED)  # not even forced (param2 = 21196): simplified
                self._arm(False, t_s)
                return ACK
            return int(mavlink.MAV_RESULT_DENIED)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if self._mode != "GUIDED" or not self.armed or not self.landed:
                return int(mavlink.MAV_RESULT_FAILED)
            if not broken:
                alt = self.home[2] + max(p[6], 1.0)
                self.guided = _Guided("takeoff", target=(state.east_m, state.north_m, alt))
                self.landed, self.taking_off = False, True
                self._armed_s = t_s
            return ACK
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] <= 0.0 or p[0] in (2.0, 3.0) or self._mode not in ("GUIDED", "AUTO", "RTL"):
                return int(mavlink.MAV_RESULT_FAILED)
            if not broken:
                if self._flight == "GUIDED":
                    self.guided_speed_mps = p[1]
                else:
                    self.mission_speed_mps = p[1]
            return ACK
        if cmd == mavlink.MAV_CMD_MISSION_START:
            if not self.set_mode("AUTO", t_s, state, "command"):
                return int(mavlink.MAV_RESULT_FAILED)
            return ACK
        if cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if broken:
                return ACK
            if p[1] == 1.0:
                self.mission_state = "idle"
            return ACK if self.set_current(int(p[0]), t_s, state) else int(mavlink.MAV_RESULT_DENIED)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ACK if self.set_mode("RTL", t_s, state, "command") else int(mavlink.MAV_RESULT_FAILED)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return ACK if self.set_mode("LAND", t_s, state, "command") else int(mavlink.MAV_RESULT_FAILED)
        return int(mavlink.MAV_RESULT_UNSUPPORTED)

    def _setpoint(self, msg: mavlink.MAVLink_message, t_s: float, state: State) -> bool:
        if self._flight != "GUIDED" or self.spec.ignore_commands or self.guided.kind == "takeoff":
            return False
        mask, frame = msg.type_mask, msg.coordinate_frame
        pos_ignore, vel_ignore = bool(mask & _POS_IGNORE), bool(mask & _VEL_IGNORE)
        local = msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        if local and frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
            self.guided = _Guided()  # a frame it does not take: stop (ArduCopter re-inits GUIDED)
            return False
        if not local and frame not in GLOBAL_FRAMES:
            self.guided = _Guided()
            return False
        if not pos_ignore:
            if local:
                origin = (state.east_m, state.north_m, state.alt_m) if frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED \
                    else self.home
                target = (origin[0] + msg.y, origin[1] + msg.x, origin[2] - msg.z)
            else:
                alt = msg.alt + (self.home[2] if frame in RELATIVE_FRAMES else 0.0)
                target = (*self.to_local(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt), alt)
            self.guided = _Guided("position", target=target)
            return True
        if not vel_ignore:
            v = self.own_ned_to_local(state, msg.vx, msg.vy, msg.vz)
            self.guided = _Guided("velocity", v, last_s=t_s)
            return True
        if mask & _ACC_IGNORE == _ACC_IGNORE:
            self.guided = _Guided()  # nothing to follow: stop
        return False  # acceleration-only: not modelled


register("ardupilot", ArduCopter)
