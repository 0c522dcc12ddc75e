"""Replay of the canned tlogs and of fresh random encounters, judged against ground truth.

The canned logs' events are also kept as golden outputs (``<name>.events.jsonl`` next to each tlog:
``adapters/demo/`` for seed4, the demo's bundled data, ``sitl_fixtures/logs/`` for the others);
regenerate them with ``GCS_UPDATE_GOLDEN=1 python -m pytest tests/test_replay.py`` after an
intended change, and review the diff.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.mav import mavutil
from adapters.output import JsonLinesSink
from adapters.runner import replay
from gcs.config import Config, load_config
from gcs.counters import Counters
from sitl_fixtures.make_logs import CANNED
from sitl_fixtures.score import score

LOG = {c.name: c for c in CANNED}


def run_replay(log: Path, config: Config, **kw: Any) -> tuple[list[dict[str, Any]], Counters]:
    out = io.StringIO()
    counters = Counters()
    replay(log, config, counters, [JsonLinesSink(out)], **kw)
    return [json.loads(line) for line in out.getvalue().splitlines()], counters


def canned_config(name: str) -> Config:
    return load_config(LOG[name].config_path.read_text())


def strip_summary(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] != "summary"]


PLAN_GOLDEN_KEYS = ("event", "time", "cluster", "intruders", "trigger", "step_s", "algorithm", "feasible")


def golden_form(e: dict[str, Any]) -> dict[str, Any]:
    """What the golden file pins: every detection event whole; of a plan, when and for whom it was made
    and that it was conflict-free.  The plan's manoeuvres belong to the resolver, whose own tests and
    benchmark judge them; that a replay reproduces them exactly is checked by the determinism tests."""
    return {k: e[k] for k in PLAN_GOLDEN_KEYS} if e["event"] == "plan" else e


@pytest.mark.parametrize("name", ["seed4", "busy"])
def test_canned_log_matches_truth_and_golden(name: str) -> None:
    events, _ = run_replay(LOG[name].tlog_path, canned_config(name))
    truth = json.loads(LOG[name].truth_path.read_text())
    s = score(events, truth)
    assert s.ok, s.summary()
    assert s.reported == s.true_conflicts > 0
    assert any(e["event"] == "conflict" and e["confirmed"] for e in events)
    golden = LOG[name].events_path
    body = [golden_form(e) for e in strip_summary(events)]
    if os.environ.get("GCS_UPDATE_GOLDEN"):
        golden.write_text("".join(json.dumps(e) + "\n" for e in body))
    expected = [json.loads(line) for line in golden.read_text().splitlines()]
    assert body == expected


def test_seed_scenario_alerts_every_pair_of_table1() -> None:
    events, _ = run_replay(SEED4_TLOG, canned_config("seed4"))
    confirmed = {(e["a"], e["b"]) for e in events if e["event"] == "conflict" and e["confirmed"]}
    # Table 1: all four converge on the centre of the 18 km square; every pair comes within 1 km.
    assert confirmed == {(f"sys:{i}", f"sys:{j}") for i in range(1, 5) for j in range(i + 1, 5)}
    cleared = {(e["a"], e["b"]) for e in events if e["event"] == "conflict_cleared"}
    assert cleared == confirmed


@pytest.mark.parametrize("seed", [101, 202, 303])
def test_random_encounters_every_conflict_no_false_alarm(tmp_path: Path, seed: int) -> None:
    log, truth_path, cfg = tmp_path / "enc.tlog", tmp_path / "enc.json", tmp_path / "enc.toml"
    subprocess.run([sys.executable, "-m", "sitl_fixtures.encounters", "--seed", str(seed), "--out", str(log),
                    "--truth", str(truth_path), "--config-out", str(cfg)], check=True, capture_output=True)
    truth = json.loads(truth_path.read_text())
    events, _ = run_replay(log, load_config(cfg.read_text()))
    s = score(events, truth, tolerance_s=0.3)
    assert s.ok, s.summary() + "\n" + json.dumps(s.missed + s.late_or_wrong + s.false_alarms[:5], indent=1)
    assert s.true_conflicts > 0


def test_events_do_not_depend_on_replay_speed() -> None:
    cfg = canned_config("seed4")
    fast, _ = run_replay(SEED4_TLOG, cfg)
    paced, _ = run_replay(SEED4_TLOG, cfg, speed=3000.0)
    assert strip_summary(fast) == strip_summary(paced)


def test_rerecorded_log_replays_identically_and_pymavlink_reads_it(tmp_path: Path) -> None:
    cfg = canned_config("seed4")
    out = tmp_path / "again.tlog"
    first, _ = run_replay(SEED4_TLOG, cfg, record=out)
    second, _ = run_replay(out, cfg)
    assert strip_summary(first) == strip_summary(second)
    assert out.read_bytes() == SEED4_TLOG.read_bytes()
    mlog = mavutil.mavlogfile(str(out))
    n = 0
    while (m := mlog.recv_msg()) is not None:
        n += m.get_type() == "GLOBAL_POSITION_INT"
    assert n == first[-1]["reports"] > 0  # every position report of the canned log was accepted


def gcs(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "adapters.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_replay_demo_shows_alerts() -> None:
    """``gcs demo --replay``: the bundled seed4 log and config (``gcs demo`` alone is the closed loop)."""
    res = gcs("demo", "--replay")
    assert res.returncode == 0, res.stderr
    assert "CONFIRMED" in res.stdout and "sys:2 / sys:3" in res.stdout
    res = gcs("demo", "--replay", "--json")
    events = [json.loads(line) for line in res.stdout.splitlines()]
    assert {"conflict", "conflict_cleared", "track_new", "summary"} <= {e["event"] for e in events}
    assert events == run_replay(SEED4_TLOG, canned_config("seed4"))[0]  # the bundled log and config


def test_replay_cli_json_matches_in_process() -> None:
    res = gcs("replay", str(SEED4_TLOG), "--config", str(SEED4_CONFIG), "--json")
    assert res.returncode == 0, res.stderr
    cli = [json.loads(line) for line in res.stdout.splitlines()]
    inproc, _ = run_replay(SEED4_TLOG, canned_config("seed4"))
    assert strip_summary(cli) == strip_summary(inproc)


@pytest.mark.parametrize(("args", "code", "needle"), [
    (["replay", "/nonexistent/dir/x.tlog"], 1, "/nonexistent/dir/x.tlog"),
    (["replay", str(SEED4_CONFIG)], 1, "not a tlog"),
    (["replay", str(SEED4_TLOG), "--set", "detection.lookahed_s=3"], 2, "detection.lookahed_s"),
    (["replay", str(SEED4_TLOG), "--config", "/nonexistent.toml"], 2, "/nonexistent.toml"),
    (["replay", str(SEED4_TLOG), "--speed", "fast"], 2, "--speed"),
])
def test_cli_errors_are_clear(args: list[str], code: int, needle: str) -> None:
    res = gcs(*args)
    assert res.returncode == code, (res.stdout, res.stderr)
    assert needle in res.stderr
    assert "Traceback" not in res.stderr


def test_print_config_resolves_file_env_and_flags() -> None:
    env = {**os.environ, "GCS_DETECTION_CONFIRM_CYCLES": "5"}
    res = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", "x.tlog", "--config",
                          str(SEED4_CONFIG), "--set", "detection.cycle_s=0.5", "--print-config"],
                         capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    cfg = load_config(res.stdout)
    assert cfg.detection.horizontal_separation_m == 1000.0  # file
    assert cfg.detection.confirm_cycles == 5  # environment
    assert cfg.detection.cycle_s == 0.5  # flag


def test_corrupt_copy_of_a_log_loses_no_valid_data(tmp_path: Path) -> None:
    """Garbage between records, a record with a broken CRC and a cut-off last record: the events
    are those of the clean log, and each problem is counted."""
    clean = SEED4_TLOG.read_bytes()
    from adapters.tlog import TlogReader

    with TlogReader(SEED4_TLOG, Counters()) as reader:
        ends = []
        pos = 0
        for rec in reader:
            pos += 8 + len(rec.packet)
            ends.append(pos)
    cut_a, cut_b = ends[len(ends) // 3], ends[2 * len(ends) // 3]
    heartbeat_end = next(e for e, s in zip(ends[1:], ends, strict=False) if e - s == 8 + 21)  # a HEARTBEAT
    broken = bytearray(clean[:heartbeat_end])
    broken[-1] ^= 0xFF  # that heartbeat's CRC (heartbeats only refresh identity: no position is lost)
    corrupt = (bytes(broken) + clean[heartbeat_end:cut_a] + b"\xfd\x00garbage\xfe\x11" * 7 + clean[cut_a:cut_b]
               + bytes(range(256)) + clean[cut_b:] + clean[ends[-2]:ends[-1] - 5])  # last: cut off
    path = tmp_path / "corrupt.tlog"
    path.write_bytes(corrupt)
    cfg = canned_config("seed4")
    want, _ = run_replay(SEED4_TLOG, cfg)
    got, counters = run_replay(path, cfg)
    assert strip_summary(got) == strip_summary(want)
    assert got[-1]["reports"] == want[-1]["reports"]
    c = counters.as_dict()
    assert c.get("tlog_garbage", 0) + c.get("bad_crc", 0) >= 3, c
    assert c.get("tlog_truncated", 0) == 1, c


def test_seed_log_plans_every_confirmed_cluster_conflict_free() -> None:
    """The canned 4-UAV log with all four in the fleet: every cycle that confirms a conflict re-plans
    its cluster (a new confirmation is new information), and every plan is conflict-free."""
    events, _ = run_replay(SEED4_TLOG, canned_config("seed4"))
    plans = [e for e in events if e["event"] == "plan"]
    confirmations = sorted({e["time"] for e in events if e["event"] == "conflict" and e["confirmed"]})
    assert [p["time"] for p in plans] == confirmations
    assert [len(p["cluster"]) for p in plans] == [2, 3, 4, 4]  # the cluster grows as pairs confirm
    assert plans[-1]["cluster"] == ["sys:1", "sys:2", "sys:3", "sys:4"]
    for p in plans:
        assert p["feasible"] and p["min_separation_m"] > 1000.0
        for u in p["uavs"]:
            assert len(u["path_m"]) == 21 and len(u["course_deg"]) == len(u["speed_mps"]) == 20
            assert set(u["speed_mps"]) <= {0.0, 5.0, 10.0, 15.0}
