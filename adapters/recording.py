"""The record: ``--record`` writes every packet received and sent to a tlog.

A tlog record is an 8-byte big-endian microsecond UNIX timestamp and one MAVLink packet
(see :mod:`adapters.tlog`, which reads them back).

:class:`TlogWriter` writes records and owns the flush policy: whatever it has written is
handed to the OS within ``flush_interval_s`` of the next write or :meth:`TlogWriter.tick`
(the run loop ticks at least every 0.5 s), so a killed process loses at most the last
second of its record.  :meth:`TlogWriter.reopen` is log rotation (``SIGHUP``).

:class:`Recorder` is the live record: one lock, one order.  Packets are recorded when
they are received (on the link's thread, a :class:`~adapters.links.LinkSet` listener) and
when they are sent, each stamped no earlier than the record before it, so the record's
clock never goes back.  The pipeline then takes the received packets from the recorder,
in the record's order and at the record's times: a replay of the record sees exactly what
the live run saw.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from adapters.links import LinkPacket, tlog_time
from adapters.mav import mavlink
from gcs.counters import Counters

_log = logging.getLogger("gcs.record")
_TS = struct.Struct(">Q")
# Records are handed to the OS once the oldest unflushed one is this old (monotonic s): with the run
# loop's tick at most 0.5 s apart, nothing waits longer than 1 s.
FLUSH_INTERVAL_S = 0.5


class TlogWriter:
    """Appends ``(timestamp, packet)`` records; readable by ``gcs replay`` and pymavlink.

    Not thread-safe: live, :class:`Recorder` serialises every call.  ``flush_interval_s``:
    how long a written record may stay in the process's buffer (checked on each write and
    :meth:`tick`); 0 flushes every record.
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = FLUSH_INTERVAL_S,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self._monotonic = monotonic
        self._fh: BinaryIO | None = None
        self._dirty_since: float | None = None  # when the oldest unflushed record was written
        self.records = 0  # records written, over every file
        self.flushes = 0
        self.reopens = 0

    def start(self) -> TlogWriter:
        if self._fh is None:
            self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in stop()
        return self

    def stop(self) -> None:
        if self._fh is not None:
            self.flush()
            self._fh.close()
            self._fh = None

    def write(self, time_s: float, packet: bytes | bytearray) -> None:
        self.write_raw(_TS.pack(round(time_s * 1e6)) + packet)

    def write_raw(self, data: bytes | bytearray) -> None:
        """One record's bytes, in one write (also the shared input's lines: ``adapters.shared_record``)."""
        if self._fh is None:
            raise RuntimeError("TlogWriter.write before start()")
        self._fh.write(data)  # one write per record
        self.records += 1
        if self._dirty_since is None:
            self._dirty_since = self._monotonic()
        self.tick()

    def tick(self) -> None:
        """Flush if the oldest unflushed record has waited ``flush_interval_s``."""
        since = self._dirty_since
        if since is not None and self._monotonic() - since >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self.flushes += 1
        self._dirty_since = None

    def reopen(self) -> bool:
        """Log rotation: flush, and if the file was moved or removed, close it and open a new one
        at ``path`` (appended to if something is there by then).  Every record is in exactly one
        of the files.  Returns whether a new file was opened; an error opening it keeps the old one."""
        if self._fh is None:
            raise RuntimeError("TlogWriter.reopen before start()")
        self.flush()
        try:
            moved = not os.path.samestat(os.fstat(self._fh.fileno()), os.stat(self.path))
        except FileNotFoundError:
            moved = True
        if not moved:
            return False
        fh = open(self.path, "ab")  # noqa: SIM115 - closed in stop(); OSError: the old file stays open
        self._fh.close()
        self._fh = fh
        self.reopens += 1
        return True

    def __enter__(self) -> TlogWriter:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


class Recorder:
    """The live record and the order in which the pipeline takes received packets.

    ``received`` (a :meth:`LinkSet.add_listener <adapters.links.LinkSet.add_listener>`
    listener, on the link's thread), ``injected`` (a packet heard elsewhere, e.g. a PX4
    ACK through MAVSDK) and ``sent`` (a link's ``on_sent``, on the sender's thread) each
    stamp and record their packet under one lock: the stamp is the packet's own time, or
    the last record's if that is later (a link that stamped a packet a moment before
    another link recorded one, a sent packet recorded between, or the system clock
    stepping back), or the run loop's clock if it has moved past both (:meth:`advance`:
    a packet that reaches the recorder after the cycles it was stamped for have run is
    recorded as arriving after them).  :meth:`take` hands the received ones to the run
    loop in that order, at those times.  ``writer`` None: the same order and times,
    nothing written.

    At most ``max_queued`` packets wait for :meth:`take` (the run loop has stalled); beyond
    that they are recorded but not handed on, counted as ``pipeline_queue_full``.
    """

    def __init__(self, writer: TlogWriter | None, counters: Counters, *, max_queued: int = 100_000) -> None:
        self.writer = writer
        self._counters = counters
        self._max_queued = max_queued
        self._lock = threading.Lock()
        self._queue: collections.deque[LinkPacket] = collections.deque()
        self._last_s = float("-inf")
        self._mav = mavlink.MAVLink(None)
        self.clamped = 0  # packets stamped later than their own time, to keep the record in order
        self._closed = False  # take_last was called
        self.after_close = 0  # packets received after it, dropped
        self.write_errors = 0

    def received(self, packet: LinkPacket) -> None:
        self.received_batch([packet])

    def received_batch(self, packets: list[LinkPacket]) -> None:
        """:meth:`received` of each of ``packets``, in order, under one lock (a
        :meth:`LinkSet.add_batch_listener <adapters.links.LinkSet.add_batch_listener>` listener)."""
        with self._lock:
            if self._closed:  # the run loop has taken its last packet: a replay must not see more
                self.after_close += len(packets)
                return
            queue, limit, replace = self._queue, self._max_queued, dataclasses.replace
            for packet in packets:
                t_s = self._stamp(packet.time_s)
                if t_s != packet.time_s:
                    packet = replace(packet, time_s=t_s)
                self._write(t_s, packet.packet)
                if len(queue) >= limit:
                    self._counters.problem("pipeline_queue_full", f"{packet.link}: the run loop has {len(queue)} "
                                           "packets waiting; packet recorded, not processed")
                    continue
                queue.append(packet)

    def take_last(self) -> list[LinkPacket]:
        """:meth:`take`, for the last time: received packets after this are neither recorded nor
        handed on (``after_close`` counts them), so the record holds exactly what the run took.
        What is sent is still recorded (the hand-back on stop)."""
        with self._lock:
            self._closed = True
            out = list(self._queue)
            self._queue.clear()
        return out

    @property
    def waiting(self) -> int:
        """Received packets not yet taken."""
        return len(self._queue)

    def injected(self, frame: bytes, link: str, time_s: float) -> None:
        """A packet heard outside the links (``link`` names where: a PX4 ACK through MAVSDK):
        decoded, recorded and queued like a received one; bad bytes are counted (``bad_crc``)."""
        with self._lock:
            try:
                msg = self._mav.decode(bytearray(frame))
            except Exception as exc:  # untrusted bytes
                self._counters.problem("bad_crc", f"{link}: bad MAVLink packet: {exc}")
                return
        self.received(LinkPacket(tlog_time(time_s), link, msg, bytes(frame)))

    def sent(self, time_s: float, packet: bytes) -> None:
        with self._lock:
            self._write(self._stamp(tlog_time(time_s)), packet)

    def take(self) -> list[LinkPacket]:
        """Every received packet not yet taken, in the record's order, each at its recorded time."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
        return out

    def advance(self, time_s: float) -> list[LinkPacket]:
        """The run loop is about to run the cycles due before ``time_s`` (its clock, to the
        microsecond): from now on every packet is stamped no earlier than that, so that a replay
        runs those cycles before it too, as the live run did.  Returns :meth:`take`: the packets
        recorded before, which the loop must process first."""
        with self._lock:
            if time_s > self._last_s:
                self._last_s = time_s
            out = list(self._queue)
            self._queue.clear()
        return out

    def tick(self) -> None:
        """The run loop's turn (at least every 0.5 s): the writer's flush policy."""
        if self.writer is not None:
            with self._lock:
                self.writer.tick()

    def reopen(self) -> None:
        """Log rotation (SIGHUP): :func:`reopen_record`, between two records."""
        with self._lock:
            reopen_record(self.writer)

    def _stamp(self, t_s: float) -> float:
        if t_s < self._last_s:
            self.clamped += 1
            return self._last_s
        self._last_s = t_s
        return t_s

    def _write(self, t_s: float, packet: bytes) -> None:
        if self.writer is None:
            return
        try:
            self.writer.write(t_s, packet)
        except (OSError, ValueError) as exc:  # disk full, file closed: count it, never kill a link thread
            self.write_errors += 1
            self._counters.problem("record_write_error", f"record {self.writer.path}: cannot write: {exc}")


def reopen_record(writer: TlogWriter | None) -> None:
    """SIGHUP: the record goes on in a new file at the same path if it was moved (log rotation),
    and this is logged; without a record, the signal is logged and ignored.  Never raises."""
    if writer is None:
        _log.info("SIGHUP: no --record to re-open; ignored")
        return
    records = writer.records
    try:
        opened = writer.reopen()
    except OSError as exc:
        _log.error("SIGHUP: cannot open a new record at %s (%s); still writing the old file",
                   writer.path, exc.strerror or exc)
        return
    if opened:
        _log.info("SIGHUP: record re-opened at %s after %d records (the moved file is complete)",
                  writer.path, records)
    else:
        _log.info("SIGHUP: record %s was not moved; flushed, still writing it", writer.path)
