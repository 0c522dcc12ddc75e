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
