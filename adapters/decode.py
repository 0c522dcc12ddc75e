"""MAVLink messages → typed reports, translated at the edge (as MAVSDK's ``translate_from_rpc``).

Everything downstream of :class:`Translator` sees SI units and the types of
:mod:`gcs.model` only.  Conventions of the wire, converted here:

- GLOBAL_POSITION_INT: lat/lon in degE7, ``alt`` in mm above MSL, ``vx``/``vy``/``vz`` in
  cm/s in the NED frame (north, east, **down**: ``vz`` is positive descending, so
  ``vel_up_mps = -vz / 100``).  ``hdg`` (cdeg, clockwise from north, UINT16_MAX = unknown)
  is not needed: the velocity vector carries the kinematics.
- ADSB_VEHICLE: lat/lon degE7, ``altitude`` mm (against ``altitude_type``), ``heading`` =
  course over ground in cdeg **clockwise from north**, ``hor_velocity`` cm/s,
  ``ver_velocity`` cm/s positive **up**.  A field is used only when its ``ADSB_FLAGS`` bit
  says it is valid.  The report time is the receipt time (``tslc``, whole seconds since the
  receiver last heard the aircraft, is not subtracted).
- POSITION_TARGET_GLOBAL_INT: a vehicle's guided position target (its goal), lat/lon
  ``lat_int``/``lon_int`` degE7, ``alt`` in metres (a float) against ``coordinate_frame``:
  MAV_FRAME_GLOBAL (0, sent by recent ArduPilot) and GLOBAL_INT (5, older) are above MSL;
  GLOBAL_RELATIVE_ALT(_INT) (3, 6) is above home and GLOBAL_TERRAIN_ALT(_INT) (10, 11)
  above terrain, neither known here, so their altitude is ``None``; any other frame is bad
  input.  ``type_mask`` bits say which fields the vehicle ignores: X_IGNORE or Y_IGNORE set
  means no position target (velocity-only guided control): no report, counted silently
  as ``target_not_position``; Z_IGNORE makes the altitude ``None``.  Bits beyond those
  (ArduPilot sets 0xF000) are not looked at.  The report time is the receipt time.
- HEARTBEAT: identity of vehicles; other ground stations (MAV_TYPE_GCS) and components
  without an autopilot (MAV_AUTOPILOT_INVALID) are not vehicles.

Bad input is never raised: it goes to :meth:`Counters.problem` with a message naming
the problem and its source, and :meth:`Translator.translate` returns ``None``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from adapters.framing import format_items
from adapters.mav import mavlink
from adapters.modes import mode_name
from gcs.config import InputConfig
from gcs.counters import Counters
from gcs.errors import InputError
from gcs.model import (
    AckReport,
    AltitudeKind,
    HeartbeatReport,
    LandedReport,
    MissionCurrentReport,
    ParamReport,
    PositionBatch,
    PositionReport,
    Report,
    Source,
    TargetReport,
    adsb_track_id,
    vehicle_track_id,
)
from gcs.vehicles import autopilot_family, is_vehicle_heartbeat

if TYPE_CHECKING:
    from adapters.tlog import RecordBlock

_INT32_MAX = 2**31 - 1
_DEG_E7 = 1e-7
_CM = 0.01
_MM = 0.001

_F_COORDS = mavlink.ADSB_FLAGS_VALID_COORDS
_F_ALT = mavlink.ADSB_FLAGS_VALID_ALTITUDE
_F_HEADING = mavlink.ADSB_FLAGS_VALID_HEADING
_F_VELOCITY = mavlink.ADSB_FLAGS_VALID_VELOCITY
_F_CALLSIGN = mavlink.ADSB_FLAGS_VALID_CALLSIGN
_F_VERT = mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
_ALT_KINDS = {
    mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH: AltitudeKind.PRESSURE,
    mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC: AltitudeKind.MSL,
}
_TARGET_NO_POSITION = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
_TARGET_NO_ALT = mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
_MSL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
_UNKNOWN_ALT_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})


_GPI = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_ADSB = mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE
_MAX_CACHED = 100_000  # entries of each array-decode cache (ids, callsign texts) before it starts again
_STRUCT_CODES = {"b": "i1", "B": "u1", "h": "i2", "H": "u2", "i": "i4", "I": "u4", "q": "i8", "Q": "u8", "f": "f4",
                 "d": "f8", "c": "S1", "s": "S"}


@functools.cache
def wire_dtype(msgid: int) -> np.dtype:
    """The numpy structured dtype of a message's full wire payload (little-endian, wire order), from
    pymavlink's own unpacker format and field names."""
    mtype = mavlink.mavlink_map[msgid]
    items = format_items(mtype)
    fields: list[Any] = []
    for name, (count, code) in zip(mtype.ordered_fieldnames, items, strict=True):
        n = int(count or 1)
        if code == "s":
            fields.append((name, f"S{n}"))
        else:
            fields.append((name, "<" + _STRUCT_CODES[code], (n,)) if n > 1 else (name, "<" + _STRUCT_CODES[code]))
    dt = np.dtype(fields)
    if dt.itemsize != mtype.unpacker.size:
        raise RuntimeError(f"message id {msgid}: structured dtype of {dt.itemsize} bytes, the wire has "
                           f"{mtype.unpacker.size}")
    return dt


@functools.cache
def _course_table() -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of every course ADSB_VEHICLE can carry (heading in cdeg, 0..35999), by ``math``
    exactly as the per-message path computes them."""
    rad = [math.radians(h * 0.01) for h in range(36000)]
    return np.array([math.cos(r) for r in rad]), np.array([math.sin(r) for r in rad])


_SOURCES = np.array([Source.GLOBAL_POSITION, Source.ADSB], dtype=object)  # by "is ADSB_VEHICLE"
_KINDS = np.array([AltitudeKind.MSL, AltitudeKind.PRESSURE], dtype=object)  # by "is a pressure altitude"


def _mapped(values: np.ndarray, cache: dict[Any, Any], fn: Callable[[Any], Any]) -> tuple[np.ndarray, np.ndarray]:
    """``fn`` of each distinct value of ``values`` (through ``cache``), and where each value's is."""
    distinct, where = np.unique(values, return_inverse=True)
    out = np.empty(len(distinct), dtype=object)
    for u, value in enumerate(distinct.tolist()):
        got = cache.get(value)
        if got is None:
            if len(cache) > _MAX_CACHED:  # a log of endless distinct garbage must not grow it for ever
                cache.clear()
            got = cache[value] = fn(value)
        out[u] = got
    return out, where


def _names(codes: np.ndarray, cache: dict[Any, Any], name: Callable[[int], str]) -> np.ndarray:
    """The track ids of ``codes`` (system ids or ICAO addresses), each distinct one named once."""
    names, where = _mapped(codes, cache, name)
    return names[where]


def _callsign_text(raw: bytes) -> str:
    """ADSB_VEHICLE's callsign field as :meth:`Translator._adsb` reads it (pymavlink cuts it at a NUL)."""
    return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace").strip("\x00 ")


def _unknown_msgid(msg: Any) -> tuple[int, int]:
    """(msgid, sysid) of a MAVLink_unknown, read from its raw packet (v1 or v2)."""
    buf = msg.get_msgbuf()
    if len(buf) >= 10 and buf[0] == mavlink.PROTOCOL_MARKER_V2:
        return buf[7] | buf[8] << 8 | buf[9] << 16, buf[5]
    if len(buf) >= 6 and buf[0] == mavlink.PROTOCOL_MARKER_V1:
        return buf[5], buf[3]
    return -1, -1


class Translator:
    """Translates pymavlink messages into :class:`PositionReport` / :class:`HeartbeatReport` /
    :class:`TargetReport`."""

    WANTED_IDS: frozenset[int] = frozenset({
        mavlink.MAVLINK_MSG_ID_HEARTBEAT,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE,
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
        mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
    })

    def __init__(self, input_cfg: InputConfig, counters: Counters,
                 own_ids: frozenset[tuple[int, int]] = frozenset({(255, 190), (245, 190)})) -> None:
        # (system, component) ids whose ACKs are gcs's: its links (255/190) and its MAVSDK instance (245/190)
        self._own_ids = own_ids
        self._link: str | None = None
        self._cfg = input_cfg
        self._max_speed2 = input_cfg.max_speed_mps ** 2
        self._counters = counters
        # the array decode's caches: track ids by system and ICAO address, callsign texts by raw bytes
        self._vehicle_ids: dict[int, str] = {}
        self._adsb_ids: dict[int, str] = {}
        self._callsign_texts: dict[bytes, str] = {}
        self._handlers: dict[int, Callable[[Any, float], Report | None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE: self._adsb,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: self._position_target,
            mavlink.MAVLINK_MSG_ID_PARAM_VALUE: self._param_value,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_COMMAND_ACK: self._command_ack,
        }

    def translate(self, msg: Any, time_s: float, link: str | None = None) -> Report | None:
        """The report carried by ``msg``, received at ``time_s`` (UNIX s), or ``None``.

        ``None`` for a message type that is not translated (counted silently as
        ``ignored:<TYPE>``), for a POSITION_TARGET_GLOBAL_INT without a position (counted
        silently as ``target_not_position``) and for bad input (counted and logged).
        """
        handler = self._handlers.get(msg.get_msgId())  # not msg.id: 0 on UNKNOWN/BAD_DATA
        self._link = link
        if handler is not None:
            try:
                return handler(msg, time_s)
            except InputError as bad:
                self._counters.problem(bad.kind, bad.problem)
                return None
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._counters.problem("bad_data", f"undecodable MAVLink data ({getattr(msg, 'reason', '?')}); ignored")
        elif mtype.startswith("UNKNOWN_"):
            msgid, sysid = _unknown_msgid(msg)
            self._counters.problem("unknown_message",
                                   f"message id {msgid} from sys {sysid}: not in the MAVLink dialect; ignored")
        else:
            self._counters.count("ignored:" + mtype)
        return None

    # -- a block of hot records at once (replay's array decode) ----------------------------

    HOT_IDS: frozenset[int] = frozenset({_GPI, _ADSB})

    def translate_block(self, block: RecordBlock) -> tuple[PositionBatch, np.ndarray]:
        """The position reports of a block's GLOBAL_POSITION_INT / ADSB_VEHICLE records, as columns.

        Returns the batch of the rows that translate cleanly (the same values :meth:`translate`
        gives, and the same silent ``adsb_field_not_valid`` counts) and, ascending, the block rows
        that do not: other messages, and bad input.  Each of those must go through
        :meth:`translate` itself, in its place (which counts and names a problem).  The batch's
        rows are the block's other rows, in order.
        """
        n = len(block)
        t_s = block.time_us / 1e6
        lat_e7 = np.zeros(n, dtype=np.int64)
        lon_e7 = np.zeros(n, dtype=np.int64)
        alt = np.full(n, np.nan)
        vn, ve, vu = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        bad = np.zeros(n, dtype=bool)
        not_valid = np.zeros(n, dtype=np.int64)  # fields with a value not flagged valid (ADS-B; silent)
        ids = np.empty(n, dtype=object)
        is_adsb = block.msgid == _ADSB
        is_gpi = block.msgid == _GPI
        bad |= ~(is_adsb | is_gpi)  # another message: translate takes it
        pressure = np.zeros(n, dtype=bool)
        callsigns = np.full(n, None, dtype=object)
        gpi = np.flatnonzero(is_gpi)
        if len(gpi):
            m = block.payload[gpi, :wire_dtype(_GPI).itemsize].copy().view(wire_dtype(_GPI))[:, 0]
            lat_e7[gpi], lon_e7[gpi] = m["lat"], m["lon"]
            alt[gpi] = m["alt"] * _MM
            vn[gpi], ve[gpi] = m["vx"] * _CM, m["vy"] * _CM
            vu[gpi] = -(m["vz"].astype(np.float64)) * _CM  # NED: vz is positive down
            ids[gpi] = _names(block.sysid[gpi], self._vehicle_ids, vehicle_track_id)
        adsb = np.flatnonzero(is_adsb)
        if len(adsb):
            self._adsb_block(block, adsb, lat_e7, lon_e7, alt, vn, ve, vu, bad, ids, pressure, callsigns, not_valid)
        lat, lon = lat_e7 * _DEG_E7, lon_e7 * _DEG_E7
        cfg = self._cfg
        with np.errstate(invalid="ignore"):
            ok = ((lat >= -90.0) & (lat <= 90.0) & (lon >= -180.0) & (lon <= 180.0) & ((lat_e7 != 0) | (lon_e7 != 0))
                  & (np.isnan(alt) | ((alt >= cfg.min_alt_m) & (alt <= cfg.max_alt_m)))
                  & (np.isnan(vn) | (vn * vn + ve * ve <= self._max_speed2))
                  & (np.isnan(vu) | ((vu >= -cfg.max_vertical_speed_mps) & (vu <= cfg.max_vertical_speed_mps))))
        bad |= ~ok
        keep = np.flatnonzero(~bad)
        nv = int(not_valid[keep].sum())
        if nv:  # as translate counts them, for the rows it takes (a rejected report counts none)
            self._counters.count("adsb_field_not_valid", nv)
        batch = PositionBatch(ids[keep].tolist(), t_s[keep], lat[keep], lon[keep], alt[keep], vn[keep], ve[keep],
                              vu[keep], _SOURCES[is_adsb[keep].view(np.int8)].tolist(),
                              _KINDS[pressure[keep].view(np.int8)].tolist(), callsigns[keep].tolist())
        return batch, np.flatnonzero(bad)

    def _adsb_block(self, block: RecordBlock, rows: np.ndarray, lat_e7: np.ndarray, lon_e7: np.ndarray,
                    alt: np.ndarray, vn: np.ndarray, ve: np.ndarray, vu: np.ndarray, bad: np.ndarray,
                    ids: np.ndarray, pressure: np.ndarray, callsigns: np.ndarray, not_valid_out: np.ndarray) -> None:
        """ADSB_VEHICLE rows of ``block`` into the columns (see :meth:`_adsb`, whose rules these are)."""
        dt = wire_dtype(_ADSB)
        m = block.payload[rows, :dt.itemsize].copy().view(dt)[:, 0]
        icao, flags = m["ICAO_address"].astype(np.int64), m["flags"].astype(np.int64)
        lat_e7[rows], lon_e7[rows] = m["lat"], m["lon"]
        wrong = (icao <= 0) | (icao > 0xFFFFFF) | (flags & _F_COORDS == 0)
        has_alt = flags & _F_ALT != 0
        alt_type = m["altitude_type"].astype(np.int64)
        qnh, geo = mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH, mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC
        wrong |= has_alt & (alt_type != qnh) & (alt_type != geo)
        pressure[rows] = has_alt & (alt_type == qnh)
        altitude = m["altitude"]
        alt[rows] = np.where(has_alt, altitude * _MM, np.nan)
        not_valid = (~has_alt & (altitude != 0)).astype(np.int64)
        heading, hor = m["heading"].astype(np.int64), m["hor_velocity"]
        moving = (flags & _F_HEADING != 0) & (flags & _F_VELOCITY != 0)
        wrong |= moving & (heading >= 36000)  # course_deg = heading * 0.01 must lie in [0, 360)
        cos_t, sin_t = _course_table()
        h = np.where(moving & (heading < 36000), heading, 0)
        speed = hor * _CM
        vn[rows] = np.where(moving, speed * cos_t[h], np.nan)
        ve[rows] = np.where(moving, speed * sin_t[h], np.nan)
        not_valid += ~moving & (heading != 0)
        not_valid += ~moving & (hor != 0)
        vert = flags & _F_VERT != 0
        ver = m["ver_velocity"]
        vu[rows] = np.where(vert, ver * _CM, np.nan)
        not_valid += ~vert & (ver != 0)
        bad[rows] = wrong
        ids[rows] = _names(icao, self._adsb_ids, adsb_track_id)
        # callsigns: each distinct raw value decoded once (see _adsb), then spread by index
        texts, where = _mapped(m["callsign"], self._callsign_texts, _callsign_text)
        filled = (texts != "")[where]
        flagged = flags & _F_CALLSIGN != 0
        not_valid += ~flagged & filled
        shown = flagged & filled
        callsigns[rows[shown]] = texts[where[shown]]
        not_valid_out[rows] = not_valid

    # -- GLOBAL_POSITION_INT ----------------------------------------------------------------

    def _global_position(self, msg: Any, time_s: float) -> PositionReport:
        lat_e7, lon_e7 = msg.lat, msg.lon
        lat_deg, lon_deg, alt_m = lat_e7 * _DEG_E7, lon_e7 * _DEG_E7, msg.alt * _MM
        vn, ve, vu = msg.vx * _CM, msg.vy * _CM, -msg.vz * _CM  # NED: vz is positive down
        if not self._plausible(lat_e7, lon_e7, lat_deg, lon_deg, alt_m, vn, ve, vu):
            self._reject(f"GLOBAL_POSITION_INT from sys {msg.get_srcSystem()}", lat_e7, lon_e7, alt_m, vn, ve, vu)
        return PositionReport(vehicle_track_id(msg.get_srcSystem()), time_s, lat_deg, lon_deg, alt_m, vn, ve, vu,
                              Source.GLOBAL_POSITION, AltitudeKind.MSL)

    # -- ADSB_VEHICLE -----------------------------------------------------------------------

    def _adsb(self, msg: Any, time_s: float) -> PositionReport:
        icao = msg.ICAO_address
        if not 0 < icao <= 0xFFFFFF:
            raise InputError("bad_icao", f"ADSB_VEHICLE via sys {msg.get_srcSystem()}: ICAO address {icao:#x} "
                                         "out of range (1..0xFFFFFF)")
        flags = msg.flags
        if not flags & _F_COORDS:
            raise InputError("adsb_no_coords", f"{self._adsb_src(msg)}: coordinates not flagged valid; "
                                               "report unusable")
        lat_e7, lon_e7 = msg.lat, msg.lon
        not_valid = 0  # fields that carry a value but are not flagged valid (normal; counted silently)

        alt_m: float | None = None
        alt_kind = AltitudeKind.MSL
        if flags & _F_ALT:
            kind = _ALT_KINDS.get(msg.altitude_type)
            if kind is None:
                raise InputError("adsb_bad_altitude_type",
                                 f"{self._adsb_src(msg)}: unknown altitude_type {msg.altitude_type}")
            alt_m, alt_kind = msg.altitude * _MM, kind
        elif msg.altitude:
            not_valid += 1

        vn: float | None = None
        ve: float | None = None
        if flags & _F_HEADING and flags & _F_VELOCITY:
            course_deg = msg.heading * 0.01  # course over ground, clockwise from north
            if not 0.0 <= course_deg < 360.0:
                raise InputError("adsb_bad_heading",
                                 f"{self._adsb_src(msg)}: heading {course_deg:g} deg out of range [0, 360)")
            speed_mps = msg.hor_velocity * _CM
            course = math.radians(course_deg)
            vn, ve = speed_mps * math.cos(course), speed_mps * math.sin(course)
        else:
            not_valid += bool(msg.heading) + bool(msg.hor_velocity)

        vu: float | None = None
        if flags & _F_VERT:
            vu = msg.ver_velocity * _CM  # positive up
        elif msg.ver_velocity:
            not_valid += 1

        lat_deg, lon_deg = lat_e7 * _DEG_E7, lon_e7 * _DEG_E7
        if not self._plausible(lat_e7, lon_e7, lat_deg, lon_deg, alt_m, vn, ve, vu):
            self._reject(self._adsb_src(msg), lat_e7, lon_e7, alt_m, vn, ve, vu)

        callsign: str | None = None
        raw = msg.callsign
        text = (raw.decode("ascii", "replace") if isinstance(raw, bytes | bytearray) else str(raw)).strip("\x00 ")
        if flags & _F_CALLSIGN:
            callsign = text or None
        elif text:
            not_valid += 1
        if not_valid:
            self._counters.count("adsb_field_not_valid", not_valid)
        return PositionReport(adsb_track_id(icao), time_s, lat_deg, lon_deg, alt_m, vn, ve, vu,
                              Source.ADSB, alt_kind, callsign)

    @staticmethod
    def _adsb_src(msg: Any) -> str:
        return f"ADSB_VEHICLE {msg.ICAO_address:06X} via sys {msg.get_srcSystem()}"

    # -- POSITION_TARGET_GLOBAL_INT --------------------------------------------------------

    def _position_target(self, msg: Any, time_s: float) -> TargetReport | None:
        mask = msg.type_mask
        if mask & _TARGET_NO_POSITION:  # velocity-only guided control: no goal to report
            self._counters.count("target_not_position")
            return None
        sysid = msg.get_srcSystem()
        src = f"POSITION_TARGET_GLOBAL_INT from sys {sysid}"
        frame = msg.coordinate_frame
        alt_m: float | None = None
        if frame in _MSL_FRAMES:
            alt_m = None if mask & _TARGET_NO_ALT else float(msg.alt)
        elif frame not in _UNKNOWN_ALT_FRAMES:  # relative to home or terrain: unknown here
            raise InputError("target_bad_frame", f"{src}: coordinate_frame {frame} is not a global frame")
        lat_e7, lon_e7 = msg.lat_int, msg.lon_int
        lat_deg, lon_deg = lat_e7 * _DEG_E7, lon_e7 * _DEG_E7
        if not self._plausible(lat_e7, lon_e7, lat_deg, lon_deg, alt_m, None, None, None):
            self._reject(src, lat_e7, lon_e7, alt_m, None, None, None)
        return TargetReport(vehicle_track_id(sysid), time_s, lat_deg, lon_deg, alt_m)

    # -- HEARTBEAT --------------------------------------------------------------------------

    def _heartbeat(self, msg: Any, time_s: float) -> HeartbeatReport | None:
        if not is_vehicle_heartbeat(msg.type, msg.autopilot, msg.get_srcComponent()):
            self._counters.count("heartbeat_not_vehicle")
            return None
        sysid = msg.get_srcSystem()
        return HeartbeatReport(vehicle_track_id(sysid), time_s, sysid, msg.get_srcComponent(), msg.type,
                               msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status,
                               mode_name(autopilot_family(msg.autopilot), msg.custom_mode),
                               bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), self._link)

    # -- vehicle state: parameters, mission, landed state, acknowledgements -----------------

    def _param_value(self, msg: Any, time_s: float) -> ParamReport:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else str(msg.param_id)
        value = float(msg.param_value)
        if not math.isfinite(value):
            raise InputError("non_finite_field", f"PARAM_VALUE {name} from sys {msg.get_srcSystem()}: {value!r}")
        return ParamReport(vehicle_track_id(msg.get_srcSystem()), time_s, name, value)

    def _mission_current(self, msg: Any, time_s: float) -> MissionCurrentReport:
        return MissionCurrentReport(vehicle_track_id(msg.get_srcSystem()), time_s, int(msg.seq))

    _LANDED: ClassVar[dict[int, str]] = {mavlink.MAV_LANDED_STATE_ON_GROUND: "on_ground", mavlink.MAV_LANDED_STATE_IN_AIR: "in_air",
               mavlink.MAV_LANDED_STATE_TAKEOFF: "takeoff", mavlink.MAV_LANDED_STATE_LANDING: "landing"}

    def _extended_sys_state(self, msg: Any, time_s: float) -> LandedReport:
        return LandedReport(vehicle_track_id(msg.get_srcSystem()), time_s,
                            self._LANDED.get(msg.landed_state, "undefined"))

    def _command_ack(self, msg: Any, time_s: float) -> AckReport | None:
        if (msg.target_system, msg.target_component) not in self._own_ids:  # another station's (MAVProxy is 255 too)
            self._counters.count("ack_not_ours")
            return None
        cmd = mavlink.enums["MAV_CMD"].get(msg.command)
        res = mavlink.enums["MAV_RESULT"].get(msg.result)
        return AckReport(vehicle_track_id(msg.get_srcSystem()), time_s,
                         cmd.name if cmd is not None else str(msg.command),
                         res.name.removeprefix("MAV_RESULT_") if res is not None else str(msg.result))

    # -- plausibility -----------------------------------------------------------------------

    def _plausible(self, lat_e7: float, lon_e7: float, lat_deg: float, lon_deg: float, alt_m: float | None,
                   vn: float | None, ve: float | None, vu: float | None) -> bool:
        """One cheap test of everything :meth:`_reject` checks (NaN and inf fail every comparison)."""
        cfg = self._cfg
        return bool(
            -90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0 and (lat_e7 or lon_e7)
            and (alt_m is None or cfg.min_alt_m <= alt_m <= cfg.max_alt_m)
            and (vn is None or ve is None or vn * vn + ve * ve <= self._max_speed2)
            and (vu is None or -cfg.max_vertical_speed_mps <= vu <= cfg.max_vertical_speed_mps))

    def _reject(self, src: str, lat_e7: float, lon_e7: float, alt_m: float | None, vn: float | None,
                ve: float | None, vu: float | None) -> None:
        """Raise the InputError that says why a report failed :meth:`_plausible`."""
        _lat_lon(src, lat_e7, lon_e7)
        cfg = self._cfg
        if alt_m is not None:
            _finite(src, "altitude", alt_m, "m")
            if not cfg.min_alt_m <= alt_m <= cfg.max_alt_m:
                raise InputError("absurd_altitude", f"{src}: altitude {alt_m:g} m out of range "
                                                    f"[{cfg.min_alt_m:g}, {cfg.max_alt_m:g}]")
        if vn is not None and ve is not None:
            horizontal_mps = math.hypot(vn, ve)
            _finite(src, "horizontal speed", horizontal_mps, "m/s")
            if horizontal_mps > cfg.max_speed_mps:
                raise InputError("absurd_speed", f"{src}: horizontal speed {horizontal_mps:g} m/s above "
                                                 f"{cfg.max_speed_mps:g} m/s")
        if vu is not None:
            _finite(src, "vertical speed", vu, "m/s")
            if abs(vu) > cfg.max_vertical_speed_mps:
                raise InputError("absurd_speed", f"{src}: vertical speed {vu:g} m/s beyond "
                                                 f"±{cfg.max_vertical_speed_mps:g} m/s")
        raise InputError("implausible", f"{src}: implausible report")  # pragma: no cover - _plausible agrees


def _finite(src: str, what: str, value: float, unit: str) -> None:
    if not math.isfinite(value):
        raise InputError("non_finite", f"{src}: {what} {value} {unit} is not finite")


def _lat_lon(src: str, lat_e7: float, lon_e7: float) -> None:
    """InputError for a latitude/longitude (degE7) that is a sentinel or out of range."""
    if lat_e7 == _INT32_MAX or lon_e7 == _INT32_MAX:
        raise InputError("lat_lon_unknown", f"{src}: latitude/longitude unknown (INT32_MAX sentinel)")
    if lat_e7 == 0 and lon_e7 == 0:
        raise InputError("lat_lon_unknown", f"{src}: latitude/longitude 0/0 (no fix)")
    lat_deg, lon_deg = lat_e7 * _DEG_E7, lon_e7 * _DEG_E7
    _finite(src, "latitude", lat_deg, "deg")
    _finite(src, "longitude", lon_deg, "deg")
    if not -90.0 <= lat_deg <= 90.0:
        raise InputError("lat_lon_out_of_range", f"{src}: latitude {lat_deg:g} deg out of range [-90, 90]")
    if not -180.0 <= lon_deg <= 180.0:
        raise InputError("lat_lon_out_of_range", f"{src}: longitude {lon_deg:g} deg out of range [-180, 180]")
