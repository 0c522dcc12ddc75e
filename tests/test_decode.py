"""MAVLink → typed reports (adapters/decode.py): field conversions, ADS-B flags, bad input."""

from __future__ import annotations

import itertools
import logging
import math
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.decode import Translator
from adapters.mav import mavlink, mavutil
from gcs.config import InputConfig
from gcs.counters import Counters
from gcs.model import AltitudeKind, HeartbeatReport, PositionReport, Source, TargetReport

T = 1_700_000_000.25
INT32_MAX = 2**31 - 1
F_COORDS = mavlink.ADSB_FLAGS_VALID_COORDS
F_ALT = mavlink.ADSB_FLAGS_VALID_ALTITUDE
# the flags of the optional fields, in the order of test_adsb_flag_combinations
OPTIONAL = (F_ALT, mavlink.ADSB_FLAGS_VALID_HEADING, mavlink.ADSB_FLAGS_VALID_VELOCITY,
            mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID, mavlink.ADSB_FLAGS_VALID_CALLSIGN)
ALL_FLAGS = F_COORDS | sum(OPTIONAL)
TM_X, TM_Y, TM_Z = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
                    mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
POSITION_ONLY = 0x0DF8  # velocity, acceleration, yaw and yaw rate ignored (the simulator's)
ARDUPILOT_MASK = 0xFDF8  # recent ArduCopter: the same, plus its 0xF000 "last byte"
VELOCITY_ONLY = 0x0FC7  # ArduCopter under guided velocity control: x, y, z, accelerations, yaw ignored
FRAME_GLOBAL, FRAME_GLOBAL_INT = mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT


def wire(msg: Any, sysid: int = 3, compid: int = 1, v1: bool = False) -> Any:
    """``msg`` as it arrives: packed by a sender ``sysid``, decoded by a receiver."""
    packet = msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid), force_mavlink1=v1)
    return mavlink.MAVLink(None).decode(bytearray(packet))


def gpi(lat: float = 47.3977, lon: float = 8.5455, alt_mm: int = 488_000, vx: int = 150, vy: int = -250,
        vz: int = 120, hdg: int = 65535, sysid: int = 3, v1: bool = False) -> Any:
    msg = mavlink.MAVLink_global_position_int_message(
        123456, round(lat * 1e7), round(lon * 1e7), alt_mm, 20_000, vx, vy, vz, hdg)
    return wire(msg, sysid, v1=v1)


def adsb(icao: int = 0xA1B2C3, flags: int = ALL_FLAGS, lat_e7: int = 473_977_000, lon_e7: int = 85_455_000,
         altitude_mm: int = 1_524_000, altitude_type: int = mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
         heading_cdeg: int = 9000, hor_cmps: int = 5000, ver_cmps: int = -150,
         callsign: bytes = b"DLH4U  ", sysid: int = 200) -> Any:
    msg = mavlink.MAVLink_adsb_vehicle_message(icao, lat_e7, lon_e7, altitude_type, altitude_mm, heading_cdeg,
                                               hor_cmps, ver_cmps, callsign, mavlink.ADSB_EMITTER_TYPE_LIGHT,
                                               1, flags, 1200)
    return wire(msg, sysid)


def target(lat_e7: int = 473_977_000, lon_e7: int = 85_455_000, alt: float = 538.5,
           frame: int = FRAME_GLOBAL_INT, mask: int = POSITION_ONLY, sysid: int = 5) -> Any:
    msg = mavlink.MAVLink_position_target_global_int_message(
        424242, frame, mask, lat_e7, lon_e7, alt, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.5, 0.0)
    return wire(msg, sysid)


def heartbeat(mav_type: int = mavlink.MAV_TYPE_QUADROTOR,
              autopilot: int = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, sysid: int = 4, compid: int = 1) -> Any:
    msg = mavlink.MAVLink_heartbeat_message(mav_type, autopilot, 81, 4, mavlink.MAV_STATE_ACTIVE, 3)
    return wire(msg, sysid, compid)


@pytest.fixture
def counters() -> Counters:
    return Counters()


@pytest.fixture
def tr(counters: Counters) -> Translator:
    return Translator(InputConfig(), counters)


def position(tr: Translator, msg: Any) -> PositionReport:
    report = tr.translate(msg, T)
    assert isinstance(report, PositionReport)
    return report


def rejected(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture, msg: Any, kind: str,
             text: str) -> None:
    """``msg`` is bad input of ``kind``: None, counted, and logged with ``text`` in the message."""
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert tr.translate(msg, T) is None
    assert counters[kind] == 1, counters.as_dict()
    assert any(text in r.getMessage() and f"[{kind}]" in r.getMessage() for r in caplog.records), caplog.text


# -- GLOBAL_POSITION_INT -------------------------------------------------------------------

def test_wanted_ids() -> None:
    assert {0, 33, 87, 246, 22, 42, 245, 77} == Translator.WANTED_IDS


def test_global_position_int_fields(tr: Translator) -> None:
    r = position(tr, gpi(lat=-33.8688, lon=151.2093, alt_mm=-12_345, vx=150, vy=-250, vz=120, sysid=7))
    assert r.track_id == "sys:7"
    assert r.source is Source.GLOBAL_POSITION and r.alt_kind is AltitudeKind.MSL
    assert r.time_s == T
    assert r.lat_deg == pytest.approx(-33.8688, abs=1e-9) and r.lon_deg == pytest.approx(151.2093, abs=1e-9)
    assert r.alt_m == pytest.approx(-12.345)
    assert r.vel_north_mps == pytest.approx(1.5) and r.vel_east_mps == pytest.approx(-2.5)
    assert r.vel_up_mps == pytest.approx(-1.2)  # NED vz +1.2 m/s = descending
    assert r.callsign is None


def test_global_position_int_climbing_is_positive_up(tr: Translator) -> None:
    assert position(tr, gpi(vz=-300)).vel_up_mps == pytest.approx(3.0)


def test_global_position_int_heading_is_not_used(tr: Translator) -> None:
    a, b = position(tr, gpi(hdg=65535)), position(tr, gpi(hdg=27000))
    assert (a.vel_north_mps, a.vel_east_mps) == (b.vel_north_mps, b.vel_east_mps)


def test_global_position_int_mavlink1(tr: Translator) -> None:
    r = position(tr, gpi(lat=10.0, lon=-20.0, vx=-100, sysid=9, v1=True))
    assert (r.track_id, r.lat_deg, r.lon_deg, r.vel_north_mps) == ("sys:9", pytest.approx(10.0),
                                                                   pytest.approx(-20.0), pytest.approx(-1.0))


def test_equator_and_prime_meridian_are_valid(tr: Translator) -> None:
    assert position(tr, gpi(lat=0.0, lon=8.0)).lat_deg == 0.0
    assert position(tr, gpi(lat=47.0, lon=0.0)).lon_deg == 0.0
    assert position(tr, gpi(lat=-90.0, lon=180.0)).lat_deg == -90.0


# -- ADSB_VEHICLE --------------------------------------------------------------------------

def test_adsb_all_fields(tr: Translator, counters: Counters) -> None:
    r = position(tr, adsb(icao=0x00ABCD, heading_cdeg=9000, hor_cmps=5000, ver_cmps=-150, callsign=b"DLH4U  "))
    assert r.track_id == "icao:00ABCD" and r.source is Source.ADSB
    assert r.lat_deg == pytest.approx(47.3977) and r.lon_deg == pytest.approx(8.5455)
    assert r.alt_m == pytest.approx(1524.0) and r.alt_kind is AltitudeKind.MSL
    assert r.vel_north_mps == pytest.approx(0.0, abs=1e-9) and r.vel_east_mps == pytest.approx(50.0)
    assert r.vel_up_mps == pytest.approx(-1.5)  # ADS-B ver_velocity is positive up
    assert r.callsign == "DLH4U"
    assert counters.total() == 0


@pytest.mark.parametrize(("heading_cdeg", "north", "east"), [
    (0, 1.0, 0.0), (9000, 0.0, 1.0), (18000, -1.0, 0.0), (27000, 0.0, -1.0),
    (4500, math.sqrt(0.5), math.sqrt(0.5)), (31500, math.sqrt(0.5), -math.sqrt(0.5)),
    (3000, math.cos(math.radians(30)), 0.5),
])
def test_adsb_course_is_clockwise_from_north(tr: Translator, heading_cdeg: int, north: float,
                                             east: float) -> None:
    r = position(tr, adsb(heading_cdeg=heading_cdeg, hor_cmps=2000))
    assert r.vel_north_mps == pytest.approx(20.0 * north, abs=1e-9)
    assert r.vel_east_mps == pytest.approx(20.0 * east, abs=1e-9)


@pytest.mark.parametrize(("altitude_type", "kind"), [
    (mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH, AltitudeKind.PRESSURE),
    (mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC, AltitudeKind.MSL),
])
def test_adsb_altitude_type(tr: Translator, altitude_type: int, kind: AltitudeKind) -> None:
    r = position(tr, adsb(altitude_type=altitude_type, altitude_mm=914_400))
    assert r.alt_kind is kind and r.alt_m == pytest.approx(914.4)


def test_adsb_unknown_altitude_type(tr: Translator, counters: Counters,
                                    caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, adsb(altitude_type=7), "adsb_bad_altitude_type", "altitude_type 7")


@pytest.mark.parametrize("bits", list(itertools.product((False, True), repeat=len(OPTIONAL))))
def test_adsb_flag_combinations(counters: Counters, tr: Translator, bits: tuple[bool, ...]) -> None:
    flags = F_COORDS | sum(f for f, on in zip(OPTIONAL, bits, strict=True) if on)
    alt_ok, heading_ok, velocity_ok, vert_ok, callsign_ok = bits
    r = position(tr, adsb(flags=flags))
    assert (r.lat_deg, r.lon_deg) == (pytest.approx(47.3977), pytest.approx(8.5455))
    assert (r.alt_m is not None) == alt_ok
    assert (r.vel_north_mps is not None) == (r.vel_east_mps is not None) == (heading_ok and velocity_ok)
    assert (r.vel_up_mps is not None) == vert_ok
    assert (r.callsign is not None) == callsign_ok
    # every field that carries a value but is not flagged valid is counted, silently
    not_valid = (not alt_ok) + (not (heading_ok and velocity_ok)) * 2 + (not vert_ok) + (not callsign_ok)
    assert counters["adsb_field_not_valid"] == not_valid
    assert set(counters.as_dict()) <= {"adsb_field_not_valid"}


def test_adsb_fields_not_valid_are_not_logged(tr: Translator, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG):
        position(tr, adsb(flags=F_COORDS))
    assert caplog.records == []


def test_adsb_zero_fields_not_flagged_are_not_counted(tr: Translator, counters: Counters) -> None:
    r = position(tr, adsb(flags=F_COORDS, altitude_mm=0, heading_cdeg=0, hor_cmps=0, ver_cmps=0, callsign=b""))
    assert (r.alt_m, r.vel_north_mps, r.vel_up_mps, r.callsign) == (None, None, None, None)
    assert counters["adsb_field_not_valid"] == 0


def test_adsb_callsign_nuls_and_spaces(tr: Translator) -> None:
    assert position(tr, adsb(callsign=b" N123\x00\x00")).callsign == "N123"
    assert position(tr, adsb(callsign=b"        ")).callsign is None


def test_adsb_no_coords(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, adsb(flags=ALL_FLAGS & ~F_COORDS, icao=0x3C6444),
             "adsb_no_coords", "ADSB_VEHICLE 3C6444 via sys 200: coordinates not flagged valid")


@pytest.mark.parametrize("icao", [0, 0x1000000, 0xFFFFFFFF])
def test_adsb_bad_icao(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture, icao: int) -> None:
    rejected(tr, counters, caplog, adsb(icao=icao), "bad_icao", "ICAO address")


def test_adsb_max_icao_is_valid(tr: Translator) -> None:
    assert position(tr, adsb(icao=0xFFFFFF)).track_id == "icao:FFFFFF"


def test_adsb_bad_heading(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, adsb(heading_cdeg=36000), "adsb_bad_heading", "heading 360 deg")


# -- POSITION_TARGET_GLOBAL_INT ------------------------------------------------------------

def test_position_target_fields(tr: Translator, counters: Counters) -> None:
    r = tr.translate(target(lat_e7=-338_688_000, lon_e7=1_512_093_000, alt=123.25, sysid=7), T)
    assert isinstance(r, TargetReport)
    assert (r.track_id, r.time_s, r.alt_m) == ("sys:7", T, 123.25)
    assert r.lat_deg == pytest.approx(-33.8688, abs=1e-9) and r.lon_deg == pytest.approx(151.2093, abs=1e-9)
    assert counters.total() == 0


@pytest.mark.parametrize("mask", [POSITION_ONLY, ARDUPILOT_MASK, 0xFFF8, 0])
@pytest.mark.parametrize("frame", [FRAME_GLOBAL, FRAME_GLOBAL_INT])
def test_position_target_msl_frames(tr: Translator, frame: int, mask: int) -> None:
    """Recent ArduPilot sends MAV_FRAME_GLOBAL with 0xFDF8, older GLOBAL_INT with 0xFFF8: both MSL."""
    r = tr.translate(target(alt=-12.5, frame=frame, mask=mask), T)
    assert isinstance(r, TargetReport) and r.alt_m == -12.5


@pytest.mark.parametrize("frame", [mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                   mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT])
def test_position_target_relative_or_terrain_altitude_is_unknown(tr: Translator, counters: Counters,
                                                                 frame: int) -> None:
    r = tr.translate(target(alt=99_999.0, frame=frame), T)  # not an MSL altitude: not range-checked either
    assert isinstance(r, TargetReport)
    assert (r.lat_deg, r.lon_deg, r.alt_m) == (pytest.approx(47.3977), pytest.approx(8.5455), None)
    assert counters.total() == 0


def test_position_target_altitude_ignored(tr: Translator) -> None:
    r = tr.translate(target(mask=POSITION_ONLY | TM_Z), T)
    assert isinstance(r, TargetReport) and r.alt_m is None and r.lat_deg == pytest.approx(47.3977)


@pytest.mark.parametrize("mask", [VELOCITY_ONLY, POSITION_ONLY | TM_X, POSITION_ONLY | TM_Y, 0xFFFF])
def test_position_target_without_a_position_is_counted_silently(tr: Translator, counters: Counters,
                                                                caplog: pytest.LogCaptureFixture,
                                                                mask: int) -> None:
    with caplog.at_level(logging.DEBUG):
        assert tr.translate(target(mask=mask, lat_e7=0, lon_e7=0), T) is None  # 0/0: nothing is checked
    assert counters.as_dict() == {"target_not_position": 1} and caplog.records == []


@pytest.mark.parametrize("frame", [mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED, 99])
def test_position_target_in_a_frame_that_is_not_global(tr: Translator, counters: Counters,
                                                       caplog: pytest.LogCaptureFixture, frame: int) -> None:
    rejected(tr, counters, caplog, target(frame=frame, sysid=6), "target_bad_frame",
             f"POSITION_TARGET_GLOBAL_INT from sys 6: coordinate_frame {frame} is not a global frame")


@pytest.mark.parametrize(("kwargs", "kind", "text"), [
    ({"lat_e7": 950_000_000}, "lat_lon_out_of_range", "latitude 95 deg out of range [-90, 90]"),
    ({"lon_e7": -1_800_000_001}, "lat_lon_out_of_range", "longitude -180 deg out of range"),
    ({"lat_e7": INT32_MAX}, "lat_lon_unknown", "latitude/longitude unknown (INT32_MAX sentinel)"),
    ({"lat_e7": 0, "lon_e7": 0}, "lat_lon_unknown", "latitude/longitude 0/0 (no fix)"),
    ({"alt": 40_000.0}, "absurd_altitude", "altitude 40000 m out of range"),
    ({"alt": math.nan}, "non_finite", "altitude nan m is not finite"),
    ({"alt": math.inf}, "non_finite", "altitude inf m is not finite"),
])
def test_position_target_bad_input(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture,
                                   kwargs: dict[str, Any], kind: str, text: str) -> None:
    rejected(tr, counters, caplog, target(sysid=8, **kwargs), kind, f"POSITION_TARGET_GLOBAL_INT from sys 8: {text}")


# -- HEARTBEAT -----------------------------------------------------------------------------

def test_heartbeat_of_a_vehicle(tr: Translator) -> None:
    r = tr.translate(heartbeat(sysid=12, compid=1), T)
    assert r == HeartbeatReport("sys:12", T, 12, 1, mavlink.MAV_TYPE_QUADROTOR,
                                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 81, 4, mavlink.MAV_STATE_ACTIVE,
                                mode="GUIDED", armed=False)


@pytest.mark.parametrize(("mav_type", "autopilot"), [
    (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID),
    (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA),
    (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID),
])
def test_heartbeat_of_a_ground_station_or_companion(tr: Translator, counters: Counters,
                                                    caplog: pytest.LogCaptureFixture, mav_type: int,
                                                    autopilot: int) -> None:
    with caplog.at_level(logging.DEBUG):
        assert tr.translate(heartbeat(mav_type, autopilot), T) is None
    assert counters["heartbeat_not_vehicle"] == 1 and caplog.records == []


# -- bad input -----------------------------------------------------------------------------

def test_latitude_out_of_range(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, gpi(lat=95.1, sysid=3), "lat_lon_out_of_range",
             "GLOBAL_POSITION_INT from sys 3: latitude 95.1 deg out of range [-90, 90]")


def test_longitude_out_of_range(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, gpi(lon=-180.5), "lat_lon_out_of_range", "longitude -180.5 deg out of range")


def test_adsb_latitude_out_of_range(tr: Translator, counters: Counters,
                                    caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, adsb(lat_e7=-910_000_000, icao=0xABC123), "lat_lon_out_of_range",
             "ADSB_VEHICLE ABC123 via sys 200: latitude -91 deg out of range")


@pytest.mark.parametrize(("lat_e7", "lon_e7", "text"), [
    (INT32_MAX, 85_455_000, "INT32_MAX"), (473_977_000, INT32_MAX, "INT32_MAX"),
    (INT32_MAX, INT32_MAX, "INT32_MAX"), (0, 0, "0/0 (no fix)"),
])
@pytest.mark.parametrize("which", ["gpi", "adsb"])
def test_lat_lon_unknown(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture, lat_e7: int,
                         lon_e7: int, text: str, which: str) -> None:
    msg = gpi(lat=lat_e7 / 1e7, lon=lon_e7 / 1e7) if which == "gpi" else adsb(lat_e7=lat_e7, lon_e7=lon_e7)
    rejected(tr, counters, caplog, msg, "lat_lon_unknown", text)


@pytest.mark.parametrize(("kwargs", "text"), [
    ({"vx": 20_000, "vy": 0}, "horizontal speed 200 m/s above 100 m/s"),
    ({"vx": 15_000, "vy": -15_000}, "horizontal speed 212.1"),
    ({"vz": 1_500}, "vertical speed -15 m/s beyond ±10 m/s"),
    ({"vz": -1_500}, "vertical speed 15 m/s beyond ±10 m/s"),
])
def test_absurd_speed(counters: Counters, caplog: pytest.LogCaptureFixture, kwargs: dict[str, Any],
                      text: str) -> None:
    tr = Translator(InputConfig(max_speed_mps=100.0, max_vertical_speed_mps=10.0), counters)
    rejected(tr, counters, caplog, gpi(**kwargs), "absurd_speed", text)


def test_absurd_adsb_speed(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, adsb(hor_cmps=65_000), "absurd_speed", "horizontal speed 650 m/s above 600")


def test_absurd_adsb_vertical_speed(counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    tr = Translator(InputConfig(max_vertical_speed_mps=10.0), counters)
    rejected(tr, counters, caplog, adsb(ver_cmps=2_000), "absurd_speed", "vertical speed 20 m/s")


def test_speed_at_the_limit_is_valid(counters: Counters) -> None:
    tr = Translator(InputConfig(max_speed_mps=100.0, max_vertical_speed_mps=10.0), counters)
    assert tr.translate(gpi(vx=10_000, vy=0, vz=-1_000), T) is not None
    assert counters.total() == 0


@pytest.mark.parametrize(("alt_mm", "text"), [
    (40_000_000, "altitude 40000 m out of range [-1000, 30000]"),
    (-2_000_000, "altitude -2000 m out of range"),
])
def test_absurd_altitude(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture, alt_mm: int,
                         text: str) -> None:
    rejected(tr, counters, caplog, gpi(alt_mm=alt_mm), "absurd_altitude", text)


def test_absurd_adsb_altitude(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, adsb(altitude_mm=45_000_000), "absurd_altitude", "altitude 45000 m")


def test_absurd_adsb_altitude_not_flagged_is_ignored(tr: Translator) -> None:
    assert position(tr, adsb(flags=ALL_FLAGS & ~F_ALT, altitude_mm=45_000_000)).alt_m is None


@pytest.mark.parametrize("field", ["lat", "lon", "alt", "vx", "vz"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture, field: str,
                    value: float) -> None:
    """Fields that never come from the wire as floats, but a message object may carry them."""
    msg = gpi()
    setattr(msg, field, value)
    rejected(tr, counters, caplog, msg, "non_finite", "is not finite")


def test_ignored_types_are_counted_silently(tr: Translator, counters: Counters,
                                            caplog: pytest.LogCaptureFixture) -> None:
    msgs = [wire(mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
            wire(mavlink.MAVLink_attitude_message(2, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
            wire(mavlink.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 100, 50, 0, 0, 0, 0, 0, 0))]
    with caplog.at_level(logging.DEBUG):
        assert [tr.translate(m, T) for m in msgs] == [None, None, None]
    assert counters.as_dict() == {"ignored:ATTITUDE": 2, "ignored:SYS_STATUS": 1}
    assert caplog.records == []


def unknown_packet(msgid: int, sysid: int, payload: bytes = b"\x01\x02\x03") -> bytes:
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, sysid, 1, msgid & 0xFFFF, msgid >> 16)
    return header + payload + b"\x00\x00"


def test_unknown_message_id(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    msgid = 14_000
    assert msgid not in mavlink.mavlink_map
    msg = mavlink.MAVLink(None).decode(bytearray(unknown_packet(msgid, sysid=9)))
    rejected(tr, counters, caplog, msg, "unknown_message", "message id 14000 from sys 9")


def test_bad_data(tr: Translator, counters: Counters, caplog: pytest.LogCaptureFixture) -> None:
    rejected(tr, counters, caplog, mavlink.MAVLink_bad_data(bytearray(b"\x01\x02"), "invalid MAVLink prefix"),
             "bad_data", "invalid MAVLink prefix")


def test_bad_input_costs_no_valid_data(tr: Translator, counters: Counters) -> None:
    stream = [gpi(sysid=1), gpi(lat=95.0, sysid=2), adsb(icao=0x111111), adsb(icao=0), heartbeat(sysid=1),
              adsb(flags=0), target(sysid=2, frame=1), target(sysid=3), gpi(sysid=3, alt_mm=99_000_000),
              target(sysid=4, mask=VELOCITY_ONLY), gpi(sysid=4)]
    out = [tr.translate(m, T) for m in stream]
    assert [r.track_id if r else None for r in out] == [
        "sys:1", None, "icao:111111", None, "sys:1", None, None, "sys:3", None, None, "sys:4"]
    assert counters.as_dict() == {"lat_lon_out_of_range": 1, "bad_icao": 1, "adsb_no_coords": 1,
                                  "absurd_altitude": 1, "target_bad_frame": 1, "target_not_position": 1}


def test_messages_from_a_live_udp_link(tr: Translator) -> None:
    """The same translation on messages that came through pymavlink over a real loopback socket."""
    rx = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    try:
        port = rx.port.getsockname()[1]
        tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=21, source_component=1)
        try:
            tx.mav.global_position_int_send(1, 473_977_000, 85_455_000, 500_000, 20_000, 100, 200, -50, 65535)
            msg = rx.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
        finally:
            tx.close()
    finally:
        rx.close()
    assert msg is not None
    r = position(tr, msg)
    assert (r.track_id, r.vel_north_mps, r.vel_east_mps, r.vel_up_mps) == (
        "sys:21", pytest.approx(1.0), pytest.approx(2.0), pytest.approx(0.5))


HEADING_AND_VELOCITY = mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY
INT16 = st.integers(-(2**15), 2**15 - 1)
INT32 = st.one_of(st.integers(-(2**31), 2**31 - 1), st.sampled_from([0, INT32_MAX, 900_000_000, -1_800_000_001]))


@settings(max_examples=300, deadline=None)
@given(lat=INT32, lon=INT32, alt=INT32, vx=INT16, vy=INT16, vz=INT16)
def test_global_position_int_accepted_iff_plausible(lat: int, lon: int, alt: int, vx: int, vy: int,
                                                    vz: int) -> None:
    cfg = InputConfig(max_speed_mps=150.0, max_vertical_speed_mps=50.0, min_alt_m=-100.0, max_alt_m=5000.0)
    counters = Counters()
    msg = wire(mavlink.MAVLink_global_position_int_message(0, lat, lon, alt, 0, vx, vy, vz, 65535))
    report = Translator(cfg, counters).translate(msg, T)
    plausible = (abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000 and (lat, lon) != (0, 0)
                 and -100_000 <= alt <= 5_000_000 and math.hypot(vx, vy) <= 15_000 and abs(vz) <= 5_000)
    assert (report is not None) == plausible, counters.as_dict()
    assert counters.total() == (0 if plausible else 1) and counters["implausible"] == 0


@settings(max_examples=300, deadline=None)
@given(lat=INT32, lon=INT32, alt=INT32, heading=st.integers(0, 35999), hor=st.integers(0, 65535), ver=INT16,
       flags=st.integers(0, 0x1FF))
def test_adsb_accepted_iff_plausible(lat: int, lon: int, alt: int, heading: int, hor: int, ver: int,
                                     flags: int) -> None:
    counters = Counters()
    report = Translator(InputConfig(), counters).translate(
        adsb(flags=flags, lat_e7=lat, lon_e7=lon, altitude_mm=alt, heading_cdeg=heading, hor_cmps=hor,
             ver_cmps=ver), T)
    plausible = (bool(flags & F_COORDS) and abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000
                 and (lat, lon) != (0, 0) and (not flags & F_ALT or -1_000_000 <= alt <= 30_000_000)
                 and (flags & HEADING_AND_VELOCITY != HEADING_AND_VELOCITY or hor <= 60_000)
                 and (not flags & mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID or abs(ver) <= 20_000))
    assert (report is not None) == plausible, counters.as_dict()
    assert counters.total() - counters["adsb_field_not_valid"] == (0 if plausible else 1)


FRAMES = st.sampled_from([0, 1, 3, 5, 6, 10, 11, 8])


@settings(max_examples=300, deadline=None)
@given(lat=INT32, lon=INT32, alt=st.floats(-2000.0, 40_000.0, width=32), frame=FRAMES,
       mask=st.integers(0, 0xFFFF))
def test_position_target_accepted_iff_a_plausible_position(lat: int, lon: int, alt: float, frame: int,
                                                           mask: int) -> None:
    counters = Counters()
    report = Translator(InputConfig(), counters).translate(target(lat, lon, alt, frame, mask), T)
    has_position = not mask & (TM_X | TM_Y)
    msl = frame in (0, 5) and not mask & TM_Z
    plausible = (frame in (0, 3, 5, 6, 10, 11) and abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000
                 and (lat, lon) != (0, 0) and (not msl or -1000.0 <= alt <= 30_000.0))
    assert (report is not None) == (has_position and plausible), counters.as_dict()
    if report is not None:
        assert isinstance(report, TargetReport) and (report.alt_m is not None) == msl
        assert report.alt_m is None or report.alt_m == alt
    assert counters.total() == 1 - (report is not None)
    assert counters["target_not_position"] == (not has_position)
