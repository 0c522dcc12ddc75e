"""The live simulator's own truth, written as JSON lines: the referee's input (:mod:`sitl_fixtures.referee`).

``python -m sitl_fixtures.sim SCENARIO --truth-out PATH ...`` writes, one JSON object a line:

* first a header::

    {"kind": "header", "scenario": "...", "start_unix_s": 1765533600.12, "tick_s": 0.05,
     "time_scale": 10.0, "station": {"lat_deg": .., "lon_deg": .., "alt_m": ..},
     "vehicles": [{"id": "sys:1", "sysid": 1, "autopilot": "ardupilot", "mode": "AUTO"}, ...],
     "traffic": [{"id": "icao:A1B2C3", "icao": "A1B2C3"}, ...]}

* at every physics tick, for every vehicle and traffic target, its exact state at the start of the
  tick (the velocity is the one it holds until the next tick, so positions are linear between
  consecutive samples of an id)::

    {"kind": "state", "t_s": 12.35, "id": "sys:1", "e": .., "n": .., "alt": .., "ve": .., "vn": ..,
     "vu": .., "mode": "AUTO"}          # metres east / north of the station, altitude MSL, m/s;
                                        # rounded to mm and mm/s; "mode" null for traffic

* events as they happen (``t_s`` sim time):

  - ``{"kind": "mode", "t_s", "id", "mode", "by": "scenario"|"command"|"pilot"|"failsafe"}``
  - ``{"kind": "received", "t_s", "msg": "COMMAND_LONG"|"SET_POSITION_TARGET_GLOBAL_INT"|...,
    "src_system", "src_component", "target_system", "target_component", "command": int|null,
    "accepted": bool}``: every command-type message the simulator receives on any link, also
    those addressed to systems it does not simulate (``accepted`` false);
  - ``{"kind": "waypoint", "t_s", "id", "seq"}`` (MISSION_ITEM_REACHED),
    ``{"kind": "mission_complete", "t_s", "id"}``, ``{"kind": "armed", "t_s", "id", "armed"}``,
    ``{"kind": "link", "t_s", "id", "up": bool}`` (a scenario link outage starting or ending).

The file is flushed about twice a second (wall time) and when the simulator stops (also on SIGTERM).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import IO, Any

from sitl_fixtures.motion import State

FLUSH_EVERY_S = 0.5


def _mm(x: float) -> float:
    return round(x, 3)


class TruthLog:
    """Writes the truth JSON lines (see the module docstring); a context manager."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._out: IO[str] = self.path.open("w", encoding="utf-8")
        self._last_flush = time.monotonic()
        self.lines = 0

    def __enter__(self) -> TruthLog:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _write(self, doc: dict[str, Any]) -> None:
        self._out.write(json.dumps(doc, separators=(",", ":")) + "\n")
        self.lines += 1
        if time.monotonic() - self._last_flush >= FLUSH_EVERY_S:
            self.flush()

    def header(self, **fields: Any) -> None:
        self._write({"kind": "header", **fields})

    def state(self, t_s: float, track_id: str, s: State, mode: str | None) -> None:
        self._write({"kind": "state", "t_s": round(t_s, 6), "id": track_id, "e": _mm(s.east_m), "n": _mm(s.north_m),
                     "alt": _mm(s.alt_m), "ve": _mm(s.ve_mps), "vn": _mm(s.vn_mps), "vu": _mm(s.vu_mps),
                     "mode": mode})

    def event(self, kind: str, t_s: float, **fields: Any) -> None:
        self._write({"kind": kind, "t_s": round(t_s, 6), **fields})

    def flush(self) -> None:
        if not self._out.closed:
            self._out.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if not self._out.closed:
            self._out.flush()
            self._out.close()
