"""A recorded closed-loop session, replayed, makes the same detections, plans and decisions, and sends nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.closed_loop_harness import ROOT, TABLE1, TABLE1_CONFIG, closed_loop

pytestmark = pytest.mark.slow


def test_a_recorded_session_replays_to_the_same_decisions(tmp_path: Path) -> None:
    record = tmp_path / "session.tlog"
    run = closed_loop(tmp_path, TABLE1.read_text(), args=("--record", str(record)))
    assert run.returncode == 0, run.stderr[-3000:]
    live = [e for e in run.events if e["event"] != "summary"]
    assert {"plan", "command", "ack", "release"} <= {e["event"] for e in live}
    deadline_cut = [p for p in run.of("plan") if p["stop_reason"] == "deadline"]
    res = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", str(record), "--config", str(TABLE1_CONFIG),
                          "--json"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    replayed = [json.loads(line) for line in res.stdout.splitlines()]
    replayed = [e for e in replayed if e["event"] != "summary"]
    if deadline_cut:
        # A live solve cut short by its wall-clock deadline is not reproducible (replay solves without one):
        # everything before it must still be identical, and there must be something before it.
        cut = live.index(deadline_cut[0])
        assert any(e["event"] == "plan" for e in live[:cut]), "the very first plan hit its deadline"
        live, replayed = live[:cut], replayed[:cut]
    assert replayed == live
