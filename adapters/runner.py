"""Drivers: replay a tlog on its own clock, or run live on MAVLink links on the wall clock.

Both run the same :class:`Pipeline` with the same loop body, :meth:`Pipeline.step`: the
pure core (:class:`gcs.monitor.Monitor` behind a :class:`gcs.scheduler.Scheduler`) gets
the same typed reports, and the consumers the same read-only views; only the clock and
the packet source differ.  In replay the log clock drives everything, so a replay at any
``speed`` yields exactly the same events.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from adapters.clock import ScaledClock, WallClock
from adapters.decode import Translator
from adapters.links import GCS_COMPID, GCS_SYSID, LinkPacket, LinkSet, tlog_time
from adapters.output import Consumer, EventConsumer
from adapters.recording import Recorder, TlogWriter, reopen_record
from adapters.shared_record import SharedBatch, SharedReader, SharedWriter, sidecar_path
from adapters.signing import load_signing_key
from adapters.tlog import PacketBlocks, PacketDecoder, RecordBlock, TlogReader
from adapters.uplink import ArduPilotUplink
from gcs.clock import ManualClock
from gcs.closed_loop import ClosedLoop
from gcs.config import Config
from gcs.counters import Counters
from gcs.events import SummaryEvent
from gcs.model import Report
from gcs.monitor import ConfirmedConflictHandler, CycleResult, Monitor
from gcs.resolution import ResolutionHandler
from gcs.scheduler import Scheduler
from gcs.view import CycleView

_log = logging.getLogger("gcs.runner")
# Live, a cycle at T runs once the clock is this far (wall seconds) past T, so that a packet stamped just
# before T, on its way from a link thread to the recorder, is in it.  One later than that is stamped after
# the cycle (Recorder.advance): either way a replay of the recording sees exactly what the cycle saw.
LIVE_GRACE_S = 0.02
LIVE_TAKE_EVERY_S = 0.02  # live, a busy airspace's trickle of packets waits this long (at most) to be taken with the next
LIVE_BUSY_PER_S = 2000  # live, packets a second from which the links are busy (and a trickle waits)
_LIVE_BLOCK_MIN = 32  # live, a run of this many hot packets is decoded as a block
MAX_QUEUED = 100_000  # live, received packets waiting for the loop (it has stalled): more are recorded, not processed


class Received(Protocol):
    """A packet from the source: a tlog record (replay) or a link packet (live)."""

    @property
    def time_s(self) -> float: ...  # its time on the run's clock, UNIX s

    @property
    def msg(self) -> Any: ...  # the decoded pymavlink message, or None (a tlog record not decoded)

    @property
    def packet(self) -> bytes: ...  # the raw packet, for recording


@runtime_checkable
class SharedSource(Protocol):
    """A consumer that also brings reports: the other stations' tracks and plans (``share_tracks``)."""

    def drain(self, now_s: float) -> Sequence[Report]: ...  # what arrived, checked against the run's clock


@dataclass
class RunStats:
    records: int = 0  # packets taken from the source
    last_s: float | None = None  # the latest packet time


class Pipeline:
    """Translator → monitor → scheduler → consumers, shared by replay and live.

    ``consumers`` get every cycle's :class:`~gcs.view.CycleView`, then a last view with the
    run's :class:`~gcs.events.SummaryEvent` (:meth:`finish`).  The pipeline is a context
    manager: entering it starts every consumer, in order, in one
    :class:`contextlib.ExitStack` (if one fails to start, those already started are
    stopped); leaving it stops them in reverse order.  ``handler`` is the resolution seam;
    by default a :class:`ResolutionHandler`, with a deadline measured by ``solve_clock``
    (live) or none (replay: exact and reproducible).  ``recorder(time_s, packet)``, if
    given, is called with every packet taken (replay's ``--record``; live, the
    :class:`~adapters.recording.Recorder` records each packet at receipt instead).
    :meth:`new_segment` starts a fresh core on a new clock (a replay whose log clock
    starts again), keeping the consumers, counters and stats.

    Shared input (``docs/zenoh.md``, "Recording and replaying shared input"): every batch of
    reports a consumer's ``drain`` brings (or ``shared_input`` plays back) is handed to
    ``shared_record`` as a :class:`~adapters.shared_record.SharedBatch` keyed by the cycle it is
    ingested before; ``shared_input()``, if given, gives the recorded batches in order, and each
    is ingested just before its cycle (after the packets the live run had taken by then).
    """

    def __init__(self, config: Config, counters: Counters, consumers: Sequence[EventConsumer],
                 handler: ConfirmedConflictHandler | None = None,
                 solve_clock: Callable[[], float] | None = None, *,
                 recorder: Callable[[float, bytes], None] | None = None,
                 raw_recorder: Callable[[bytes], None] | None = None,
                 shared_record: Callable[[SharedBatch], None] | None = None,
                 shared_input: Callable[[], SharedBatch | None] | None = None) -> None:
        self.config = config
        self.counters = counters
        self._handler = handler
        self._solve_clock = solve_clock
        self.consumers = tuple(consumers)
        # Consumers that also bring reports (the Zenoh subscriber of the other stations' tracks,
        # [zenoh] share_tracks): drained into the monitor before each cycle, on the run's clock.
        self._drains: list[Callable[[float], Sequence[Report]]] = [
            c.drain for c in self.consumers if isinstance(c, SharedSource)]
        self.recorder = recorder
        self.raw_recorder = raw_recorder  # the same records, as the bytes of a block of them
        self.shared_record = shared_record
        self._shared_input = shared_input
        self._shared_next: SharedBatch | None = None  # read from shared_input, not yet ingested
        self.taken = 0  # packets taken and translated (not gcs's own read back): orders the shared batches
        self.stats = RunStats()
        self.segment = 0  # segments ended so far (new_segment)
        self._ended_reports = 0  # the reports and cycles of the segments ended
        self._ended_cycles = 0
        self._stack: contextlib.ExitStack | None = None
        self._new_core()

    def _new_core(self) -> None:
        """A fresh core (translator, monitor, closed loop, scheduler) on a clock that has not started."""
        config, handler = self.config, self._handler
        if handler is None:
            handler = ResolutionHandler(config, now_s=self._solve_clock)
        self.translator = Translator(config.input, self.counters)
        self.monitor = Monitor(config, self.counters, handler)
        self.loop: ClosedLoop | None = None
        if config.resolution.command and config.resolution.enabled and config.fleet.sysids:
            planner = handler if isinstance(handler, ResolutionHandler) else ResolutionHandler(
                config, now_s=self._solve_clock)
            planner.use_intents(self.monitor.intents)  # the monitor's intent book, whichever handler plans
            self.loop = ClosedLoop(config, self.monitor.vehicles, planner)
            self.monitor.controller = self.loop
        self.scheduler = Scheduler(self.monitor, config.detection.cycle_s)
        self._last: CycleResult | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Start every consumer, in order; if one fails, stop those already started and re-raise."""
        if self._stack is not None:
            raise RuntimeError("pipeline already started")
        with contextlib.ExitStack() as stack:
            for consumer in self.consumers:
                stack.enter_context(consumer)
            self._stack = stack.pop_all()

    def stop(self) -> None:
        """Stop every consumer, in reverse order (idempotent)."""
        self.__exit__(None, None, None)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        stack, self._stack = self._stack, None
        if stack is not None:
            stack.__exit__(exc_type, exc, tb)

    # -- the loop body ---------------------------------------------------------------------
    def step(self, now_s: float | None, received: Received | None = None) -> None:
        """One turn of the loop, the same in replay and live.

        Runs the cycles due strictly before the packet's time (a cycle at T sees every report
        stamped <= T), records and ingests the packet, then runs the cycles due before
        ``now_s`` (the run's clock).  ``received`` None: only time passes.
        """
        if received is not None and now_s is None:  # gcs's own packet, read back from a recording
            self.stats.records += 1
            if self.recorder is not None:
                self.recorder(received.time_s, received.packet)
            return  # live, what gcs sent was recorded, never translated, and moved no cycle
        if received is not None:
            t_s = received.time_s
            self._advance(t_s)
            self.stats.records += 1
            last = self.stats.last_s
            self.stats.last_s = t_s if last is None or t_s > last else last
            if self.recorder is not None:
                self.recorder(t_s, received.packet)
            self.taken += 1
            if received.msg is not None:
                report = self.translator.translate(received.msg, t_s, getattr(received, "link", None))
                if report is not None:
                    self.monitor.ingest(report)
        if now_s is not None:
            self._advance(now_s)

    @property
    def takes_blocks(self) -> bool:
        """Can :meth:`step_block` take the source's records?  Not with shared input to interleave."""
        return not self._drains and self._shared_input is None

    def step_block(self, block: RecordBlock, decoder: PacketDecoder) -> None:
        """:meth:`step` of every record of ``block`` (records on the reader's fast path, none of
        gcs's own: times never go back), in bulk: the block is cut at the cycles due among its
        records, and each piece is recorded, translated and ingested, its position reports as
        columns.  The same cycles, reports and counters as one :meth:`step` per record;
        ``decoder`` decodes the other rows (other messages, bad input), which
        :meth:`Translator.translate` takes one by one, in their place."""
        t = block.time_us / 1e6
        n, i = len(block), 0
        while i < n:
            self._advance(float(t[i]))  # the cycles due strictly before the piece's first record
            nxt = self.scheduler.next_cycle_s
            j = n if nxt is None else max(i + 1, int(np.searchsorted(t, nxt, side="right")))
            self._take(block.rows(i, j), float(t[j - 1]), decoder)
            i = j

    def _take(self, block: RecordBlock, last_s: float, decoder: PacketDecoder) -> None:
        """Record, translate and ingest ``block``, whose records no cycle separates."""
        self.stats.records += len(block)
        last = self.stats.last_s
        self.stats.last_s = last_s if last is None or last_s > last else last
        if self.raw_recorder is not None:
            self.raw_recorder(block.raw)
        elif self.recorder is not None:
            for k in range(len(block)):
                self.recorder(int(block.time_us[k]) / 1e6, block.packet(k))
        self.taken += len(block)
        batch, slow = self.translator.translate_block(block)
        start = 0  # batch rows ingested so far
        for done, k in enumerate(slow.tolist()):  # bad input: judged in place, as one step would
            upto = k - done  # the batch rows before block row k
            if upto > start:
                self.monitor.ingest_batch(batch.rows(start, upto))
                start = upto
            rec = block.record(k, decoder)
            if rec.msg is not None:
                report = self.translator.translate(rec.msg, rec.time_s)
                if report is not None:
                    self.monitor.ingest(report)
        if start < len(batch):
            self.monitor.ingest_batch(batch.rows(start, len(batch)))

    def finish(self, end_s: float | None = None) -> dict[str, Any]:
        """The source has ended: end the segment (:meth:`end_segment`), then publish the
        summary in a last view.  Returns the summary (its JSON form without the ``event`` key)."""
        self.end_segment(end_s)
        self._shared_unplayed()
        summary = SummaryEvent(self.stats.last_s, self.stats.records, self._ended_reports + self.monitor.reports,
                               self._ended_cycles + self.monitor.cycles, len(self.monitor.store),
                               len(self.monitor.lifecycle), tuple(self.counters.as_dict().items()))
        self._publish(self.monitor.view(self._last, events=(summary,), time_s=summary.time_s))
        out = summary.to_dict()
        del out["event"]
        return out

    def end_segment(self, end_s: float | None = None) -> None:
        """Run the cycle due at ``end_s`` if given (replay: the segment's last time), then, if the
        closed loop commands anything, its shutdown: every vehicle handed back."""
        if end_s is not None and math.isfinite(end_s):
            self._advance(end_s, inclusive=True)
        if self.loop is not None and self.loop.commanded:
            t_s = self._last.time_s if self._last is not None else (self.stats.last_s or 0.0)
            events, orders = self.loop.shutdown(t_s)
            if self._last is not None:  # hand every vehicle back: the uplinks act on these orders
                self._last = dataclasses.replace(self._last, events=tuple(events), orders=orders)
                self._publish(self.monitor.view(self._last))

    def new_segment(self, end_s: float | None = None) -> None:
        """The source's clock has started again (a log concatenated after a later one): end the
        current segment at ``end_s`` (:meth:`end_segment`) and go on with a fresh core on the new
        clock.  The consumers, counters and packet count carry on; the summary adds the segments'
        reports and cycles up, and its time is the last segment's."""
        self.end_segment(end_s)
        self._ended_reports += self.monitor.reports
        self._ended_cycles += self.monitor.cycles
        self.segment += 1
        self.stats.last_s = None
        self._new_core()

    def _advance(self, now_s: float, inclusive: bool = False) -> None:
        if self._drains:
            if self.scheduler.next_cycle_s is None:  # schedule the first cycle (this runs none): a batch's key
                self.scheduler.advance(now_s, inclusive)
            nxt = self.scheduler.next_cycle_s
            if nxt is not None and nxt <= now_s:  # a cycle is due: the shared reports first
                for drain in self._drains:
                    self._ingest_shared(nxt, drain(now_s))
        if self._shared_input is not None:
            self._play_shared(now_s, inclusive)
        for res in self.scheduler.advance(now_s, inclusive):
            self._cycled(res)

    def _cycled(self, res: CycleResult) -> None:
        self._last = res
        self._publish(self.monitor.view(res))

    def _ingest_shared(self, cycle_s: float, reports: Sequence[Report]) -> None:
        for report in reports:
            self.monitor.ingest(report)
        if reports and self.shared_record is not None:
            self.shared_record(SharedBatch(cycle_s, self.taken, tuple(reports)))

    def _play_shared(self, now_s: float, inclusive: bool) -> None:
        """Ingest the recorded batches due by ``now_s``, each just before the cycle it was recorded
        before: the cycles before it are run first (one ``_advance`` may run several cycles), and
        one recorded among packets stamped at its very cycle waits for the packets taken before it."""
        while self._shared_input is not None:
            batch = self._shared_next
            if batch is None:
                batch = self._shared_next = self._shared_input()
                if batch is None:
                    self._shared_input = None  # played to the end
                    return
            nxt, c = self.scheduler.next_cycle_s, batch.cycle_s
            if c > now_s:
                return  # not yet: its cycle is not due
            if nxt is None or c >= nxt:
                # The cycles before it (a scheduler not started yet starts with it; half a cycle before it,
                # so that the grid index is exact whatever the rounding of c / cycle_s).
                for res in self.scheduler.advance(c - self.scheduler.cycle_s / 2):
                    self._cycled(res)
                if self.taken < batch.packets and c == now_s and not inclusive:
                    return  # the live run took it after packets stamped at its cycle, still to come
            else:
                self.counters.problem("shared_playback_late", f"shared input {batch.where}: recorded before the cycle "
                                      f"at {c!r}, but the replay is at the cycle at {nxt!r}: ingested now")
            self._shared_next = None
            nxt = self.scheduler.next_cycle_s
            self._ingest_shared(c if nxt is None else nxt, batch.reports)

    def _shared_unplayed(self) -> None:
        """At the end: recorded batches never due (the sidecar is not this log's) are counted."""
        batch, self._shared_next = self._shared_next, None
        if batch is None and self._shared_input is not None:
            batch = self._shared_input()
        if batch is not None:
            self.counters.problem("shared_playback_unplayed", f"shared input {batch.where}: recorded before the "
                                  f"cycle at {batch.cycle_s!r}, after the log's end: never ingested")
            while self._shared_input is not None and self._shared_input() is not None:
                self.counters.count("shared_playback_unplayed")
        self._shared_input = None

    def _publish(self, view: CycleView) -> None:
        for consumer in self.consumers:
            consumer.on_cycle(view)


def replay(path: str | Path, config: Config, counters: Counters, consumers: Sequence[EventConsumer], *,
           speed: float | None = None, record: str | Path | None = None,
           handler: ConfirmedConflictHandler | None = None,
           stop: threading.Event | None = None, reopen: threading.Event | None = None,
           shared: str | Path | None = None, array_decode: bool = True) -> dict[str, Any]:
    """Replay a tlog; ``speed`` None = as fast as possible, else x``speed`` real time.

    As fast as possible, the hot records (GLOBAL_POSITION_INT, ADSB_VEHICLE) are framed,
    checked, decoded and ingested in blocks (:meth:`TlogReader.blocks`,
    :meth:`Pipeline.step_block`): the same events, counters and record as one record at a time,
    which ``array_decode=False`` asks for (and paced replay, and shared input, always use).

    ``shared``: the shared input recorded beside the log (``X.tlog.shared.jsonl``,
    :mod:`adapters.shared_record`) to play back, each batch before the cycle it was taken before
    live.  With a ``record`` and shared input (played back, or drained from a consumer), the
    record gets its sidecar too.

    A log whose clock starts again (the reader's ``segment`` moves on: two logs concatenated
    out of order) is replayed segment by segment, each on its own clock with a fresh core
    (:meth:`Pipeline.new_segment`), so each gives the events it gives alone.  ``reopen``
    set (SIGHUP): the ``record`` is re-opened (:func:`~adapters.recording.reopen_record`).
    """
    clock = ManualClock(float("-inf"))
    want = None if record is not None else Translator.WANTED_IDS
    wall0: float | None = None
    log0 = 0.0
    segment = 0
    with contextlib.ExitStack() as stack:
        reader = stack.enter_context(TlogReader(path, counters, want_ids=want))
        writer = stack.enter_context(TlogWriter(record)) if record is not None else None
        source = stack.enter_context(SharedReader(shared, counters)) if shared is not None else None
        sidecar = _shared_writer(stack, record, consumers, counters, playback=source is not None)
        pipe = stack.enter_context(Pipeline(config, counters, consumers, handler,
                                            recorder=None if writer is None else writer.write,
                                            raw_recorder=None if writer is None else writer.write_raw,
                                            shared_record=None if sidecar is None else sidecar.write_batch,
                                            shared_input=None if source is None else source.next_batch))
        # As fast as possible, the hot records come in blocks (the array decode: adapters/tlog_kernel.py)
        blocks = array_decode and speed is None and pipe.takes_blocks
        decoder = PacketDecoder()
        records = reader.blocks(Translator.HOT_IDS, (GCS_SYSID, GCS_COMPID)) if blocks else reader
        for rec in records:
            if stop is not None and stop.is_set():
                break
            if reopen is not None and reopen.is_set():
                reopen.clear()
                reopen_record(writer)
                if sidecar is not None:
                    reopen_record(sidecar)
            if rec.segment != segment:
                first_s = int(rec.time_us[0]) / 1e6 if isinstance(rec, RecordBlock) else rec.time_s
                _log.info("log %s: its clock starts again at %.6f (segment %d, after %.6f): ending the segment, "
                          "replaying the next on its own clock", path, first_s, rec.segment, clock.now_s())
                pipe.new_segment(clock.now_s())
                segment, clock, wall0 = rec.segment, ManualClock(float("-inf")), None
            if isinstance(rec, RecordBlock):  # never gcs's own packets, never paced: the whole block at once
                clock.set(int(rec.time_us[-1]) / 1e6)
                pipe.step_block(rec, decoder)
                if writer is not None:
                    writer.tick()
                continue
            if (rec.sysid, rec.compid) != (GCS_SYSID, GCS_COMPID):
                clock.set(rec.time_s)  # the log clock never runs backwards; gcs's own packets do not move it
            now = clock.now_s()
            if speed is not None and math.isfinite(now):
                if wall0 is None:
                    wall0, log0 = time.monotonic(), now
                delay = wall0 + (now - log0) / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if (rec.sysid, rec.compid) == (GCS_SYSID, GCS_COMPID):
                pipe.step(None, rec)  # what gcs itself sent (a recorded live session): kept, never a clock tick
            else:
                pipe.step(now, rec)
            if writer is not None:
                writer.tick()
            if sidecar is not None:
                sidecar.tick()
        return pipe.finish(clock.now_s())


def _shared_writer(stack: contextlib.ExitStack, record: str | Path | None, consumers: Sequence[EventConsumer],
                   counters: Counters, playback: bool = False) -> SharedWriter | None:
    """The record's sidecar (``X.tlog.shared.jsonl``), if there is a record and shared input."""
    if record is None or not (playback or any(isinstance(c, SharedSource) for c in consumers)):
        return None
    return stack.enter_context(SharedWriter(sidecar_path(record), counters))


def run_live(urls: Sequence[str], config: Config, counters: Counters, consumers: Sequence[EventConsumer], *,
             record: str | Path | None = None, duration_s: float | None = None,
             handler: ConfirmedConflictHandler | None = None,
             stop: threading.Event | None = None, link_kwargs: dict[str, Any] | None = None,
             time_scale: float = 1.0, reopen: threading.Event | None = None) -> dict[str, Any]:
    """Run on live links until ``stop`` is set (or ``duration_s`` of wall time has passed).

    ``time_scale``: the daemon's clock runs that many times faster than the wall (to follow
    a simulator run at N x real time).  With ``resolution.command`` and a fleet, the
    command uplinks (ArduPilot on these links; PX4 through MAVSDK on
    ``fleet.px4_connections``) are consumers of the pipeline, so they get every cycle's
    orders and hand the vehicles back when it stops.

    The ``record``: a :class:`~adapters.recording.Recorder` records every packet when it is
    received (on its link's thread) or sent, in one order on a clock that never goes back,
    and hands the received ones to the loop in that order at those times, so a replay of
    the record makes the live run's decisions.  It is flushed at least every second (the
    loop wakes at least every 0.5 s); ``reopen`` set (SIGHUP) re-opens it for log rotation.
    """
    clock: WallClock | ScaledClock = WallClock() if time_scale == 1.0 else ScaledClock(time_scale)
    stop = stop or threading.Event()
    end_s = None if duration_s is None else clock.now_s() + duration_s
    with contextlib.ExitStack() as stack:
        # The writer closes last: what the uplinks send as they hand the vehicles back is in the record.
        writer = stack.enter_context(TlogWriter(record)) if record is not None else None
        sidecar = _shared_writer(stack, record, consumers, counters)  # the other stations' reports
        recorder = Recorder(writer, counters, max_queued=MAX_QUEUED)
        lk = config.links
        # the hot messages come undecoded from the links, and are decoded here in blocks (_LiveFeed)
        kwargs: dict[str, Any] = {"raw_ids": Translator.HOT_IDS,
                                  "limits_for": frozenset(config.fleet.sysids), "peer_timeout_s": lk.peer_timeout_s,
                                  "max_peers": lk.max_peers, "max_vehicles": lk.max_vehicles,
                                  "stream_requests_max": lk.stream_requests_max,
                                  "max_requests_per_s": lk.max_requests_per_s, **(link_kwargs or {})}
        if config.fleet.signing_key_file:
            kwargs["signing_key"] = load_signing_key(config.fleet.signing_key_file)
            _log.info("signing every packet sent (key from %s)", config.fleet.signing_key_file)
        # The links only wake the loop: the packets come from the recorder, in the record's order.
        links = LinkSet(list(urls), clock, counters, on_sent=recorder.sent, wake_only=True, **kwargs)
        links.add_batch_listener(recorder.received_batch)  # before the links start: every packet recorded at receipt
        stack.enter_context(links)
        for consumer in consumers:
            if isinstance(consumer, LinksAware):
                consumer.use_links(lambda: link_status(links))
        uplinks = list(_uplinks(config, links, clock, counters, recorder))
        if uplinks and config.resolution.lead_s < config.resolution.deadline_s * time_scale:
            _log.warning("resolution.lead_s (%g s) is shorter than a solve may take (deadline_s %g s x time scale "
                         "%g): plans may start before their setpoints reach the vehicles", config.resolution.lead_s,
                         config.resolution.deadline_s, time_scale)
        # Entered after the links, so consumers stop while the links are still open.
        pipe = stack.enter_context(Pipeline(config, counters, [*consumers, *uplinks], handler,
                                            solve_clock=time.perf_counter,
                                            shared_record=None if sidecar is None else sidecar.write_batch))
        feed = _LiveFeed(pipe, counters)
        rate = _PacketRate(LIVE_BUSY_PER_S)
        last_take_s = time.monotonic()
        _log.info("listening on %s", ", ".join(urls))
        while not stop.is_set():
            now = clock.now_s()
            if end_s is not None and now >= end_s:
                break
            if reopen is not None and reopen.is_set():
                reopen.clear()
                recorder.reopen()
                if sidecar is not None:
                    reopen_record(sidecar)
            recorder.tick()
            if sidecar is not None:
                sidecar.tick()
            nxt = pipe.scheduler.next_cycle_s
            wait = 0.5 if nxt is None else min(0.5, max(0.0, nxt - now))
            woken = links.wait(wait)
            if woken and rate.busy and recorder.waiting < _LIVE_BLOCK_MIN:
                # A busy airspace's trickle: let it gather a moment (never past a cycle due), so that its
                # packets are taken in blocks, not a few at a time.  A quiet link (a fleet) never waits.
                settle = min(LIVE_TAKE_EVERY_S - (time.monotonic() - last_take_s), wait / time_scale)
                if settle > 0.0:
                    stop.wait(settle)
            # A backlog (after a long cycle) is taken first, each packet at its own time: a cycle then
            # sees every report stamped before it, as in replay.  The clock moves the cycles on only
            # once no packet came, and the recorder stamps every later packet after them.
            tick_s = None if woken else tlog_time(clock.now_s() - LIVE_GRACE_S * time_scale)
            last_take_s = time.monotonic()
            taken = recorder.take() if tick_s is None else recorder.advance(tick_s)
            rate.taken(len(taken), last_take_s)
            feed.step(taken)
            if tick_s is not None:
                pipe.step(tick_s, None)
        feed.step(recorder.take_last())  # what was recorded before the stop is processed, as a replay will
        # (and what comes after is not recorded: the record ends with the run's input)
        if recorder.clamped:
            _log.info("record: %d packets stamped a little later than their own time, to keep the record "
                      "in order (and the run saw them at that time)", recorder.clamped)
        summary = pipe.finish()
    if recorder.after_close:  # the links have stopped
        _log.info("record: %d packets received while the run stopped, after the loop's last; not recorded",
                  recorder.after_close)
    return summary


class _PacketRate:
    """Whether the links bring at least ``busy_per_s`` packets a second (over the last whole second or more)."""

    def __init__(self, busy_per_s: float) -> None:
        self._busy_per_s = busy_per_s
        self._since_s: float | None = None
        self._count = 0
        self.busy = False

    def taken(self, n: int, now_s: float) -> None:
        if self._since_s is None:
            self._since_s = now_s
        self._count += n
        elapsed = now_s - self._since_s
        if elapsed >= 1.0:
            self.busy = self._count >= self._busy_per_s * elapsed
            self._since_s, self._count = now_s, 0


class _LiveFeed:
    """Hands the live packets, in the record's order, to the pipeline.  The links deliver the hot
    messages undecoded (``raw_ids``): a run of at least ``_LIVE_BLOCK_MIN`` of them is made into
    blocks by the tlog reader's compiled walk, over the bytes the record holds
    (:class:`~adapters.tlog.PacketBlocks`), and each block goes through :meth:`Pipeline.step_block`:
    decoded, translated and ingested as arrays, as a replay of the record does.  Shorter runs, and
    the packets the walk does not take, are decoded one by one and go through :meth:`Pipeline.step`."""

    def __init__(self, pipe: Pipeline, counters: Counters) -> None:
        self._pipe = pipe
        self._counters = counters
        self._decoder = PacketDecoder()
        self._blocks = PacketBlocks(Translator.HOT_IDS, (GCS_SYSID, GCS_COMPID))

    def step(self, packets: Sequence[LinkPacket]) -> None:
        pipe = self._pipe
        i, n = 0, len(packets)
        while i < n:
            if packets[i].msg is not None:
                pipe.step(packets[i].time_s, packets[i])
                i += 1
                continue
            j = i + 1
            while j < n and packets[j].msg is None:
                j += 1
            run = packets[i:j]
            if j - i < _LIVE_BLOCK_MIN or not pipe.takes_blocks:
                for pkt in run:
                    self._one(pkt)
            else:
                for block in self._blocks.blocks([round(p.time_s * 1e6) for p in run], [p.packet for p in run]):
                    if isinstance(block, int):
                        self._one(run[block])
                    else:
                        pipe.step_block(block, self._decoder)
            i = j

    def _one(self, pkt: LinkPacket) -> None:
        raw = pkt.packet
        try:
            msg = self._decoder.decode(raw, raw[7] | raw[8] << 8 | raw[9] << 16)  # a raw packet is MAVLink 2
        except Exception as exc:  # untrusted bytes (its CRC checked out)
            self._counters.problem("bad_crc", f"{pkt.link}: bad MAVLink packet: {exc}")
            return
        self._pipe.step(pkt.time_s, dataclasses.replace(pkt, msg=msg))


@runtime_checkable
class LinksAware(Protocol):
    """A consumer that reports the links' state (the Zenoh publisher's health sample)."""

    def use_links(self, status: Callable[[], dict[str, Any]]) -> None: ...


def link_status(links: LinkSet) -> dict[str, Any]:
    """Each link's state, by name: its URL, whether a packet sent now would reach a peer, the
    messages received and sent, and the sysids heard heartbeating as an autopilot there."""
    return {link.name: {"url": link.url, "connected": link.connected, "packets_in": link.received,
                        "packets_out": link.sent, "vehicles": sorted(link.vehicles)} for link in links.links}


class UplinkConsumer(Consumer):
    """A command uplink as a pipeline consumer: each cycle's orders go to it; stopping it hands back."""

    def __init__(self, uplink: Any) -> None:
        self.uplink = uplink

    def start(self) -> None:
        self.uplink.start()

    def stop(self) -> None:
        self.uplink.stop()

    def on_cycle(self, view: CycleView) -> None:
        if view.orders is not None:
            self.uplink.apply(view.orders)


def _uplinks(config: Config, links: LinkSet, clock: Any, counters: Counters,
             recorder: Recorder) -> list[UplinkConsumer]:
    if not (config.resolution.command and config.resolution.enabled and config.fleet.sysids):
        return []
    out = [UplinkConsumer(ArduPilotUplink(links, config.fleet.sysids, clock, counters,
                                          rate_hz=config.fleet.command_rate_hz))]
    if config.fleet.px4_connections:
        from adapters.uplink_px4 import Px4Uplink

        out.append(UplinkConsumer(Px4Uplink(config.fleet.sysids, list(config.fleet.px4_connections), clock,
                                            command_rate_hz=config.fleet.command_rate_hz, counters=counters,
                                            takeover_modes=config.fleet.takeover_modes_px4,
                                            on_ack=lambda frame: recorder.injected(frame, "mavsdk", clock.now_s()))))
    return out
