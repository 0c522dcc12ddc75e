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
    mode = "GUIDED"                 # or "AUTO"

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
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.errors import ScenarioError
from gcs.model import adsb_track_id, vehicle_track_id
from sitl_fixtures.motion import Leg, constant_velocity, fly_to_goal

MODES = {"GUIDED": 4, "AUTO": 3}  # ArduCopter custom_mode numbers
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

    def legs(self) -> tuple[Leg, ...]:
        if self.goal_m is not None and self.speed_mps is not None:
            return fly_to_goal(self.start_m, self.alt_m, self.goal_m, self.speed_mps, self.climb_mps)
        assert self.velocity_mps is not None
        return constant_velocity(self.start_m, self.alt_m, self.velocity_mps, self.climb_mps)


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    motion: MotionSpec
    mode: str = "GUIDED"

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
_KEYS = {
    "(file)": ("scenario", "station", "vehicle", "traffic"),
    "scenario": ("name", "description", "duration_s", "start_unix_s"),
    "station": ("lat_deg", "lon_deg", "alt_m"),
    "vehicle": ("sysid", "mode", *_MOTION_KEYS),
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
    if goal == start:
        t.fail("goal_m", "equals start_m")
    if heading is not None:
        implied = math.degrees(math.atan2(goal[1] - start[1], goal[0] - start[0]))
        off = (heading - implied + 180.0) % 360.0 - 180.0
        if abs(off) > _HEADING_TOLERANCE_DEG:
            t.fail("heading_seed_deg", f"{heading} disagrees with start_m -> goal_m ({implied:.3f}, "
                                       "counter-clockwise from east)")
    return MotionSpec(start, alt, climb, goal_m=goal, speed_mps=speed)


def _vehicle(t: _Table) -> VehicleSpec:
    sysid = t.integer("sysid", lo=1, hi=255)
    mode = t.text("mode", "GUIDED", choices=tuple(MODES))
    return VehicleSpec(sysid, _motion(t), mode)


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
    else:
        items += [("goal_m", m.goal_m), ("speed_mps", m.speed_mps)]
    return [*items, ("alt_m", m.alt_m), ("climb_mps", m.climb_mps)]


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as TOML that :func:`parse_scenario` reads back to an equal Scenario."""
    tables: list[tuple[str, list[tuple[str, Any]]]] = [
        ("[scenario]", [("name", s.name), ("description", s.description), ("duration_s", s.duration_s),
                        ("start_unix_s", s.start_unix_s)]),
        ("[station]", [("lat_deg", s.station.lat_deg), ("lon_deg", s.station.lon_deg),
                       ("alt_m", s.station.alt_m)]),
    ]
    tables += [("[[vehicle]]", [("sysid", v.sysid), ("mode", v.mode), *_motion_items(v.motion)])
               for v in s.vehicles]
    tables += [("[[traffic]]", [("icao", f"{t.icao:06X}"), ("callsign", t.callsign),
                                ("altitude_type", t.altitude_type), ("emitter_type", t.emitter_type),
                                ("squawk", t.squawk), ("tslc_s", t.tslc_s),
                                ("invalid_flags", t.invalid_flags), *_motion_items(t.motion)])
               for t in s.traffic]
    return "\n".join(header + "\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in items)
                     for header, items in tables)
