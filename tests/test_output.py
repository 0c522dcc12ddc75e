"""What a person reads: event lines, the live table; what a machine reads: JSON lines."""

from __future__ import annotations

import io
import json

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.output import HumanSink, JsonLinesSink
from adapters.runner import replay
from gcs.config import load_config
from gcs.counters import Counters


def test_human_lines_and_live_table() -> None:
    cfg = load_config(SEED4_CONFIG.read_text())
    out = io.StringIO()
    sink = HumanSink(out, live_table=True, redraw_s=0.0)
    replay(SEED4_TLOG, cfg, Counters(), [sink])
    text = out.getvalue()
    frames = text.split("\x1b[H\x1b[2J")
    assert len(frames) > 100  # redrawn every cycle with redraw_s = 0
    busy = next(f for f in frames if "CONFIRMED" in f and "sys:1 / sys:2" in f)
    assert "tracks 4" in busy and "*sys:1" in busy  # tracks in conflict are starred and listed first
    assert "Recent events:" in busy
    assert "summary:" in frames[-1]


def test_quiet_tracks_hides_track_lines_only() -> None:
    cfg = load_config(SEED4_CONFIG.read_text())
    out = io.StringIO()
    replay(SEED4_TLOG, cfg, Counters(), [HumanSink(out, live_table=False, quiet_tracks=True)])
    text = out.getvalue()
    assert "track new" not in text and "CONFIRMED" in text and "cleared" in text


def test_json_lines_are_one_object_each() -> None:
    cfg = load_config(SEED4_CONFIG.read_text())
    out = io.StringIO()
    replay(SEED4_TLOG, cfg, Counters(), [JsonLinesSink(out)])
    lines = out.getvalue().splitlines()
    events = [json.loads(line) for line in lines]
    assert len(events) == len(lines) and events[-1]["event"] == "summary"
    conflict = next(e for e in events if e["event"] == "conflict")
    assert set(conflict) == {"event", "time", "a", "b", "t_in_s", "t_out_s", "t_cpa_s", "d_cpa_m", "confirmed"}
    assert conflict["a"] < conflict["b"]


def _crowd(n: int, t: float) -> tuple[object, object]:
    """A monitor with ``n`` ADS-B tracks converging on one point from a ring (every pair in conflict), one cycle."""
    import math

    from gcs.model import PositionReport, Source
    from gcs.monitor import Monitor

    cfg = load_config("[station]\nlat_deg = 47.0\nlon_deg = 8.0\nalt_m = 400.0\n[detection]\n"
                      "horizontal_separation_m = 500.0\nlookahead_s = 120.0\nconfirm_cycles = 1\n")
    m = Monitor(cfg, Counters())
    for k in range(n):
        bearing = 2 * math.pi * k / n  # counter-clockwise from east
        d_m, v_mps = 3000.0 + 37.0 * k, 30.0  # entries spread in time: ring k enters its conflicts later
        lat = 47.0 + d_m * math.sin(bearing) / 111_195.0
        lon = 8.0 + d_m * math.cos(bearing) / (111_195.0 * math.cos(math.radians(47.0)))
        m.ingest(PositionReport(f"icao:{k + 1:06X}", t, lat, lon, 900.0, -v_mps * math.sin(bearing),
                                -v_mps * math.cos(bearing), 0.0, Source.ADSB))
    return m, m.cycle(t + 0.5)


def test_a_busy_cycle_prints_its_most_urgent_conflicts_and_counts_the_rest() -> None:
    m, result = _crowd(16, 1_760_000_000.0)
    conflicts = [e for e in result.events if e.to_dict()["event"] == "conflict"]  # type: ignore[attr-defined]
    n = len(conflicts)
    assert n > 100  # nearly every pair of the ring
    out = io.StringIO()
    sink = HumanSink(out, live_table=False, max_conflict_lines=10)
    sink.on_cycle(m.view(result))  # type: ignore[attr-defined]
    lines = out.getvalue().splitlines()
    assert sum("track new" in line for line in lines) == 16  # everything else is printed as it is
    shown = [line for line in lines if "CONFIRMED" in line]
    assert len(shown) == 10
    soonest = sorted(conflicts, key=lambda e: (e.t_in_s, e.d_cpa_m, e.a, e.b))[:10]
    assert [f"{e.a:>12} / {e.b:<12}" in line for e, line in zip(soonest, shown, strict=True)] == [True] * 10
    assert lines[-1].endswith(f"... {n - 10} more conflict lines this cycle (of 0 new, {n} confirmed, 0 cleared; "
                              "all in --json)")
    every = io.StringIO()
    JsonLinesSink(every).on_cycle(m.view(result))  # type: ignore[attr-defined]
    assert every.getvalue().count('"event": "conflict"') == n  # --json stays complete


def test_the_live_table_lists_the_soonest_conflicts_and_counts_the_rest() -> None:
    m, result = _crowd(12, 1_760_000_000.0)
    view = m.view(result)  # type: ignore[attr-defined]
    text = HumanSink(io.StringIO(), live_table=True).table(view, max_rows=5)
    n = len(view.conflicts)
    assert n > 50 and f"conflicts {n} (confirmed {n})" in text and f"... {n - 5} more" in text
    rows = text.split("conflict (soonest first)")[1].splitlines()[1:6]
    want = view.conflicts.most_urgent(5)
    assert [r.split()[0] for r in rows] == [c.a for c in want]
    assert [c.last.t_in_s for c in want] == sorted(c.last.t_in_s for c in want)
    assert want[0].last.t_in_s == min(c.last.t_in_s for c in view.active)
