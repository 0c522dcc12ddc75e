"""Scenario files: a strict TOML loader (and writer) with units in every key name.

::

    [scenario]
    name = "seed-table1"
    duration_s = 1800.0
    start_unix_s = 1700000000.0     # optional: UNIX time of t = 0 in recorded logs
    description = "..."             # optional

    [station]                       # origin of the local frame (x = east, y = north)
    lat_deg = 30.0
    lon_deg = 120.0
    alt_m = 10.0                    # MSL; GLOBAL_POSITION_INT relative_alt is above it

    [[vehicle]]                     # one MAVLink system, component 1
    sysid = 1
    start_m = [0.0, 9000.0]         # east, north of the station
    goal_m = [18000.0, 9000.0]      # fly there at speed_mps, then hold position
    speed_mps = 10.0
    heading_seed_deg = 0.0          # optional with goal_m: checked against it
    alt_m = 120.0                   # MSL at t = 0
    climb_mps = 0.0                 # optional
    mode = "GUIDED"                 # or "AUTO" (a mission to goal_m), "STABILIZE" (a pilot flying)

    # optional, the live simulator only (python -m sitl_fixtures.sim):
    autopilot = "ardupilot"         # the personality (ArduCopter), or "px4" (modes MISSION, HOLD, POSCTL ...)
    mission_m = [[e, n], ...]       # instead of goal_m: AUTO through these waypoints, the last the goal
    on_ground = false               # true: starts landed and disarmed at start_m (velocity_mps = [0, 0])
    wpnav_speed_mps = 10.0          # WPNAV_SPEED (default max(10, speed)); wpnav_accel_mps2 = 2.5
    ignore_commands = false         # true: ACKs mode changes, ignores setpoints (a broken autopilot)
    link_down_s = [30.0, 60.0]      # no link in [t0, t1); [t0] alone: never back
    pilot_takeover_s = 40.0         # a pilot switches to pilot_mode at that time ...
    pilot_mode = "STABILIZE"        # ... (default) and flies pilot_velocity_mps (default: holds its own)
    pilot_velocity_mps = [0.0, 3.0]

    [[traffic]]                     # an ADS-B target, relayed as ADSB_VEHICLE
    icao = "A1B2C3"
    callsign = "N123AB"             # optional, up to 8 characters
    start_m = [-20000.0, 5000.0]
    velocity_mps = [60.0, 0.0]      # east, north
    alt_m = 600.0
    altitude_type = "geometric"     # or "pressure"
    emitter_type = 1                # optional, ADSB_EMITTER_TYPE (1 = light)
    squawk = 1200                   # optional
    tslc_s = 1                      # optional, time since last communication
    invalid_flags = ["heading"]     # optional: clear these ADSB_FLAGS_VALID_* bits

The motion of a vehicle or target is given by exactly one of ``velocity_mps`` (constant
velocity), ``goal_m`` + ``speed_mps`` (fly to the goal, then hold) or
``heading_seed_deg`` + ``speed_mps`` (constant velocity along a heading measured
counter-clockwise from east, as in the seed paper).  An unknown key, a missing key or a
bad value raises :class:`~gcs.errors.ScenarioError` naming the key and the file.

The analytic model (:meth:`MotionSpec.legs`: canned logs, :mod:`sitl_fixtures.truth`) flies
straight lines at constant speed and stops dead at the goal; the live simulator flies the same
lines with acceleration limits (:mod:`sitl_fixtures.vehicle`), so the two agree until a vehicle
nears a waypoint or is commanded.  ``on_ground`` and the fault switches exist only live.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adapters.modes import ARDUCOPTER_NUMBERS
from gcs.errors import ScenarioError
from gcs.model import adsb_track_id, vehicle_track_id
from sitl_fixtures.motion import Leg, constant_velocity, fly_to_goal, fly_waypoints

MODES = {m: ARDUCOPTER_NUMBERS[m] for m in ("STABILIZE", "AUTO", "GUIDED", "LOITER", "RTL", "LAND")}  # custom_mode
#: Per autopilot personality: the modes a scenario vehicle may start in, the modes a pilot may
#: take it to (the first is the default ``pilot_mode``) and the mode that flies a mission.
AUTOPILOTS = ("ardupilot", "px4")
START_MODES: dict[str, tuple[str, ...]] = {"ardupilot": ("GUIDED", "AUTO", "STABILIZE"),
                                           "px4": ("MISSION", "HOLD", "POSCTL")}
PILOT_MODES: dict[str, tuple[str, ...]] = {"ardupilot": ("STABILIZE", "LOITER", "RTL", "LAND", "GUIDED", "AUTO"),
                                           "px4": ("POSCTL", "HOLD", "RTL", "LAND", "MISSION")}
MISSION_MODES: dict[str, str] = {"ardupilot": "AUTO", "px4": "MISSION"}
ALTITUDE_TYPES = ("pressure", "geometric")  # ADSB_ALTITUDE_TYPE 0 / 1
FLAG_NAMES = ("coords", "altitude", "heading", "velocity", "callsign", "squawk", "vertical_velocity")
DEFAULT_START_UNIX_S = 1_700_000_000.0
_HEADING_TOLERANCE_DEG = 0.5
_CALLSIGN = re.compile(r"[A-Z0-9 ]{0,8}")
_REQUIRED: Any = object()


@dataclass(frozen=True)
class Station:
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


@dataclass(frozen=True)
class MotionSpec:
    """How a track moves, as written in the file (local metres, MSL altitude)."""

    start_m: tuple[float, float]
    alt_m: float
    climb_mps: float = 0.0
    velocity_mps: tuple[float, float] | None = None  # constant velocity ...
    goal_m: tuple[float, float] | None = None  # ... or fly to goal_m at speed_mps, then hold
    speed_mps: float | None = None
    via_m: tuple[tuple[float, float], ...] = ()  # waypoints before goal_m (scenario key mission_m)

    @property
    def waypoints_m(self) -> tuple[tuple[float, float], ...]:
        """Every waypoint in order, the goal last (empty without a goal)."""
        return () if self.goal_m is None else (*self.via_m, self.goal_m)

    def legs(self) -> tuple[Leg, ...]:
        if self.goal_m is not None and self.speed_mps is not None:
            if self.via_m:
                return fly_waypoints(self.start_m, self.alt_m, self.waypoints_m, self.speed_mps, self.climb_mps)
            return fly_to_goal(self.start_m, self.alt_m, self.goal_m, self.speed_mps, self.climb_mps)
        assert self.velocity_mps is not None
        return constant_velocity(self.start_m, self.alt_m, self.velocity_mps, self.climb_mps)


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    motion: MotionSpec
    mode: str = "GUIDED"
    # the live simulator only
    autopilot: str = "ardupilot"
    on_ground: bool = False
    wpnav_speed_mps: float | None = None  # None: max(10 m/s, the scenario speed)
    wpnav_accel_mps2: float | None = None  # None: 2.5 m/s²
    ignore_commands: bool = False
    link_down_s: tuple[float, float | None] | None = None  # [t0, t1); t1 None: never back
    pilot_takeover_s: float | None = None
    pilot_mode: str = "STABILIZE"
    pilot_velocity_mps: tuple[float, float] | None = None  # None: the pilot holds its velocity

    @property
    def track_id(self) -> str:
        return vehicle_track_id(self.sysid)


@dataclass(frozen=True)
class TrafficSpec:
    icao: int  # 24-bit ICAO address
    motion: MotionSpec
    callsign: str = ""
    altitude_type: str = "geometric"
    emitter_type: int = 1
    squawk: int = 1200
    tslc_s: int = 1
    invalid_flags: frozenset[str] = field(default_factory=frozenset)

    @property
    def track_id(self) -> str:
        return adsb_track_id(self.icao)


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    station: Station
    vehicles: tuple[VehicleSpec, ...]
    traffic: tuple[TrafficSpec, ...] = ()
    start_unix_s: float = DEFAULT_START_UNIX_S
    description: str = ""

    def tracks(self) -> list[tuple[str, tuple[Leg, ...]]]:
        """Every track as gcs names it, with its legs: vehicles first, then traffic."""
        return ([(v.track_id, v.motion.legs()) for v in self.vehicles]
                + [(t.track_id, t.motion.legs()) for t in self.traffic])


_MOTION_KEYS = ("start_m", "velocity_mps", "goal_m", "speed_mps", "heading_seed_deg", "alt_m", "climb_mps")
_LIVE_KEYS = ("autopilot", "mission_m", "on_ground", "wpnav_speed_mps", "wpnav_accel_mps2", "ignore_commands",
              "link_down_s", "pilot_takeover_s", "pilot_mode", "pilot_velocity_mps")
_KEYS = {
    "(file)": ("scenario", "station", "vehicle", "traffic"),
    "scenario": ("name", "description", "duration_s", "start_unix_s"),
    "station": ("lat_deg", "lon_deg", "alt_m"),
    "vehicle": ("sysid", "mode", *_MOTION_KEYS, *_LIVE_KEYS),
    "traffic": ("icao", "callsign", "altitude_type", "emitter_type", "squawk", "tslc_s", "invalid_flags",
                *_MOTION_KEYS),
}


class _Table:
    """Reads typed keys from one TOML table of kind ``kind``; unknown keys are rejected up front
    (a misspelt key is reported as itself, not as the key it was meant to be)."""

    def __init__(self, data: Any, kind: str, where: str, source: str) -> None:
        self.where, self.source = where, source
        if not isinstance(data, Mapping):
            self.fail("", "expected a table")
        self._data: Mapping[str, Any] = data
        known = _KEYS[kind]
        for key in data:
            if key not in known:
                self.fail(key, f"unknown key (known: {', '.join(known)})")

    def fail(self, key: str, problem: str) -> None:
        name = f"{self.where}.{key}" if key else self.where
        raise ScenarioError(f"loading scenario {self.source}", f"{name}: {problem}")

    def has(self, key: str) -> bool:
        return key in self._data

    def _get(self, key: str, default: Any) -> Any:
        if key in self._data:
            return self._data[key]
        if default is _REQUIRED:
            self.fail(key, "missing")
        return default

    def num(self, key: str, default: Any = _REQUIRED, lo: float | None = None, hi: float | None = None,
            positive: bool = False) -> float:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value!r}")
        if positive and value <= 0.0:
            self.fail(key, f"must be > 0, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            self.fail(key, f"must be within [{lo}, {hi}], got {value!r}")
        return value

    def integer(self, key: str, default: Any = _REQUIRED, lo: int = 0, hi: int = 2**31) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"expected an integer, got {value!r}")
        if not lo <= value <= hi:
            self.fail(key, f"must be within [{lo}, {hi}], got {value!r}")
        return int(value)

    def text(self, key: str, default: Any = _REQUIRED, choices: Sequence[str] = ()) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            self.fail(key, f"expected a string, got {value!r}")
        if choices and value not in choices:
            self.fail(key, f"must be one of {', '.join(choices)}, got {value!r}")
        return str(value)

    def pair(self, key: str, default: Any = _REQUIRED) -> tuple[float, float] | None:
        value = self._get(key, default)
        if value is None:
            return None
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                           for v in value)):
            self.fail(key, f"expected [east, north], two finite numbers, got {value!r}")
        return float(value[0]), float(value[1])

    def flag(self, key: str, default: bool = False) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            self.fail(key, f"expected true or false, got {value!r}")
        return bool(value)

    def points(self, key: str) -> tuple[tuple[float, float], ...] | None:
        value = self._get(key, None)
        if value is None:
            return None
        if (not isinstance(value, list) or not value
                or not all(isinstance(p, list) and len(p) == 2 and all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in p)
                    for p in value)):
            self.fail(key, f"expected [[east, north], ...], at least one pair of finite numbers, got {value!r}")
        return tuple((float(p[0]), float(p[1])) for p in value)

    def window(self, key: str) -> tuple[float, float | None] | None:
        value = self._get(key, None)
        if value is None:
            return None
        if (not isinstance(value, list) or len(value) not in (1, 2)
                or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                           and v >= 0.0 for v in value)):
            self.fail(key, f"expected [t0_s] or [t0_s, t1_s], times >= 0, got {value!r}")
        if len(value) == 2 and value[1] <= value[0]:
            self.fail(key, f"t1_s must be after t0_s, got {value!r}")
        return float(value[0]), (float(value[1]) if len(value) == 2 else None)

    def names(self, key: str, allowed: Sequence[str]) -> frozenset[str]:
        value = self._get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, str) and v in allowed for v in value):
            self.fail(key, f"expected a list of names from {', '.join(allowed)}, got {value!r}")
        return frozenset(value)

def _motion(t: _Table) -> MotionSpec:
    start = t.pair("start_m")
    alt = t.num("alt_m", lo=-500.0, hi=30000.0)
    climb = t.num("climb_mps", 0.0, lo=-100.0, hi=100.0)
    velocity = t.pair("velocity_mps", None)
    goal = t.pair("goal_m", None)
    mission = t.points("mission_m") if t.has("mission_m") else None
    if mission is not None:
        if goal is not None:
            t.fail("mission_m", "give either goal_m or mission_m, not both")
        goal = mission[-1]
    heading = t.num("heading_seed_deg") if t.has("heading_seed_deg") else None
    speed = t.num("speed_mps", positive=True) if t.has("speed_mps") else None
    assert start is not None
    if velocity is not None:
        for key, value in (("goal_m", goal), ("speed_mps", speed), ("heading_seed_deg", heading)):
            if value is not None:
                t.fail(key, "give either velocity_mps, or speed_mps with goal_m or heading_seed_deg, not both")
        return MotionSpec(start, alt, climb, velocity_mps=velocity)
    if speed is None:
        t.fail("velocity_mps", "missing (or give speed_mps with goal_m or heading_seed_deg)")
    assert speed is not None
    if goal is None:
        if heading is None:
            t.fail("goal_m", "missing (or give heading_seed_deg or velocity_mps)")
        assert heading is not None
        rad = math.radians(heading)  # counter-clockwise from east
        return MotionSpec(start, alt, climb, velocity_mps=(speed * math.cos(rad), speed * math.sin(rad)))
    via = mission[:-1] if mission is not None else ()
    first = via[0] if via else goal
    if first == start:
        t.fail("mission_m" if mission is not None else "goal_m", "equals start_m")
    if any(a == b for a, b in zip(mission or (), (mission or ())[1:], strict=False)):
        t.fail("mission_m", "two consecutive waypoints are the same")
    if heading is not None:
        implied = math.degrees(math.atan2(first[1] - start[1], first[0] - start[0]))
        off = (heading - implied + 180.0) % 360.0 - 180.0
        if abs(off) > _HEADING_TOLERANCE_DEG:
            t.fail("heading_seed_deg", f"{heading} disagrees with start_m -> goal_m ({implied:.3f}, "
                                       "counter-clockwise from east)")
    return MotionSpec(start, alt, climb, goal_m=goal, speed_mps=speed, via_m=via)


def _vehicle(t: _Table) -> VehicleSpec:
    sysid = t.integer("sysid", lo=1, hi=255)
    autopilot = t.text("autopilot", AUTOPILOTS[0], choices=AUTOPILOTS)
    mode = t.text("mode", START_MODES[autopilot][0], choices=START_MODES[autopilot])
    motion = _motion(t)
    mission_mode = MISSION_MODES[autopilot]
    if t.has("mission_m") and mode != mission_mode:
        t.fail("mission_m", f"needs mode = {mission_mode!r} (a mission is flown in {mission_mode})")
    on_ground = t.flag("on_ground")
    if on_ground:
        if motion.velocity_mps is not None and motion.velocity_mps != (0.0, 0.0):
            t.fail("velocity_mps", "an on_ground vehicle starts still: give [0.0, 0.0] or a goal in "
                                   f"mode {mission_mode!r}")
        if motion.goal_m is not None and mode != mission_mode:
            t.fail("goal_m", f"an on_ground vehicle flies a goal as a mission: needs mode = {mission_mode!r}")
    speed = t.num("wpnav_speed_mps", positive=True) if t.has("wpnav_speed_mps") else None
    accel = t.num("wpnav_accel_mps2", positive=True) if t.has("wpnav_accel_mps2") else None
    pilot_t = t.num("pilot_takeover_s", lo=0.0) if t.has("pilot_takeover_s") else None
    pilot_modes = PILOT_MODES[autopilot]
    pilot_mode = t.text("pilot_mode", pilot_modes[0], choices=pilot_modes)
    pilot_velocity = t.pair("pilot_velocity_mps", None)
    if pilot_t is None:
        for key in ("pilot_mode", "pilot_velocity_mps"):
            if t.has(key):
                t.fail(key, "needs pilot_takeover_s")
    return VehicleSpec(sysid, motion, mode, autopilot=autopilot, on_ground=on_ground, wpnav_speed_mps=speed,
                       wpnav_accel_mps2=accel, ignore_commands=t.flag("ignore_commands"),
                       link_down_s=t.window("link_down_s"), pilot_takeover_s=pilot_t, pilot_mode=pilot_mode,
                       pilot_velocity_mps=pilot_velocity)


def _traffic(t: _Table) -> TrafficSpec:
    icao_text = t.text("icao")
    if not re.fullmatch(r"[0-9A-Fa-f]{6}", icao_text):
        t.fail("icao", f"expected 6 hex digits, got {icao_text!r}")
    callsign = t.text("callsign", "")
    if not _CALLSIGN.fullmatch(callsign):
        t.fail("callsign", f"expected up to 8 characters A-Z, 0-9 or space, got {callsign!r}")
    return TrafficSpec(
        icao=int(icao_text, 16),
        callsign=callsign,
        altitude_type=t.text("altitude_type", "geometric", choices=ALTITUDE_TYPES),
        emitter_type=t.integer("emitter_type", 1, lo=0, hi=19),
        squawk=t.integer("squawk", 1200, lo=0, hi=7777),
        tslc_s=t.integer("tslc_s", 1, lo=0, hi=255),
        invalid_flags=t.names("invalid_flags", FLAG_NAMES),
        motion=_motion(t),
    )


def _unique(items: Sequence[Any], key: str, where: str, source: str) -> None:
    seen: set[Any] = set()
    for i, item in enumerate(items):
        if item in seen:
            raise ScenarioError(f"loading scenario {source}", f"{where}[{i}].{key}: duplicate {item!r}")
        seen.add(item)


def parse_scenario(text: str, source: str = "scenario") -> Scenario:
    """Parse and validate scenario TOML ``text``; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"loading scenario {source}", f"not valid TOML: {exc}") from None
    top = _Table(data, "(file)", "(file)", source)
    head = _Table(top._get("scenario", _REQUIRED), "scenario", "scenario", source)
    name = head.text("name")
    duration = head.num("duration_s", positive=True)
    start_unix = head.num("start_unix_s", DEFAULT_START_UNIX_S, lo=0.0)
    description = head.text("description", "")
    st = _Table(top._get("station", _REQUIRED), "station", "station", source)
    station = Station(st.num("lat_deg", lo=-90.0, hi=90.0), st.num("lon_deg", lo=-180.0, hi=180.0),
                      st.num("alt_m", 0.0, lo=-500.0, hi=10000.0))
    arrays = {}
    for key in ("vehicle", "traffic"):
        rows = top._get(key, [])
        if not isinstance(rows, list):
            top.fail(key, f"expected an array of tables ([[{key}]])")
        arrays[key] = rows
    vehicles = tuple(_vehicle(_Table(r, "vehicle", f"vehicle[{i}]", source)) for i, r in enumerate(arrays["vehicle"]))
    traffic = tuple(_traffic(_Table(r, "traffic", f"traffic[{i}]", source)) for i, r in enumerate(arrays["traffic"]))
    if not vehicles:
        top.fail("vehicle", "at least one [[vehicle]] is needed (traffic is relayed by the first vehicle)")
    _unique([v.sysid for v in vehicles], "sysid", "vehicle", source)
    _unique([t.icao for t in traffic], "icao", "traffic", source)
    return Scenario(name, duration, station, vehicles, traffic, start_unix, description)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"loading scenario {p}", f"cannot read it: {exc}") from None
    return parse_scenario(text, str(p))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list | frozenset):
        return "[" + ", ".join(_toml_value(v) for v in (sorted(value) if isinstance(value, frozenset) else value)) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _motion_items(m: MotionSpec) -> list[tuple[str, Any]]:
    items: list[tuple[str, Any]] = [("start_m", m.start_m)]
    if m.velocity_mps is not None:
        items.append(("velocity_mps", m.velocity_mps))
    elif m.via_m:
        items += [("mission_m", m.waypoints_m), ("speed_mps", m.speed_mps)]
    else:
        items += [("goal_m", m.goal_m), ("speed_mps", m.speed_mps)]
    return [*items, ("alt_m", m.alt_m), ("climb_mps", m.climb_mps)]


def _live_items(v: VehicleSpec) -> list[tuple[str, Any]]:
    """The live-only keys that differ from their defaults."""
    items: list[tuple[str, Any]] = []
    if v.autopilot != AUTOPILOTS[0]:
        items.append(("autopilot", v.autopilot))
    for key in ("on_ground", "ignore_commands"):
        if getattr(v, key):
            items.append((key, True))
    for key in ("wpnav_speed_mps", "wpnav_accel_mps2", "pilot_takeover_s", "pilot_velocity_mps"):
        if getattr(v, key) is not None:
            items.append((key, getattr(v, key)))
    if v.link_down_s is not None:
        items.append(("link_down_s", [t for t in v.link_down_s if t is not None]))
    if v.pilot_takeover_s is not None:
        items.append(("pilot_mode", v.pilot_mode))
    return items


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as TOML that :func:`parse_scenario` reads back to an equal Scenario."""
    tables: list[tuple[str, list[tuple[str, Any]]]] = [
        ("[scenario]", [("name", s.name), ("description", s.description), ("duration_s", s.duration_s),
                        ("start_unix_s", s.start_unix_s)]),
        ("[station]", [("lat_deg", s.station.lat_deg), ("lon_deg", s.station.lon_deg),
                       ("alt_m", s.station.alt_m)]),
    ]
    tables += [("[[vehicle]]", [("sysid", v.sysid), ("mode", v.mode), *_motion_items(v.motion), *_live_items(v)])
               for v in s.vehicles]
    tables += [("[[traffic]]", [("icao", f"{t.icao:06X}"), ("callsign", t.callsign),
                                ("altitude_type", t.altitude_type), ("emitter_type", t.emitter_type),
                                ("squawk", t.squawk), ("tslc_s", t.tslc_s),
                                ("invalid_flags", t.invalid_flags), *_motion_items(t.motion)])
               for t in s.traffic]
    return "\n".join(header + "\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in items)
                     for header, items in tables)
