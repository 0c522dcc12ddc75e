"""The record: ``--record`` writes every packet received and sent to a tlog.

A tlog record is an 8-byte big-endian microsecond UNIX timestamp and one MAVLink packet
(see :mod:`adapters.tlog`, which reads them back).
"""

from __future__ import annotations

import struct
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

_TS = struct.Struct(">Q")


class TlogWriter:
    """Appends ``(timestamp, packet)`` records; readable by ``gcs replay`` and pymavlink."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: BinaryIO | None = None
        self.records = 0

    def start(self) -> TlogWriter:
        if self._fh is None:
            self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in stop()
        return self

    def stop(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def write(self, time_s: float, packet: bytes | bytearray) -> None:
        if self._fh is None:
            raise RuntimeError("TlogWriter.write before start()")
        self._fh.write(_TS.pack(round(time_s * 1e6)))
        self._fh.write(packet)
        self.records += 1

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def __enter__(self) -> TlogWriter:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
