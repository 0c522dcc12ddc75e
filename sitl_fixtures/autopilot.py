"""Autopilot personalities: the flight software of one simulated vehicle, behind one interface.

The simulator (:mod:`sitl_fixtures.sim`) owns what is the same for every autopilot: links
and their MAVLink framing, message streams and SET_MESSAGE_INTERVAL, the physics ticks
(:mod:`sitl_fixtures.vehicle`), the scenario's faults (link loss, a pilot taking over) and
the truth it writes.  Everything the flight software decides is an :class:`Autopilot`'s:

* its identity on the wire: :meth:`Autopilot.heartbeat` (autopilot id, vehicle type,
  base_mode / custom_mode encoding of its flight modes), component id;
* what it answers: :meth:`Autopilot.handle` gets every message addressed to it (commands,
  setpoints, the mission and parameter protocols) with a ``reply`` (the link it came in on,
  as this vehicle) and a ``broadcast`` (every link that carries the vehicle);
* how it flies: :meth:`Autopilot.tick` is called at the start of every physics tick with the
  exact state and returns the velocity the flight mode asks for, within :meth:`Autopilot.limits`;
* what it reports: :meth:`Autopilot.position_target` (its current position target, local
  metres, or None), :meth:`Autopilot.message` for the other streamable messages
  (MISSION_CURRENT, EXTENDED_SYS_STATE, AUTOPILOT_VERSION ...);
* what the referee should know: :meth:`Autopilot.emit` queues truth events (mode changes with
  who made them, waypoints reached, mission complete, arming) that the simulator writes out.

A personality is a class (the :class:`Personality` protocol: ``(spec, world) -> Autopilot``)
registered in :data:`PERSONALITIES` under the scenario's ``autopilot`` key; its mode names
are declared in :mod:`sitl_fixtures.scenario` (``AUTOPILOTS``, ``START_MODES``,
``PILOT_MODES``, ``MISSION_MODES``) so that scenario files are checked without importing
it.  ArduCopter is :class:`sitl_fixtures.ardupilot.ArduCopter`; shared pieces for others:
:class:`ParamTable` (the parameter protocol) and :class:`sitl_fixtures.mission.MissionServer`
(the mission protocol).
"""

from __future__ import annotations

import abc
import importlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

from adapters.mav import mavlink
from gcs.geodesy import LocalFrame
from sitl_fixtures import wire
from sitl_fixtures.motion import Leg, State
from sitl_fixtures.scenario import Station, VehicleSpec
from sitl_fixtures.vehicle import Limits, Velocity

Send = Callable[[mavlink.MAVLink_message], None]
Point = tuple[float, float, float]  # east, north (m), altitude MSL (m)


@dataclass(frozen=True)
class World:
    """What every autopilot of one run shares: the local frame, the station, the scenario's length, and how
    long after boot mission uploads are refused (``--mission-ready-s``)."""

    frame: LocalFrame
    station: Station
    duration_s: float
    tick_s: float
    mission_ready_s: float = 2.0


@dataclass(frozen=True, slots=True)
class SimEvent:
    """A truth event (``kind``: "mode", "waypoint", "mission_complete", "armed" ...) at sim time ``t_s``."""

    kind: str
    t_s: float
    fields: Mapping[str, Any] = field(default_factory=dict)


class Autopilot(abc.ABC):
    """One vehicle's flight software.  Subclasses implement a personality (see the module docstring)."""

    personality: ClassVar[str] = ""
    #: Message ids this autopilot can stream on request, beyond HEARTBEAT, GLOBAL_POSITION_INT,
    #: POSITION_TARGET_GLOBAL_INT and ADSB_VEHICLE (which the simulator builds).
    extra_streams: ClassVar[frozenset[int]] = frozenset()

    def __init__(self, spec: VehicleSpec, world: World) -> None:
        self.spec, self.world = spec, world
        self.sysid = spec.sysid
        self.compid = wire.COMPONENT_ID
        self.events: list[SimEvent] = []

    # -- identity and reports ------------------------------------------------------------
    @property
    @abc.abstractmethod
    def mode(self) -> str:
        """The flight mode it reports (its HEARTBEAT's)."""

    @abc.abstractmethod
    def initial_leg(self) -> Leg:
        """Position and velocity at t = 0."""

    @abc.abstractmethod
    def heartbeat(self) -> mavlink.MAVLink_message: ...

    @abc.abstractmethod
    def limits(self) -> Limits:
        """The kinematic limits the physics applies now (parameters may change them)."""

    @abc.abstractmethod
    def position_target(self) -> Point | None:
        """Its current position target (reported as POSITION_TARGET_GLOBAL_INT), None when it has none."""

    def position_target_message(self, geo: wire.Geo, t_s: float) -> mavlink.MAVLink_message:
        """POSITION_TARGET_GLOBAL_INT of the target at ``geo``."""
        return wire.target_global_int(geo, t_s)

    def message(self, msgid: int, t_s: float) -> mavlink.MAVLink_message | None:
        """One of :attr:`extra_streams` as of now (None: nothing to send)."""
        return None

    # -- behaviour --------------------------------------------------------------------------
    @abc.abstractmethod
    def handle(self, msg: mavlink.MAVLink_message, t_s: float, state: State, reply: Send,
               broadcast: Send) -> bool | None:
        """Act on a message addressed to this vehicle.  Returns whether it acted on it (for the truth's
        ``received`` events), None for a message it does not know."""

    @abc.abstractmethod
    def tick(self, t_s: float, state: State, broadcast: Send) -> Velocity:
        """Start of a physics tick at ``t_s``: run the flight mode, return the velocity it asks for."""

    @abc.abstractmethod
    def pilot_takeover(self, t_s: float, state: State, mode: str, velocity_mps: tuple[float, float] | None) -> None:
        """The scenario's pilot switches to ``mode`` (and flies ``velocity_mps``, or holds its own)."""

    # -- for subclasses ---------------------------------------------------------------------
    def emit(self, kind: str, t_s: float, **fields: Any) -> None:
        self.events.append(SimEvent(kind, t_s, fields))

    def drain_events(self) -> list[SimEvent]:
        out, self.events = self.events, []
        return out

    def to_local(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float]:
        """East, north (m) of a WGS84 point at altitude ``alt_m`` (the inverse of the wire's conversion)."""
        e, n, _ = self.world.frame.to_enu(lat_deg, lon_deg, alt_m)
        return float(e), float(n)

    def own_ned_to_local(self, state: State, vn_mps: float, ve_mps: float, vd_mps: float) -> Velocity:
        """A velocity on the vehicle's own north/east/down axes -> the model's (station east, north; altitude rate)."""
        lat, lon = self.world.frame.geodetic_at_altitude(state.east_m, state.north_m, state.alt_m)
        e, n, _ = self.world.frame.velocity_to_frame(lat, lon, vn_mps, ve_mps, -vd_mps)
        return Velocity(float(e), float(n), -vd_mps)


class Personality(Protocol):
    """A personality: builds the autopilot of one scenario vehicle."""

    def __call__(self, spec: VehicleSpec, world: World) -> Autopilot: ...


@dataclass
class Param:
    """One parameter: name (up to 16 characters), MAV_PARAM_TYPE, value."""

    name: str
    param_type: int
    value: float


INTEGER_PARAM_TYPES = frozenset({mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8,
                                 mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT16,
                                 mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32})


class ParamTable:
    """The parameter protocol over a fixed table, as ArduPilot answers it (GCS_Param.cpp):

    * PARAM_REQUEST_READ by index (``param_index`` >= 0) or by name (``param_index`` -1) ->
      PARAM_VALUE on the requesting link, with the requested ``param_index`` (so -1, sent as
      65535, when asked by name); an unknown name or index gets no answer;
    * PARAM_REQUEST_LIST -> every parameter, indices 0 .. count-1, on the requesting link;
    * PARAM_SET of a known name with a finite value -> set (integers rounded), then PARAM_VALUE
      (index -1) on every link carrying the vehicle; unknown names and non-finite values are ignored.

    Values are sent as floats (C cast) with the parameter's own MAV_PARAM_TYPE.
    """

    def __init__(self, params: Sequence[Param], on_set: Callable[[str, float], None] | None = None) -> None:
        self._params = list(params)
        self._by_name = {p.name: p for p in self._params}
        self._on_set = on_set

    def __getitem__(self, name: str) -> float:
        return self._by_name[name].value

    def set(self, name: str, value: float) -> bool:
        p = self._by_name.get(name)
        if p is None or not math.isfinite(value):
            return False
        p.value = float(round(value)) if p.param_type in INTEGER_PARAM_TYPES else float(value)
        if self._on_set is not None:
            self._on_set(name, p.value)
        return True

    def _value(self, p: Param, index: int) -> mavlink.MAVLink_param_value_message:
        return wire.param_value(p.name, p.value, p.param_type, len(self._params), index)

    def handle(self, msg: mavlink.MAVLink_message, reply: Send, broadcast: Send) -> bool | None:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index >= len(self._params):
                    return False
                reply(self._value(self._params[msg.param_index], msg.param_index))
                return True
            p = self._by_name.get(_param_id(msg.param_id))
            if p is None:
                return False
            reply(self._value(p, -1))
            return True
        if kind == "PARAM_REQUEST_LIST":
            for i, p in enumerate(self._params):
                reply(self._value(p, i))
            return True
        if kind == "PARAM_SET":
            name = _param_id(msg.param_id)
            if not self.set(name, msg.param_value):
                return False
            broadcast(self._value(self._by_name[name], -1))
            return True
        return None


def _param_id(raw: str | bytes) -> str:
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    return text.split("\x00", 1)[0]


PERSONALITIES: dict[str, Personality] = {}
#: Modules that register a personality when imported (a new personality adds its module here).
PERSONALITY_MODULES = ("sitl_fixtures.ardupilot", "sitl_fixtures.px4")


def register(name: str, personality: Personality) -> None:
    """Make ``personality`` available as scenario ``autopilot = name``."""
    PERSONALITIES[name] = personality


def build(spec: VehicleSpec, world: World) -> Autopilot:
    """The autopilot of a scenario vehicle, by its ``autopilot`` key."""
    for module in PERSONALITY_MODULES:
        importlib.import_module(module)  # each registers itself
    try:
        personality = PERSONALITIES[spec.autopilot]
    except KeyError:
        raise ValueError(f"no autopilot personality {spec.autopilot!r} (known: {', '.join(PERSONALITIES)})") from None
    return personality(spec, world)
