"""Resolver scenario files: TOML text in, :class:`~gcs.resolver.model.Problem` out (pure; the caller reads the file).

Local metres, ``x`` east, ``y`` north; headings in the seed convention (degrees
counter-clockwise from +x/east)::

    [resolver]              # optional; any ResolverParams key, e.g.
    steps = 20
    speeds_mps = [5.0, 10.0, 15.0]

    [[uav]]                 # one or more
    id = "U1"
    start_m = [0.0, 9000.0]
    goal_m = [18000.0, 9000.0]
    speed_mps = 10.0
    heading_deg = 0.0       # optional, default: towards the goal
    priority = 1.0          # optional, w_i of Section 3.3
    max_speed_mps = 10.0    # optional, the vehicle's speed limit (default: none): it flies only the
                            # speeds_mps at or below it, or the limit alone when none is

    [[intruder]]            # optional, non-cooperative, constant velocity
    id = "X1"
    start_m = [0.0, 3000.0]
    velocity_mps = [12.0, 6.0]
    legs = [{ t_s = 600.0, velocity_mps = [0.0, 13.0] }]
                            # optional: a piecewise-linear path (e.g. another station's published
                            # plan): from t_s (s after t0, > 0, increasing) it flies that velocity

Strict: an unknown key, a missing field, a wrong type, a duplicate id or a goal equal
to its start raise :class:`~gcs.errors.ScenarioError` naming the key (and the id).
Separation already lost at t = 0 is not an error: the resolver returns a flagged
best-effort plan (``feasible`` False).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from gcs.errors import ConfigError, ScenarioError
from gcs.resolver.model import Intruder, Problem, ResolverParams, UavState, Vec2

_UAV_KEYS = {"id": True, "start_m": True, "goal_m": True, "speed_mps": True, "heading_deg": False, "priority": False,
             "max_speed_mps": False}
_INTRUDER_KEYS = {"id": True, "start_m": True, "velocity_mps": True, "legs": False}
_LEG_KEYS = {"t_s": True, "velocity_mps": True}


def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


class _Reader:
    """Typed access to one table, with errors that say where."""

    def __init__(self, source: str, where: str, table: Any, keys: Mapping[str, bool]) -> None:
        self.source, self.where = source, where
        if not isinstance(table, Mapping):
            self.fail("", "expected a table")
        self.table = table
        for key in table:
            if key not in keys:
                self.fail(key, f"unknown key (known: {', '.join(keys)})")
        for key, required in keys.items():
            if required and key not in table:
                self.fail(key, "missing")

    def fail(self, key: str, problem: str) -> None:
        name = f"{self.where}.{key}" if self.where and key else key or self.where
        raise ScenarioError(f"loading scenario {self.source}", f"{name}: {problem}")

    def number(self, key: str, default: float | None = None) -> float:
        value = self.table.get(key, default)
        if not _is_number(value):
            self.fail(key, f"expected a finite number, got {value!r}")
        return float(value)

    def point(self, key: str) -> Vec2:
        value = self.table[key]
        if not isinstance(value, list) or len(value) != 2 or not all(_is_number(v) for v in value):
            self.fail(key, f"expected [x, y], two finite numbers, got {value!r}")
        return float(value[0]), float(value[1])

    def text(self, key: str) -> str:
        value = self.table[key]
        if not isinstance(value, str) or not value:
            self.fail(key, f"expected a non-empty string, got {value!r}")
        return str(value)


def _params(source: str, table: Any) -> ResolverParams:
    kinds = {f.name: type(f.default) for f in fields(ResolverParams)}
    reader = _Reader(source, "resolver", table, dict.fromkeys(kinds, False))
    values: dict[str, Any] = {}
    for key, value in reader.table.items():
        kind = kinds[key]
        if kind is tuple:
            if not isinstance(value, list) or not value or not all(_is_number(v) for v in value):
                reader.fail(key, f"expected a non-empty list of numbers, got {value!r}")
            values[key] = tuple(float(v) for v in value)
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                reader.fail(key, f"expected an integer, got {value!r}")
            values[key] = value
        else:
            values[key] = reader.number(key)
    try:
        return ResolverParams(**values)
    except ConfigError as exc:
        raise ScenarioError(f"loading scenario {source}", f"{exc.key}: {exc.problem.split(': ', 1)[-1]}") from None


def _uav(source: str, index: int, table: Any) -> UavState:
    where = f"uav[{index}]"
    if isinstance(table, Mapping) and isinstance(table.get("id"), str):
        where = f"uav {table['id']!r}"
    r = _Reader(source, where, table, _UAV_KEYS)
    uid, start, goal = r.text("id"), r.point("start_m"), r.point("goal_m")
    if start == goal:
        r.fail("goal_m", "equals start_m (nothing to plan)")
    speed = r.number("speed_mps")
    if speed <= 0:
        r.fail("speed_mps", f"must be > 0, got {speed!r}")
    towards = math.degrees(math.atan2(goal[1] - start[1], goal[0] - start[0]))
    priority = r.number("priority", 1.0)
    if priority <= 0:
        r.fail("priority", f"must be > 0, got {priority!r}")
    limit = r.number("max_speed_mps") if "max_speed_mps" in r.table else None
    if limit is not None and limit <= 0:
        r.fail("max_speed_mps", f"must be > 0, got {limit!r}")
    return UavState(uid, start, goal, math.radians(r.number("heading_deg", towards)), speed, priority, limit)


def _intruder(source: str, index: int, table: Any) -> Intruder:
    where = f"intruder[{index}]"
    if isinstance(table, Mapping) and isinstance(table.get("id"), str):
        where = f"intruder {table['id']!r}"
    r = _Reader(source, where, table, _INTRUDER_KEYS)
    raw = r.table.get("legs", [])
    if not isinstance(raw, list):
        r.fail("legs", f"expected a list of {{t_s, velocity_mps}} tables, got {raw!r}")
    legs: list[tuple[float, Vec2]] = []
    for i, leg in enumerate(raw):
        lr = _Reader(source, f"{where}.legs[{i}]", leg, _LEG_KEYS)
        t = lr.number("t_s")
        if t <= (legs[-1][0] if legs else 0.0):
            lr.fail("t_s", f"must be > 0 and after the previous leg's, got {t!r}")
        legs.append((t, lr.point("velocity_mps")))
    return Intruder(r.text("id"), r.point("start_m"), r.point("velocity_mps"), tuple(legs))


def _array(source: str, doc: Mapping[str, Any], key: str) -> list[Any]:
    value = doc.get(key, [])
    if not isinstance(value, list):
        raise ScenarioError(f"loading scenario {source}", f"{key}: expected an array of tables ([[{key}]])")
    return value


def parse_scenario(text: str, source: str = "scenario") -> Problem:
    """Parse a resolver scenario (TOML text); ``source`` names it in error messages."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"loading scenario {source}", f"not valid TOML: {exc}") from None
    _Reader(source, "", doc, {"resolver": False, "uav": True, "intruder": False})
    params = _params(source, doc.get("resolver", {}))
    uavs = tuple(_uav(source, i, t) for i, t in enumerate(_array(source, doc, "uav")))
    intruders = tuple(_intruder(source, i, t) for i, t in enumerate(_array(source, doc, "intruder")))
    if not uavs:
        raise ScenarioError(f"loading scenario {source}", "uav: at least one [[uav]] is needed")
    seen: set[str] = set()
    for uid in [u.id for u in uavs] + [x.id for x in intruders]:
        if uid in seen:
            raise ScenarioError(f"loading scenario {source}", f"id {uid!r}: used twice")
        seen.add(uid)
    return Problem(uavs, intruders, params)
