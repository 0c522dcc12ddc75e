"""Typed updates: what every adapter (live link, tlog replay) yields.

The adapters translate wire messages (GLOBAL_POSITION_INT, ADSB_VEHICLE, HEARTBEAT,
POSITION_TARGET_GLOBAL_INT) into these, in SI units, at the edge.  Live links and tlog replay yield exactly the
same objects, so everything downstream is blind to where data came from.

Track ids: ``sys:<sysid>`` for a vehicle's own GLOBAL_POSITION_INT, and
``icao:<6 uppercase hex digits>`` for ADS-B traffic.  Another station's vehicle, shared over
Zenoh, is ``sys:<sysid>@<station>`` (sysid 1 at A and at B are different aircraft); an ADS-B
target keeps its ICAO id whoever saw it, so two stations' reports of it are one track.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class Source(StrEnum):
    """Which kind of report a position came from."""

    GLOBAL_POSITION = "global_position_int"
    ADSB = "adsb_vehicle"
    SHARED = "shared"  # another station's track, over Zenoh ([zenoh] share_tracks)


class AltitudeKind(StrEnum):
    """What an altitude is measured against."""

    MSL = "msl"  # GNSS / geometric altitude above mean sea level
    PRESSURE = "pressure"  # barometric (QNH) altitude, as ADS-B pressure altitude


def vehicle_track_id(sysid: int) -> str:
    return f"sys:{sysid}"


def adsb_track_id(icao_address: int) -> str:
    return f"icao:{icao_address & 0xFFFFFF:06X}"


def shared_track_id(track_id: str, station: str) -> str:
    """The id here of a track that ``station`` published as ``track_id``: vehicles get the station."""
    return f"{track_id}@{station}" if track_id.startswith("sys:") else track_id


@dataclass(frozen=True, slots=True)
class PositionReport:
    """One position (and, when known, velocity) report of one target.

    Velocities are in the target's own local level frame: north, east, up (up is
    positive climbing, unlike MAVLink's NED ``vz``).  ``None`` means unknown.
    """

    track_id: str
    time_s: float  # time of the report, UNIX s (log clock in replay)
    lat_deg: float
    lon_deg: float
    alt_m: float | None  # altitude above MSL (see alt_kind); None: unknown
    vel_north_mps: float | None
    vel_east_mps: float | None
    vel_up_mps: float | None
    source: Source
    alt_kind: AltitudeKind = AltitudeKind.MSL
    callsign: str | None = None


@dataclass(frozen=True, eq=False)
class PositionBatch:
    """Position reports as columns, in arrival order: row k is one :class:`PositionReport`.

    What replay's array decode yields (``adapters.decode.Translator.translate_block``) for a run of
    records between two cycles.  Unknown values (``None`` in a report) are NaN here: the rows come
    from integer wire fields, which are never non-finite, so NaN means "not known" and nothing else.
    """

    track_ids: Sequence[str]
    time_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    vel_north_mps: np.ndarray
    vel_east_mps: np.ndarray
    vel_up_mps: np.ndarray
    sources: Sequence[Source]
    alt_kinds: Sequence[AltitudeKind]
    callsigns: Sequence[str | None]

    def __len__(self) -> int:
        return len(self.track_ids)

    def rows(self, k0: int, k1: int) -> PositionBatch:
        """Rows ``k0:k1`` as a batch."""
        if k0 == 0 and k1 == len(self):
            return self
        cut = slice(k0, k1)
        return PositionBatch(self.track_ids[cut], self.time_s[cut], self.lat_deg[cut], self.lon_deg[cut],
                             self.alt_m[cut], self.vel_north_mps[cut], self.vel_east_mps[cut], self.vel_up_mps[cut],
                             self.sources[cut], self.alt_kinds[cut], self.callsigns[cut])

    def report(self, k: int) -> PositionReport:
        """Row k as a report."""
        def known(a: np.ndarray) -> float | None:
            v = float(a[k])
            return None if v != v else v

        return PositionReport(self.track_ids[k], float(self.time_s[k]), float(self.lat_deg[k]), float(self.lon_deg[k]),
                              known(self.alt_m), known(self.vel_north_mps), known(self.vel_east_mps),
                              known(self.vel_up_mps), self.sources[k], self.alt_kinds[k], self.callsigns[k])


@dataclass(frozen=True, slots=True)
class HeartbeatReport:
    """Identity of a MAVLink system, from its HEARTBEAT."""

    track_id: str
    time_s: float
    sysid: int
    compid: int
    vehicle_type: int  # MAV_TYPE
    autopilot: int  # MAV_AUTOPILOT
    base_mode: int
    custom_mode: int
    system_status: int
    mode: str = ""  # the flight mode's name ("AUTO", "GUIDED", "MISSION", "OFFBOARD", ...; adapters/modes.py)
    armed: bool = False  # MAV_MODE_FLAG_SAFETY_ARMED
    link: str | None = None  # the link it came in on (None in replay)


@dataclass(frozen=True, slots=True)
class TargetReport:
    """A vehicle's current guided position target (its goal), from POSITION_TARGET_GLOBAL_INT.

    Only a real position target makes one: a vehicle under velocity-only guided control
    reports none.  ``alt_m`` is the target's altitude above MSL when the message gives
    it (frame MAV_FRAME_GLOBAL / GLOBAL_INT), ``None`` when it is relative to home or to
    terrain (neither is known here) or ignored by the target's type mask.
    """

    track_id: str  # the vehicle's, ``sys:<sysid>``
    time_s: float  # time of the report (receipt), UNIX s (log clock in replay)
    lat_deg: float
    lon_deg: float
    alt_m: float | None  # above MSL; None: unknown


@dataclass(frozen=True, slots=True)
class ParamReport:
    """One parameter of a vehicle (PARAM_VALUE), in the autopilot's own units (WPNAV_SPEED is cm/s)."""

    track_id: str
    time_s: float
    name: str
    value: float


@dataclass(frozen=True, slots=True)
class MissionCurrentReport:
    """The mission item a vehicle is flying to (MISSION_CURRENT)."""

    track_id: str
    time_s: float
    seq: int


@dataclass(frozen=True, slots=True)
class LandedReport:
    """Whether a vehicle is flying (EXTENDED_SYS_STATE landed_state)."""

    track_id: str
    time_s: float
    landed_state: str  # "on_ground", "in_air", "takeoff", "landing" or "undefined"


@dataclass(frozen=True, slots=True)
class AckReport:
    """A COMMAND_ACK addressed to this ground station."""

    track_id: str
    time_s: float
    command: str  # MAV_CMD name, e.g. "MAV_CMD_DO_SET_MODE"
    result: str  # MAV_RESULT name without the prefix, e.g. "ACCEPTED"


@dataclass(frozen=True, slots=True)
class IntentReport:
    """Another station's plan for one of its vehicles (``gcs/<station>/plans/<cluster>`` over Zenoh).

    Step ``k`` is flown from ``start_s + k * step_s`` for ``step_s`` at ``speed_mps[k]`` on
    ``heading_deg[k]``, seed convention: counter-clockwise from east (+x), on the publishing
    station's east/north axes.  After the last step the vehicle is taken to fly on as its
    track says.  Empty ``heading_deg``: the vehicle flies no published plan any more (the
    plan ended or was withdrawn).
    """

    track_id: str  # the foreign vehicle's track id here, e.g. "sys:1@B"
    time_s: float  # when it was received (the run's clock)
    station: str  # the publishing station
    plan_id: str  # the plan's id there ("" for an advisory plan)
    start_s: float  # UNIX s: when step 0 starts
    step_s: float
    heading_deg: tuple[float, ...]  # seed convention: counter-clockwise from east
    speed_mps: tuple[float, ...]


Report = (PositionReport | HeartbeatReport | TargetReport | ParamReport | MissionCurrentReport | LandedReport
          | AckReport | IntentReport)
