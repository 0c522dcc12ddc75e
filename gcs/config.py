"""Typed, validated configuration.

Resolution order: built-in defaults, then the TOML file, then environment variables
(``GCS_<SECTION>_<KEY>``, e.g. ``GCS_DETECTION_LOOKAHEAD_S=30``), then CLI overrides
(``--set detection.lookahead_s=30``).  Every key carries its unit in its name; an
unknown key or a bad value raises :class:`~gcs.errors.ConfigError` naming the key.

This module is pure: the caller reads the file and hands in its text.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from gcs.errors import ConfigError
from gcs.resolver.model import ResolverParams


def _f(default: Any, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
       optional: bool = False, doc: str = "", kind: str | None = None,
       choices: tuple[str, ...] | None = None) -> Any:
    meta: dict[str, Any] = {"lo": lo, "hi": hi, "lo_open": lo_open, "optional": optional, "doc": doc}
    if kind is not None:
        meta["kind"] = kind
    if choices is not None:
        meta["choices"] = choices
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class StationConfig:
    """Where the ground station is: the origin of the local ENU frame.

    ``lat_deg``/``lon_deg`` unset means "auto": once ``auto_origin_reports`` held position
    reports agree (lie within ``input.max_range_m`` of one another), the most central of
    them becomes the origin (logged), which is what a replay of a foreign tlog needs; one
    stray report cannot move it.
    The keys ``lat`` and ``lon`` are accepted as aliases.
    """

    lat_deg: float | None = _f(None, lo=-90.0, hi=90.0, optional=True, doc="station latitude, WGS84")
    lon_deg: float | None = _f(None, lo=-180.0, hi=180.0, optional=True, doc="station longitude, WGS84")
    alt_m: float = _f(0.0, lo=-500.0, hi=10000.0, doc="station altitude above MSL")
    auto_origin_reports: int = _f(5, lo=1, hi=1000, doc="auto origin: position reports that must agree "
                                  "(within input.max_range_m of one another) before one sets it; till then held")


@dataclass(frozen=True)
class DetectionConfig:
    """Protection zone, look-ahead and scheduling (Section 1 of the seed)."""

    horizontal_separation_m: float = _f(100.0, lo=0.0, lo_open=True, doc="D_hor of the protection zone")
    vertical_separation_m: float = _f(30.0, lo=0.0, lo_open=True, doc="D_ver of the protection zone")
    lookahead_s: float = _f(60.0, lo=0.0, lo_open=True, hi=3600.0, doc="T_A, the warning time")
    max_horizontal_speed_mps: float = _f(30.0, lo=0.0, lo_open=True, doc="v_mh of Eq. 1")
    max_vertical_speed_mps: float = _f(10.0, lo=0.0, lo_open=True, doc="vertical speed bound of the altitude layering")
    cycle_s: float = _f(1.0, lo=0.0, lo_open=True, hi=60.0, doc="detection period")
    confirm_cycles: int = _f(3, lo=1, hi=1000, doc="consecutive cycles before a conflict is confirmed")
    track_timeout_s: float = _f(10.0, lo=0.0, lo_open=True, doc="drop a track not updated for this long")
    update_time_change_s: float = _f(2.0, lo=0.0, doc="re-report a conflict when t_in moves this much")
    update_distance_change_m: float = _f(10.0, lo=0.0, doc="re-report a conflict when d_cpa moves this much")


@dataclass(frozen=True)
class InputConfig:
    """Plausibility limits on incoming reports; beyond them a report is bad input."""

    max_speed_mps: float = _f(600.0, lo=0.0, lo_open=True, doc="horizontal speed beyond which a report is absurd")
    max_vertical_speed_mps: float = _f(200.0, lo=0.0, lo_open=True, doc="vertical speed beyond which a report is absurd")
    min_alt_m: float = _f(-1000.0, doc="altitude below which a report is absurd")
    max_alt_m: float = _f(30000.0, doc="altitude above which a report is absurd")
    max_range_m: float = _f(300_000.0, lo=0.0, lo_open=True, hi=2_000_000.0,
                            doc="a report farther than this from the station is bad input")
    max_tracks: int = _f(10_000, lo=1, hi=1_000_000, doc="tracks held at most (MAVLink vehicles besides): "
                         "a report that would start one more is refused, counted as track_limit")


@dataclass(frozen=True)
class LinksConfig:
    """What a live link will do for the peers it hears (bounded against a hostile peer)."""

    peer_timeout_s: float = _f(30.0, lo=0.0, lo_open=True, doc="a udpin peer silent this long is forgotten")
    max_peers: int = _f(16, lo=1, hi=4096, doc="udpin peers a link sends to at most")
    max_vehicles: int = _f(64, lo=1, hi=255, doc="autopilots per link gcs asks for their streams at most")
    stream_requests_max: int = _f(5, lo=1, hi=100, doc="stream requests per vehicle before gcs gives up on it")
    max_requests_per_s: float = _f(20.0, lo=0.0, lo_open=True, doc="stream and parameter requests per link "
                                   "per second at most, all vehicles together")


@dataclass(frozen=True)
class FleetConfig:
    """The vehicles gcs controls.

    gcs plans manoeuvres for these (and, from the guided-command issue, commands them);
    it never commands any other system.  Every other track — ADS-B traffic and vehicles
    not listed — is non-cooperative: predicted at constant velocity and kept clear of.
    """

    sysids: tuple[int, ...] = _f((), lo=1, hi=255, kind="ints", doc="MAVLink system ids of our vehicles")
    takeover_modes_ardupilot: tuple[str, ...] = _f(("AUTO", "GUIDED", "LOITER"), kind="strs",
                                                   doc="ArduPilot modes gcs may take a vehicle over from")
    takeover_modes_px4: tuple[str, ...] = _f(("MISSION", "HOLD", "OFFBOARD"), kind="strs",
                                             doc="PX4 modes gcs may take a vehicle over from")
    command_rate_hz: float = _f(4.0, lo=0.5, hi=50.0, doc="setpoint stream rate per vehicle under command")
    px4_connections: tuple[str, ...] = _f((), kind="strs",
                                          doc="MAVSDK connection URLs for PX4 fleet vehicles (e.g. udpin://0.0.0.0:14540)")
    signing_key_file: str = _f("", doc="MAVLink 2 signing key file (32 bytes, or 64 hex); empty: unsigned")


@dataclass(frozen=True)
class ResolutionConfig:
    """What the daemon does with a confirmed conflict among fleet vehicles.

    The algorithm's own knobs are the ``[resolver]`` section, with the same keys as
    ``[resolver]`` in a ``gcs resolve`` scenario file (defaults here sized for small UAVs:
    20 steps of 6 s, 120 m separation; the seed's Table 1 uses 90 s and 1000 m).
    """

    enabled: bool = _f(True, doc="plan when a conflict among fleet vehicles is confirmed")
    algorithm: str = _f("improved+", choices=("basic", "improved", "improved+"), doc="ant colony variant")
    seed: int = _f(0, lo=0, doc="base seed; each plan's seed also depends on its cluster and time")
    deadline_s: float = _f(1.0, lo=0.0, lo_open=True, doc="live time budget per solve (replay: replay_solve_evals, counted, so it is exact)")
    command: bool = _f(True, doc="fly the plans: command fleet vehicles (live only; replay sends nothing)")
    lead_s: float = _f(2.0, lo=0.0, hi=60.0, doc="a plan starts this long (clock time) after the cycle that asks for "
                       "it; keep it above deadline_s x the time scale")
    conformance_m: float = _f(15.0, lo=0.0, lo_open=True, doc="replan when a vehicle is this far off its plan ...")
    conformance_speed_mps: float = _f(2.0, lo=0.0, lo_open=True,
                                      doc="... or flies this far from its setpoint's velocity once it has settled ...")
    conformance_settle_s: float = _f(2.0, lo=0.0, doc="time a setpoint gets to take effect, beyond what the "
                                     "vehicle's acceleration limit needs")
    conformance_cycles: int = _f(3, lo=1, hi=1000, doc="... for this many consecutive cycles")
    fallback_separation_m: float = _f(0.0, lo=0.0, doc="no plan keeps resolver.separation_m: solve again for this "
                                      "(0: a third of the way from the alert zone to resolver.separation_m)")
    on_infeasible: str = _f("best_effort", choices=("best_effort", "hold"),
                            doc="no conflict-free plan: fly the best-effort plan, or hold position")
    takeover_timeout_s: float = _f(5.0, lo=0.0, lo_open=True, doc="a takeover not confirmed by then is refused")
    release_timeout_s: float = _f(5.0, lo=0.0, lo_open=True, doc="alarm when a hand-back is not confirmed by then")
    link_timeout_s: float = _f(3.0, lo=0.0, lo_open=True, doc="a commanded vehicle not heard for this long is lost")
    # Replay has no deadline (so that it is exact); its cost is bounded by work instead, counted in separation
    # evaluations (one pair's closest approach over one step: gcs.resolver.work), the same on every run.
    replay_solve_evals: int = _f(20_000_000, lo=1, doc="replay: work budget per solve, in separation evaluations "
                                 "(counted, not timed: reproducible)")
    replay_cycle_evals: int = _f(40_000_000, lo=1, doc="replay: work budget per cycle, all solves together "
                                 "(the rest waits for the next cycle, first, as live)")
    replay_cycle_plans: int = _f(32, lo=1, hi=10_000, doc="replay: plans per cycle at most (the rest waits, as above)")


@dataclass(frozen=True)
class ZenohConfig:
    """Publishing the station's state over Zenoh for other operators (``docs/zenoh.md``).

    Every key expression starts ``gcs/<station>/``.  Endpoints are Zenoh locators such as
    ``tcp/127.0.0.1:7447``; multicast scouting is always off unless ``config_file`` turns it
    on.  ``config_file`` is Zenoh's own JSON5 for anything else (TLS, mutual TLS, ACL).
    """

    enabled: bool = _f(False, doc="publish over Zenoh")
    station: str = _f("gcs", doc="this station's name: part of every key expression")
    mode: str = _f("client", choices=("client", "peer"), doc="Zenoh session mode")
    connect: tuple[str, ...] = _f((), kind="strs", doc="Zenoh endpoints to connect to, e.g. [\"tcp/127.0.0.1:7447\"]")
    listen: tuple[str, ...] = _f((), kind="strs", doc="Zenoh endpoints to listen on")
    config_file: str = _f("", doc="Zenoh JSON5 configuration applied first (TLS, ACL, ...); empty: none")
    state_queue: int = _f(1000, lo=1, hi=1_000_000, doc="state samples waiting to be published at most "
                          "(the oldest is dropped, counted; alerts are never dropped)")
    share_tracks: bool = _f(False, doc="publish this station's tracks and take the other stations' tracks "
                            "(and their plans, as intent) as traffic")
    sector_deg: tuple[float, ...] = _f((), kind="floats", doc="this daemon's sector: [lat_min, lon_min, lat_max, "
                                       "lon_max] (a box) or [lat1, lon1, lat2, lon2, lat3, lon3, ...] (a polygon); "
                                       "empty: the whole airspace")
    sector_margin_m: float | None = _f(None, lo=0.0, optional=True, doc="tracks taken beyond the sector border; "
                                       "auto: R_TA of Eq. 1 (more for tracks faster than v_mh)")


@dataclass(frozen=True)
class ViewConfig:
    """The live view in a browser (``docs/view.md``): read-only, on loopback unless a token is set."""

    http: str = _f("", doc="serve the view on HOST:PORT, e.g. 127.0.0.1:8080 (what --http sets); empty: no view")
    token: str = _f("", doc="access token (16+ characters), required on a non-loopback bind; the page URL "
                    "carries it as ?token=")
    tile_url: str = _f("", doc="the site's own map tile server, e.g. https://tiles.example/{z}/{x}/{y}.png; "
                       "empty: a plain grid, and the page needs no network at all")
    range_rings_m: tuple[float, ...] = _f((), kind="floats", lo=0.0, lo_open=True,
                                          doc="range rings around the station; empty: five, out to the farthest track")
    trail_s: float = _f(60.0, lo=0.0, hi=3600.0, doc="how much of each track's past its trail shows")
    history_mb: float = _f(200.0, lo=0.0, lo_open=True, doc="frames kept for the time slider, in MB "
                           "(the oldest are dropped)")


def http_bind(text: str, key: str = "view.http", source: str = "config") -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) as host and port; ConfigError names what is wrong."""
    host, sep, port = text.strip().rpartition(":")
    if not sep or not host:
        raise ConfigError(key, f"expected HOST:PORT such as 127.0.0.1:8080, got {text!r}", source)
    host = host.removeprefix("[").removesuffix("]")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(key, f"the port must be a number, got {port!r}", source) from None
    if not 0 <= p <= 65535:
        raise ConfigError(key, f"the port must be 0..65535, got {p}", source)
    return host, p


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine's loopback."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_view(v: ViewConfig, source: str) -> None:
    if v.http:
        host, _ = http_bind(v.http, source=source)
        if not is_loopback(host) and len(v.token) < 16:
            raise ConfigError("view.token", f"serving the view on {v.http} (not loopback) needs a token of at least "
                              "16 characters (e.g. GCS_VIEW_TOKEN=$(openssl rand -hex 16)); or bind 127.0.0.1",
                              source)
    if v.token and (len(v.token) < 16 or not all(c.isalnum() or c in "-_.~" for c in v.token)):
        raise ConfigError("view.token", "must be at least 16 characters of letters, digits and -_.~ "
                          "(it goes in a URL)", source)
    if v.tile_url and (not v.tile_url.startswith(("http://", "https://"))
                       or not all(k in v.tile_url for k in ("{z}", "{x}", "{y}"))):
        raise ConfigError("view.tile_url", "expected an http(s) URL with {z}, {x} and {y}, e.g. "
                          f"https://tiles.example/{{z}}/{{x}}/{{y}}.png, got {v.tile_url!r}", source)


def _daemon_resolver() -> ResolverParams:
    # one search thread live: the links, the simulator and the cycle share the machine's cores with the solve
    return ResolverParams(step_s=6.0, separation_m=120.0, search_threads=1)


@dataclass(frozen=True)
class Config:
    station: StationConfig = field(default_factory=StationConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    input: InputConfig = field(default_factory=InputConfig)
    fleet: FleetConfig = field(default_factory=FleetConfig)
    resolution: ResolutionConfig = field(default_factory=ResolutionConfig)
    links: LinksConfig = field(default_factory=LinksConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    view: ViewConfig = field(default_factory=ViewConfig)
    resolver: ResolverParams = field(default_factory=_daemon_resolver)


NOT_CONFIG_ENV = frozenset({"GCS_LOG_LEVEL"})  # read by the command line itself, not configuration keys

_ALIASES: dict[str, dict[str, str]] = {"station": {"lat": "lat_deg", "lon": "lon_deg"}}

def _kind(fld: dataclasses.Field[Any]) -> str:
    """What a key holds, from its metadata or its default: bool, int, float, str, ints, floats."""
    if "kind" in fld.metadata:
        return str(fld.metadata["kind"])
    d = fld.default
    if isinstance(d, tuple):
        return "ints" if d and all(type(x) is int for x in d) else "floats"
    return {bool: "bool", int: "int", str: "str"}.get(type(d), "float")


_WANT = {"bool": "true or false", "int": "an integer", "float": "a number", "str": "a string",
         "ints": "a list of integers", "floats": "a list of numbers", "strs": "a list of strings"}


def _scalar(key: str, kind: str, value: Any, meta: Mapping[str, Any], source: str) -> Any:
    want = _WANT[kind]
    if isinstance(value, str) and kind != "str":  # from the environment or --set
        text = value.strip().lower()
        try:
            value = {"true": True, "false": False}[text] if kind == "bool" else (
                int(text) if kind == "int" else float(text))
        except (KeyError, ValueError):
            raise ConfigError(key, f"expected {want}, got {value!r}", source) from None
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected {want}, got {value!r}", source)
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(key, f"expected {want}, got {value!r}", source)
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(key, f"expected one of {', '.join(choices)}, got {value!r}", source)
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(key, f"expected {want}, got {value!r}", source)
    if kind == "int":
        if isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(key, f"expected an integer, got {value!r}", source)
            value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {value!r}", source)
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        raise ConfigError(key, f"must be {'>' if meta.get('lo_open') else '>='} {lo}, got {value!r}", source)
    if hi is not None and value > hi:
        raise ConfigError(key, f"must be <= {hi}, got {value!r}", source)
    return value


def _coerce(key: str, fld: dataclasses.Field[Any], value: Any, source: str) -> Any:
    meta = fld.metadata
    if value is None or (meta.get("optional") and isinstance(value, str)
                         and value.strip().lower() in ("", "auto", "none")):
        if meta.get("optional"):
            return None
        raise ConfigError(key, "must be set", source)
    kind = _kind(fld)
    if kind not in ("ints", "floats", "strs"):
        return _scalar(key, kind, value, meta, source)
    if isinstance(value, str):  # "5,10,15" or "[5, 10, 15]" from the environment or --set
        text = value.strip().removeprefix("[").removesuffix("]")
        value = [part.strip('"\'') for part in (p.strip() for p in text.split(",")) if part]
    if not isinstance(value, list | tuple):
        raise ConfigError(key, f"expected {_WANT[kind]}, got {value!r}", source)
    item = kind[:-1]
    return tuple(_scalar(f"{key}[{n}]", item, v, meta, source) for n, v in enumerate(value))


def _apply(cfg: Config, section: str, key: str, value: Any, source: str) -> Config:
    sections = {f.name: f for f in dataclasses.fields(Config)}
    if section not in sections:
        raise ConfigError(f"{section}", f"unknown section (known: {', '.join(sections)})", source)
    sec_obj = getattr(cfg, section)
    key = _ALIASES.get(section, {}).get(key, key)
    fields = {f.name: f for f in dataclasses.fields(sec_obj)}
    if key not in fields:
        raise ConfigError(f"{section}.{key}", f"unknown key (known: {', '.join(fields)})", source)
    new_val = _coerce(f"{section}.{key}", fields[key], value, source)
    return dataclasses.replace(cfg, **{section: dataclasses.replace(sec_obj, **{key: new_val})})


def _check(cfg: Config, source: str) -> Config:
    st = cfg.station
    if (st.lat_deg is None) != (st.lon_deg is None):
        raise ConfigError("station.lat_deg" if st.lat_deg is None else "station.lon_deg",
                          "set both station.lat_deg and station.lon_deg, or neither (auto)", source)
    planning = cfg.resolution.enabled and cfg.fleet.sysids
    if planning and cfg.resolver.separation_m < cfg.detection.horizontal_separation_m:
        raise ConfigError("resolver.separation_m", f"must be >= detection.horizontal_separation_m "
                          f"({cfg.detection.horizontal_separation_m}), got {cfg.resolver.separation_m}: a plan "
                          "that keeps less than the alert zone would alert again (set resolver.separation_m)", source)
    station = cfg.zenoh.station
    if not station or any(ch in station for ch in "/*$#?~ \t\n"):
        raise ConfigError("zenoh.station", f"must be one key-expression chunk (no '/', '*', '$', '#', '?', "
                          f"'~' or spaces), got {station!r}", source)
    _check_sector(cfg.zenoh.sector_deg, source)
    _check_view(cfg.view, source)
    reserved = sorted(set(cfg.fleet.sysids) & {245, 255})
    if reserved:
        raise ConfigError("fleet.sysids", f"system {reserved[0]} is a ground station's id (gcs is 255, its MAVSDK "
                          "instance 245): never a vehicle gcs may command", source)
    if len(set(cfg.fleet.sysids)) != len(cfg.fleet.sysids):
        raise ConfigError("fleet.sysids", f"lists a system twice: {list(cfg.fleet.sysids)}", source)
    return cfg


def _check_sector(v: tuple[float, ...], source: str) -> None:
    """A sector is empty, a lat/lon box (4 numbers) or a polygon (3 or more lat/lon vertices)."""
    key = "zenoh.sector_deg"
    if not v:
        return
    if len(v) != 4 and (len(v) < 6 or len(v) % 2):
        raise ConfigError(key, f"expected [lat_min, lon_min, lat_max, lon_max] or 3 or more lat, lon pairs, "
                          f"got {len(v)} numbers", source)
    for k in range(0, len(v), 2):
        if not (-90.0 <= v[k] <= 90.0 and -180.0 <= v[k + 1] <= 180.0):
            raise ConfigError(key, f"vertex {k // 2} ({v[k]}, {v[k + 1]}) is not a latitude, longitude", source)
    if len(v) == 4 and not (v[0] < v[2] and v[1] < v[3]):
        raise ConfigError(key, f"a box needs lat_min < lat_max and lon_min < lon_max, got {list(v)}", source)


def config_from_mapping(data: Mapping[str, Any], base: Config | None = None, source: str = "config") -> Config:
    """Apply a parsed TOML document (``{section: {key: value}}``) over ``base``."""
    cfg = base or Config()
    for section, table in data.items():
        if not isinstance(table, Mapping):
            raise ConfigError(section, "expected a table of keys", source)
        for key, value in table.items():
            cfg = _apply(cfg, section, key, value, source)
    return _check(cfg, source)


def parse_toml(text: str, source: str = "config file") -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("(file)", f"not valid TOML: {exc}", source) from None


def load_config(
    toml_text: str | None = None,
    env: Mapping[str, str] | None = None,
    overrides: Sequence[str] = (),
    source: str = "config file",
    base: Config | None = None,
) -> Config:
    """Resolve defaults (or ``base``) < file text < environment < ``section.key=value`` overrides."""
    cfg = base or Config()
    if toml_text is not None:
        cfg = config_from_mapping(parse_toml(toml_text, source), cfg, source)
    sections = [f.name for f in dataclasses.fields(Config)]
    for name, value in sorted((env or {}).items()):
        if not name.startswith("GCS_") or name in NOT_CONFIG_ENV:
            continue
        rest = name[4:].lower()
        for section in sections:
            if rest.startswith(section + "_"):
                cfg = _apply(cfg, section, rest[len(section) + 1:], value, f"environment variable {name}")
                break
        else:
            raise ConfigError(name, f"unknown environment variable (sections: {', '.join(sections)})", "environment")
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(item, "expected --set section.key=value", "command line")
        dotted, value = item.split("=", 1)
        section, key = dotted.strip().split(".", 1)
        cfg = _apply(cfg, section, key, value, "command line")
    return _check(cfg, "configuration")


def describe(cfg: Config) -> str:
    """The resolved configuration as TOML text (for ``--print-config``)."""
    lines: list[str] = []
    for sec in dataclasses.fields(cfg):
        obj = getattr(cfg, sec.name)
        lines.append(f"[{sec.name}]")
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            shown = '"auto"' if v is None else (
                "[" + ", ".join(repr(x) for x in v) + "]" if isinstance(v, tuple) else
                ("true" if v else "false") if isinstance(v, bool) else
                f'"{v}"' if isinstance(v, str) else repr(v))
            doc = f.metadata.get("doc", "")
            lines.append(f"{f.name} = {shown}" + (f"  # {doc}" if doc else ""))
        lines.append("")
    return "\n".join(lines)
