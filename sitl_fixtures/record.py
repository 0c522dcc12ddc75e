"""A scenario's products in virtual time: the tlog a gcs would have recorded, the
truth JSON and a gcs config TOML.  Deterministic: same inputs, same bytes.

The tlog holds, with sim-time timestamps (``start_unix_s + t``), what a gcs connected
to the simulator would have received after asking for GLOBAL_POSITION_INT at
``position_rate_hz`` and POSITION_TARGET_GLOBAL_INT at ``target_rate_hz``: every
vehicle's HEARTBEAT, its GLOBAL_POSITION_INT stream, the POSITION_TARGET_GLOBAL_INT
stream of every GUIDED vehicle with a goal (:func:`~sitl_fixtures.wire.guided_goal`) and,
from the first vehicle, one ADSB_VEHICLE per traffic target at ``adsb_rate_hz``.
Streams are phase-shifted across each period (as independent autopilots are), every
event time is a whole microsecond and each position is computed at exactly the
timestamp of its record.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters.mav import mavlink
from adapters.recording import TlogWriter
from gcs.config import load_config
from sitl_fixtures import wire
from sitl_fixtures.motion import Motion, State
from sitl_fixtures.scenario import Scenario, Station
from sitl_fixtures.truth import Truth

_BATCH = 4096  # events converted to WGS84 in one vectorised call

HEARTBEAT, POSITION, ADSB, TARGET = "heartbeat", "position", "adsb", "target"
_SLOT = {HEARTBEAT: 2, POSITION: 4, ADSB: 6, TARGET: 7}  # eighth-of-a-slot offsets keep kinds apart


@dataclass(frozen=True, slots=True)
class Stream:
    """A periodic message of one track: ``kind`` of track ``index`` every ``period_us``."""

    kind: str
    index: int  # into scenario.vehicles (heartbeat, position, target) or scenario.traffic (adsb)
    period_us: int
    phase_us: int


def streams(s: Scenario, position_rate_hz: float = 2.0, adsb_rate_hz: float = 1.0,
            heartbeat_rate_hz: float = 1.0, target_rate_hz: float = 1.0) -> list[Stream]:
    """The streams of a connected, requested fleet, each phase-shifted within its period
    (track i of n in the i-th of n slots; each kind at its own offset within the slot)."""
    out: list[Stream] = []
    fleet = range(len(s.vehicles))
    guided = [i for i in fleet if wire.guided_goal(s.vehicles[i]) is not None]
    for kind, indices, count, rate in ((HEARTBEAT, fleet, len(s.vehicles), heartbeat_rate_hz),
                                       (POSITION, fleet, len(s.vehicles), position_rate_hz),
                                       (ADSB, range(len(s.traffic)), len(s.traffic), adsb_rate_hz),
                                       (TARGET, guided, len(s.vehicles), target_rate_hz)):
        if rate <= 0.0:
            continue
        period_us = round(1e6 / rate)
        out += [Stream(kind, i, period_us, period_us * (8 * i + _SLOT[kind]) // (8 * count)) for i in indices]
    return out


def events(stream_list: Sequence[Stream], duration_s: float) -> Iterator[tuple[int, int, Stream]]:
    """(t_us, order, stream) for every emission in [0, duration_s), in time order."""
    end_us = round(duration_s * 1e6)
    heap = [(st.phase_us, order, st) for order, st in enumerate(stream_list) if st.phase_us < end_us]
    heapq.heapify(heap)
    while heap:
        t_us, order, st = heapq.heappop(heap)
        yield t_us, order, st
        if t_us + st.period_us < end_us:
            heapq.heappush(heap, (t_us + st.period_us, order, st))


def record_tlog(s: Scenario, path: str | Path, *, duration_s: float | None = None, position_rate_hz: float = 2.0,
                adsb_rate_hz: float = 1.0, heartbeat_rate_hz: float = 1.0, target_rate_hz: float = 1.0) -> int:
    """Write the scenario's tlog; returns the number of records."""
    duration = s.duration_s if duration_s is None else duration_s
    frame = wire.station_frame(s.station)
    vehicles = [Motion(v.motion.legs()) for v in s.vehicles]
    traffic = [Motion(t.motion.legs()) for t in s.traffic]
    packers = [wire.Packer(v.sysid) for v in s.vehicles]
    heartbeats = [wire.heartbeat(v.mode) for v in s.vehicles]
    goals = [wire.guided_goal(v) for v in s.vehicles]
    pending: list[tuple[int, Stream]] = []

    def state(t_us: int, st: Stream) -> State:
        if st.kind == ADSB:
            return traffic[st.index].state_at(t_us / 1e6)
        now = vehicles[st.index].state_at(t_us / 1e6)
        goal = goals[st.index] if st.kind == TARGET else None
        return now if goal is None else wire.goal_state(now, goal)

    def flush(writer: TlogWriter) -> None:
        geos = iter(wire.to_geo(frame, [state(t_us, st) for t_us, st in pending if st.kind != HEARTBEAT]))
        for t_us, st in pending:
            msg: mavlink.MAVLink_message
            if st.kind == HEARTBEAT:
                msg = heartbeats[st.index]
            elif st.kind == POSITION:
                msg = wire.global_position_int(next(geos), t_us / 1e6, s.station.alt_m)
            elif st.kind == TARGET:
                msg = wire.position_target_global_int(next(geos), t_us / 1e6)
            else:
                msg = wire.adsb_vehicle(s.traffic[st.index], next(geos))
            writer.write(s.start_unix_s + t_us / 1e6, packers[0 if st.kind == ADSB else st.index].pack(msg))
        pending.clear()

    with TlogWriter(path) as writer:
        for t_us, _, st in events(streams(s, position_rate_hz, adsb_rate_hz, heartbeat_rate_hz, target_rate_hz),
                                  duration):
            pending.append((t_us, st))
            if len(pending) >= _BATCH:
                flush(writer)
        flush(writer)
        return writer.records


def write_truth(truth: Truth, path: str | Path) -> None:
    Path(path).write_text(truth.to_json(), encoding="utf-8")


def gcs_config_toml(station: Station, detection: Mapping[str, float | int], comment: str = "",
                    sections: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """A gcs config (``[station]``, ``[detection]`` and any further ``sections``), checked by gcs's loader."""
    lines = [f"# {line}".rstrip() for line in comment.splitlines()]
    lines += ["[station]", f"lat_deg = {station.lat_deg!r}", f"lon_deg = {station.lon_deg!r}",
              f"alt_m = {station.alt_m!r}", "", "[detection]"]
    lines += [f"{key} = {value!r}" for key, value in detection.items()]
    for name, table in (sections or {}).items():
        lines += ["", f"[{name}]"]
        lines += [f"{key} = " + (("true" if value else "false") if isinstance(value, bool) else
                                 repr(list(value)) if isinstance(value, tuple) else repr(value))
                  for key, value in table.items()]
    text = "\n".join(lines) + "\n"
    load_config(text, source="generated gcs config")  # raises ConfigError on an unknown key
    return text
