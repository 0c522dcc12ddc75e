"""Where events go: consumers of the cycle views, JSON lines on stdout, or a table a person reads.

Every consumer implements :class:`EventConsumer`: one event method, ``on_cycle(view)``,
called with each cycle's read-only :class:`~gcs.view.CycleView` (never the monitor), and
the start/stop lifecycle of a context manager, so that :class:`adapters.runner.Pipeline`
can hold them all in one :class:`contextlib.ExitStack`.  The run's summary arrives as a
:class:`~gcs.events.SummaryEvent` in the run's last view.  :class:`Consumer` supplies the
lifecycle boilerplate (start and stop do nothing).
"""

from __future__ import annotations

import json
import math
import sys
import time
from abc import ABC, abstractmethod
from types import TracebackType
from typing import Any, Protocol, Self, TextIO

from gcs.events import SummaryEvent, json_line
from gcs.view import CycleView


class EventConsumer(Protocol):
    """Receives every cycle's view; started before the first, stopped after the last (the summary)."""

    def on_cycle(self, view: CycleView) -> None: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


class Consumer(ABC):
    """Base of a consumer: ``with consumer:`` starts and stops it; override what it needs."""

    def start(self) -> None:
        """Acquire what the consumer needs (a socket, a thread); the default does nothing."""
        return None

    def stop(self) -> None:
        """Release it; called once, also when the run fails.  The default does nothing."""
        return None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    @abstractmethod
    def on_cycle(self, view: CycleView) -> None: ...


class JsonLinesSink(Consumer):
    """One JSON object per line, flushed per cycle so a consumer sees alerts at once."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout

    def on_cycle(self, view: CycleView) -> None:
        if not view.events:
            return
        self.out.write("".join([json_line(ev) + "\n" for ev in view.events]))
        self.out.flush()


def _fmt_time(t_s: float) -> str:
    return time.strftime("%H:%M:%S", time.gmtime(t_s)) + f".{int((t_s % 1) * 10)}Z"


def _describe(ev: dict[str, Any]) -> str:
    kind = ev["event"]
    when = _fmt_time(ev["time"])
    if kind == "conflict":
        state = "CONFIRMED" if ev["confirmed"] else "conflict "
        return (f"{when}  {state} {ev['a']:>12} / {ev['b']:<12} in {ev['t_in_s']:6.1f} s "
                f"(until {ev['t_out_s']:6.1f} s), CPA {ev['d_cpa_m']:8.1f} m at {ev['t_cpa_s']:6.1f} s")
    if kind == "conflict_cleared":
        return f"{when}  cleared   {ev['a']:>12} / {ev['b']:<12} ({ev['reason']})"
    if kind == "plan":
        why = f" ({ev['reason']})" if ev.get("reason") else ""
        head = (f"{when}  PLAN      {', '.join(ev['cluster'])}{why}: "
                f"{'conflict-free' if ev['feasible'] else 'NOT CONFLICT-FREE (best effort)'}, "
                f"total delay {ev['total_delay_m']:.0f} m, min separation {ev['min_separation_m'] or 0:.0f} m, "
                f"{ev['algorithm']} x{ev['iterations_run']}"
                + (f"; keeping clear of {', '.join(ev['intruders'])}" if ev["intruders"] else ""))
        legs = [f"{'':14}{u['id']:>12}: " + " ".join(f"{c:03.0f}/{v:g}" for c, v in
                                                      zip(u["course_deg"], u["speed_mps"], strict=True))
                for u in ev["uavs"]]
        return "\n".join([head, f"{'':14}{'course/speed per ' + str(ev['step_s']) + ' s step':>12}", *legs])
    if kind == "command":
        if ev["action"] == "takeover":
            return f"{when}  TAKEOVER  {ev['vehicle']:>12} -> {ev['mode']} (hand back in {ev['restore_mode']})"
        if ev["action"] == "setpoint":
            return (f"{when}  command   {ev['vehicle']:>12} step {ev['step']:>2}: course {ev['course_deg']:05.1f} "
                    f"speed {ev['speed_mps']:g} m/s")
        return f"{when}  HOLD      {ev['vehicle']:>12}"
    if kind == "ack":
        return f"{when}  ack       {ev['vehicle']:>12} {ev['command'].removeprefix('MAV_CMD_')}: {ev['result']}"
    if kind == "release":
        return f"{when}  RELEASE   {ev['vehicle']:>12} -> {ev['mode']} ({ev['reason']})"
    if kind == "alarm":
        return f"{when}  !! ALARM  {ev['vehicle'] or '':>12} {ev['reason']}: {ev['detail']}"
    if kind == "conflicts_more":  # the human lines' own summary of a cycle's conflict lines (not an event)
        return (f"{when}  ... {ev['more']} more conflict lines this cycle (of {ev['new']} new, "
                f"{ev['confirmed']} confirmed, {ev['cleared']} cleared; all in --json)")
    if kind in ("track_new", "track_lost"):
        return f"{when}  {kind.replace('_', ' '):<9} {ev['track']}"
    return f"{when}  {kind} " + json.dumps({k: v for k, v in ev.items() if k not in ('event', 'time')})


class HumanSink(Consumer):
    """Event lines as they happen; on a terminal, also a live table redrawn once a second.

    ``quiet_tracks`` hides track appear/lose lines (a busy airspace has hundreds).  A cycle
    prints at most ``max_conflict_lines`` conflict lines, the soonest first, and counts the rest.
    """

    def __init__(self, out: TextIO | None = None, live_table: bool | None = None,
                 quiet_tracks: bool = False, redraw_s: float = 1.0, max_conflict_lines: int = 40) -> None:
        self.max_conflict_lines = max_conflict_lines
        self.out = out or sys.stdout
        self.live = self.out.isatty() if live_table is None else live_table
        self.quiet_tracks = quiet_tracks
        self.redraw_s = redraw_s
        self._last_draw = -math.inf
        self._recent: list[str] = []

    def on_cycle(self, view: CycleView) -> None:
        summary = view.summary
        events = [ev for ev in view.events if not isinstance(ev, SummaryEvent)]
        if events or summary is None:
            self._lines(view, events)
        if summary is not None:
            self._summary(summary)

    def _lines(self, view: CycleView, events: list[Any]) -> None:
        lines = [_describe(d) for d in self._shown(events)]
        if not self.live:
            for line in lines:
                self.out.write(line + "\n")
            if lines:
                self.out.flush()
            return
        self._recent = (self._recent + lines)[-12:]
        now = time.monotonic()
        if now - self._last_draw >= self.redraw_s:
            self._last_draw = now
            self.out.write("\x1b[H\x1b[2J" + self.table(view) + "\n\nRecent events:\n"
                           + "\n".join(self._recent) + "\n")
            self.out.flush()

    def _shown(self, events: list[Any]) -> list[dict[str, Any]]:
        """The events' lines to print, in order; past ``max_conflict_lines`` conflict lines in a cycle,
        only the most urgent (soonest entry) of them, then one line that counts the rest (``--json``
        has them all)."""
        dicts = [d for d in (ev.to_dict() for ev in events)
                 if not (self.quiet_tracks and d["event"].startswith("track_"))]
        pairs = [d for d in dicts if d["event"] in ("conflict", "conflict_cleared")]
        if len(pairs) <= self.max_conflict_lines:
            return dicts
        shown = sorted((d for d in pairs if d["event"] == "conflict"),
                       key=lambda d: (d["t_in_s"], d["d_cpa_m"], d["a"], d["b"]))[:self.max_conflict_lines]
        kinds = {"new": 0, "confirmed": 0, "cleared": 0}
        for d in pairs:
            kinds["cleared" if d["event"] == "conflict_cleared" else "confirmed" if d["confirmed"] else "new"] += 1
        more = {"event": "conflicts_more", "time": pairs[0]["time"], "more": len(pairs) - len(shown), **kinds}
        at = dicts.index(pairs[0])  # where the cycle's conflict lines began
        others = [d for d in dicts if d["event"] not in ("conflict", "conflict_cleared")]
        return [*others[:at], *shown, more, *others[at:]]

    def table(self, view: CycleView, max_rows: int = 25) -> str:
        snap = view.snapshot
        table = view.conflicts
        rows = [f"gcs  {_fmt_time(view.time_s)}  tracks {len(snap.ids)}  conflicts {len(table)} "
                f"(confirmed {table.confirmed_count})", "",
                f"{'track':<14}{'callsign':<10}{'east km':>9}{'north km':>10}{'alt m':>8}"
                f"{'gs m/s':>8}{'crs deg':>8}{'vs m/s':>7}{'age s':>6}"]
        in_conflict = set(table.lo) | set(table.hi)
        order = sorted(range(len(snap.ids)), key=lambda k: (snap.ids[k] not in in_conflict, snap.ids[k]))
        for k in order[:max_rows]:
            tid = snap.ids[k]
            ve, vn = snap.vel_mps[k]
            crs = math.degrees(math.atan2(ve, vn)) % 360.0  # course, clockwise from north
            info = view.tracks[tid]
            mark = "*" if tid in in_conflict else " "
            rows.append(f"{mark}{tid:<13}{(info.callsign or ''):<10}{snap.pos_m[k, 0] / 1e3:9.2f}"
                        f"{snap.pos_m[k, 1] / 1e3:10.2f}{snap.alt_m[k]:8.0f}{math.hypot(ve, vn):8.1f}"
                        f"{crs:8.0f}{snap.vs_mps[k]:7.1f}{snap.age_s[k]:6.1f}")
        if len(order) > max_rows:
            rows.append(f"  ... {len(order) - max_rows} more")
        rows += ["", f"{'conflict (soonest first)':<30}{'state':<11}{'t_in s':>8}{'t_out s':>8}{'t_cpa s':>8}"
                 f"{'d_cpa m':>9}"]
        for c in table.most_urgent(max_rows):
            p = c.last
            rows.append(f"{c.a + ' / ' + c.b:<30}{'CONFIRMED' if c.confirmed else 'new':<11}"
                        f"{p.t_in_s:8.1f}{p.t_out_s:8.1f}{p.t_cpa_s:8.1f}{p.d_cpa_m:9.1f}")
        if len(table) > max_rows:
            rows.append(f"  ... {len(table) - max_rows} more")
        frame = view.origin
        if frame is not None:
            rows.append(f"\norigin {frame.lat_deg:.6f}, {frame.lon_deg:.6f}, {frame.alt_m:.1f} m")
        return "\n".join(rows)

    def _summary(self, summary: SummaryEvent) -> None:
        fields = {k: v for k, v in summary.to_dict().items() if k != "event"}
        self.out.write("\n" + ("-" * 60) + "\nsummary: " + ", ".join(
            f"{k} {v}" for k, v in fields.items() if not isinstance(v, dict)) + "\n")
        counters = fields.get("counters", {})
        if counters:
            self.out.write("input counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()) + "\n")
        self.out.flush()
