"""Flight-mode names: the one table between MAVLink ``custom_mode`` numbers and gcs's mode names.

The core speaks mode *names* ("AUTO", "GUIDED", "MISSION", "OFFBOARD" ...); the wire
speaks ``HEARTBEAT.custom_mode`` numbers, whose meaning depends on the autopilot:

* ArduCopter: ``custom_mode`` is the mode number (ArduCopter ``mode.h``: STABILIZE 0,
  ACRO 1, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6, CIRCLE 7, LAND 9, DRIFT 11,
  SPORT 13, FLIP 14, AUTOTUNE 15, POSHOLD 16, BRAKE 17, THROW 18, AVOID_ADSB 19,
  GUIDED_NOGPS 20, SMART_RTL 21, FLOWHOLD 22, FOLLOW 23, ZIGZAG 24, SYSTEMID 25,
  AUTOROTATE 26, AUTO_RTL 27).
* PX4: ``custom_mode`` packs a main mode in bits 16-23 and a sub mode in bits 24-31
  (``px4_custom_mode.h``): MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4 (sub modes READY 1,
  TAKEOFF 2, LOITER 3 = "HOLD", MISSION 4, RTL 5, LAND 6, RTGS 7, FOLLOW_TARGET 8,
  PRECLAND 9), ACRO 5, OFFBOARD 6, STABILIZED 7.

Used by the translator (heartbeat → mode name), the uplinks (mode name → DO_SET_MODE)
and the simulator, so each fact lives here once.
"""

from __future__ import annotations

from gcs.orders import Autopilot

ARDUCOPTER_MODES: dict[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
    9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
    19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG",
    25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
}
ARDUCOPTER_NUMBERS: dict[str, int] = {name: num for num, name in ARDUCOPTER_MODES.items()}

PX4_MAIN_MODES: dict[int, str] = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                                  7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES: dict[int, str] = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND",
                                      7: "RTGS", 8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_MAIN_AUTO = 4


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's packed ``custom_mode``: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def mode_name(autopilot: Autopilot, custom_mode: int) -> str:
    """The mode name of a HEARTBEAT's ``custom_mode``; ``UNKNOWN(<n>)`` when not in the table."""
    if autopilot is Autopilot.ARDUPILOT:
        return ARDUCOPTER_MODES.get(custom_mode, f"UNKNOWN({custom_mode})")
    if autopilot is Autopilot.PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_AUTO:
            name = PX4_AUTO_SUB_MODES.get(sub)
            return name if name is not None else f"UNKNOWN({custom_mode})"
        return PX4_MAIN_MODES.get(main, f"UNKNOWN({custom_mode})")
    return f"UNKNOWN({custom_mode})"


def custom_mode(autopilot: Autopilot, name: str) -> int:
    """The ``custom_mode`` number that selects mode ``name``; KeyError if the autopilot has no such mode."""
    if autopilot is Autopilot.ARDUPILOT:
        return ARDUCOPTER_NUMBERS[name]
    if autopilot is Autopilot.PX4:
        for sub, sub_name in PX4_AUTO_SUB_MODES.items():
            if sub_name == name:
                return px4_custom_mode(PX4_MAIN_AUTO, sub)
        for main, main_name in PX4_MAIN_MODES.items():
            if main_name == name and main != PX4_MAIN_AUTO:
                return px4_custom_mode(main)
    raise KeyError(f"{autopilot} has no mode {name!r}")
