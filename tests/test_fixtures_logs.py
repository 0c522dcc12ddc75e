"""Canned logs and random encounters: deterministic, faithful to their scenarios, with sound truth."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.decode import Translator
from adapters.demo import SEED4_TLOG
from adapters.mav import mavlink, mavutil
from adapters.tlog import TlogReader
from gcs.config import InputConfig, load_config
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import TargetReport
from sitl_fixtures.encounters import EncounterParams, generate
from sitl_fixtures.make_logs import CANNED, LOGS_DIR, SCENARIOS_DIR, CannedLog, make
from sitl_fixtures.motion import Motion
from sitl_fixtures.record import record_tlog
from sitl_fixtures.scenario import Scenario, load_scenario
from sitl_fixtures.truth import scenario_truth
from sitl_fixtures.wire import POSITION_TARGET_MASK, guided_goal

REPO = Path(__file__).resolve().parents[1]
MAX_LOG_BYTES = 3_000_000


def test_canned_logs_regenerate_byte_identically(tmp_path: Path) -> None:
    for log in CANNED:
        make(log, tmp_path, tmp_path)
        for made, shipped in ((tmp_path / f"{log.name}.tlog", log.tlog_path),
                              (tmp_path / f"{log.name}.truth.json", log.truth_path),
                              (tmp_path / f"{log.name}.gcs.toml", log.config_path)):
            assert made.read_bytes() == shipped.read_bytes(), shipped.name


def _read(path: Path) -> list[Any]:
    conn = mavutil.mavlink_connection(str(path), robust_parsing=False)
    msgs = []
    while (msg := conn.recv_match()) is not None:
        assert msg.get_type() != "BAD_DATA"
        msgs.append(msg)
    conn.close()
    return msgs


def _check_positions(s: Scenario, msgs: list[Any]) -> None:
    """Every position decodes, through gcs.geodesy, to the scenario's state at its record's time."""
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    motions = {v.track_id: Motion(v.motion.legs()) for v in s.vehicles}
    motions |= {t.track_id: Motion(t.motion.legs()) for t in s.traffic}
    rows, want = [], []
    for m in msgs:
        if m.get_type() == "GLOBAL_POSITION_INT":
            tid, lat, lon, alt = f"sys:{m.get_srcSystem()}", m.lat, m.lon, m.alt
            vn, ve, vu = m.vx / 100, m.vy / 100, -m.vz / 100
        elif m.get_type() == "ADSB_VEHICLE":
            tid, lat, lon, alt = f"icao:{m.ICAO_address:06X}", m.lat, m.lon, m.altitude
            course, speed = np.radians(m.heading / 100), m.hor_velocity / 100
            vn, ve, vu = speed * np.cos(course), speed * np.sin(course), m.ver_velocity / 100
        else:
            continue
        st = motions[tid].state_at(m._timestamp - s.start_unix_s)
        rows.append((lat / 1e7, lon / 1e7, alt / 1000, vn, ve, vu))
        want.append((st.east_m, st.north_m, st.alt_m, st.ve_mps, st.vn_mps, st.vu_mps))
    got, exp = np.array(rows).T, np.array(want).T
    east, north, _ = frame.to_enu(got[0], got[1], got[2])
    ve, vn, _ = frame.velocity_to_frame(got[0], got[1], got[3], got[4], got[5])
    assert np.abs(east - exp[0]).max() < 0.02 and np.abs(north - exp[1]).max() < 0.02
    assert np.abs(got[2] - exp[2]).max() < 0.002  # altitude, mm resolution
    assert np.abs(ve - exp[3]).max() < 0.02 and np.abs(vn - exp[4]).max() < 0.02
    assert np.abs(got[5] - exp[5]).max() < 0.006  # vertical speed (altitude rate), cm/s resolution
    _check_targets(s, msgs)


def _check_targets(s: Scenario, msgs: list[Any]) -> None:
    """Every position target is its GUIDED vehicle's goal, at the vehicle's altitude at its record's time."""
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    by_sysid = {v.sysid: v for v in s.vehicles}
    targets = [m for m in msgs if m.get_type() == "POSITION_TARGET_GLOBAL_INT"]
    for m in targets:
        v = by_sysid[m.get_srcSystem()]
        goal = guided_goal(v)
        assert goal is not None, v
        assert (m.coordinate_frame, m.type_mask) == (mavlink.MAV_FRAME_GLOBAL_INT, POSITION_TARGET_MASK)
        alt = Motion(v.motion.legs()).state_at(m._timestamp - s.start_unix_s).alt_m
        east, north, _ = frame.to_enu(m.lat_int / 1e7, m.lon_int / 1e7, m.alt)
        assert abs(east - goal[0]) < 0.02 and abs(north - goal[1]) < 0.02
        assert abs(m.alt - alt) < 1e-3  # float32 metres


@pytest.mark.parametrize("log", CANNED, ids=[c.name for c in CANNED])
def test_canned_log_is_what_a_gcs_would_have_recorded(log: CannedLog) -> None:
    path = log.tlog_path
    assert path.stat().st_size <= MAX_LOG_BYTES
    s = load_scenario(SCENARIOS_DIR / log.scenario)
    msgs = _read(path)
    stamps: dict[tuple[str, str], list[float]] = defaultdict(list)
    for m in msgs:
        key = f"icao:{m.ICAO_address:06X}" if m.get_type() == "ADSB_VEHICLE" else f"sys:{m.get_srcSystem()}"
        stamps[(m.get_type(), key)].append(m._timestamp)
    duration = s.duration_s if log.duration_s is None else log.duration_s
    guided = [v.track_id for v in s.vehicles if guided_goal(v) is not None]
    assert {key for kind, key in stamps if kind == "POSITION_TARGET_GLOBAL_INT"} == set(guided)
    for kind, ids, period in (("HEARTBEAT", [v.track_id for v in s.vehicles], 1.0),
                              ("GLOBAL_POSITION_INT", [v.track_id for v in s.vehicles], 1.0 / log.position_rate_hz),
                              ("ADSB_VEHICLE", [t.track_id for t in s.traffic], 1.0),
                              ("POSITION_TARGET_GLOBAL_INT", guided, 1.0)):
        for tid in ids:  # every stream from the first period to the last, evenly spaced
            ts = np.array(stamps[(kind, tid)])
            assert len(ts) == round(duration / period), (kind, tid)
            assert np.allclose(np.diff(ts), period, atol=2e-6) and ts[0] - s.start_unix_s < period
    assert {m.get_srcSystem() for m in msgs if m.get_type() == "ADSB_VEHICLE"} <= {s.vehicles[0].sysid}
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (2, 3, 1)  # quadrotor, ArduPilot, autopilot 1
    _check_positions(s, msgs)


@pytest.mark.parametrize("log", CANNED, ids=[c.name for c in CANNED])
def test_canned_truth_and_config_agree(log: CannedLog) -> None:
    truth = json.loads(log.truth_path.read_text())
    cfg = load_config(log.config_path.read_text())
    s = load_scenario(SCENARIOS_DIR / log.scenario)
    assert (cfg.detection.horizontal_separation_m, cfg.detection.vertical_separation_m) == (
        truth["horizontal_separation_m"], truth["vertical_separation_m"])
    assert (cfg.station.lat_deg, cfg.station.lon_deg, cfg.station.alt_m) == (
        s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    assert truth["conflicts"] and all(c["a"] < c["b"] for c in truth["conflicts"])
    fastest = max(np.hypot(leg.ve_mps, leg.vn_mps) for _, legs in s.tracks() for leg in legs)
    assert fastest <= cfg.detection.max_horizontal_speed_mps


def test_seed4_carries_every_goal_to_a_target_report() -> None:
    """End to end: the canned 4-UAV log, read and translated as gcs does, gives each vehicle's goal."""
    s = load_scenario(SCENARIOS_DIR / "seed_table1.toml")
    frame = LocalFrame(s.station.lat_deg, s.station.lon_deg, s.station.alt_m)
    counters = Counters()
    translate = Translator(InputConfig(), counters).translate
    reports: dict[str, list[TargetReport]] = defaultdict(list)
    with TlogReader(SEED4_TLOG, counters, want_ids=Translator.WANTED_IDS) as reader:
        for rec in reader:
            report = None if rec.msg is None else translate(rec.msg, rec.time_s)
            if isinstance(report, TargetReport):
                reports[report.track_id].append(report)
    assert counters.as_dict() == {}
    assert set(reports) == {v.track_id for v in s.vehicles}
    for v in s.vehicles:
        got = reports[v.track_id]
        assert len(got) == round(s.duration_s)  # 1 Hz for the whole log
        east, north, _ = frame.to_enu(np.array([r.lat_deg for r in got]), np.array([r.lon_deg for r in got]),
                                      np.array([r.alt_m for r in got], dtype=float))
        assert v.motion.goal_m is not None
        assert np.abs(east - v.motion.goal_m[0]).max() < 0.02 and np.abs(north - v.motion.goal_m[1]).max() < 0.02
        assert {r.alt_m for r in got} == {v.motion.alt_m}  # level flight at 120 m (exact in float32)


def test_busy_is_busy_with_a_handful_of_conflicts() -> None:
    s = load_scenario(SCENARIOS_DIR / "busy.toml")
    truth = json.loads((LOGS_DIR / "busy.truth.json").read_text())
    assert len(s.vehicles) >= 20 and len(s.traffic) >= 250
    assert 3 <= len(truth["conflicts"]) <= 10
    assert any(t.altitude_type == "pressure" for t in s.traffic)


def test_encounters_are_deterministic_and_their_conflicts_well_inside_the_log(tmp_path: Path) -> None:
    p = EncounterParams(seed=11, pairs=10, duration_s=300.0, margin_s=40.0)
    s = generate(p)
    assert generate(p) == s and generate(EncounterParams(seed=12, pairs=10, duration_s=300.0, margin_s=40.0)) != s
    record_tlog(s, tmp_path / "a.tlog")
    record_tlog(s, tmp_path / "b.tlog")
    assert (tmp_path / "a.tlog").read_bytes() == (tmp_path / "b.tlog").read_bytes()
    truth = scenario_truth(s, p.d_hor_m, p.d_ver_m)
    assert truth.conflicts  # the conflict category makes some
    for c in truth.conflicts:
        assert p.margin_s <= c.t_in_s <= p.duration_s - p.margin_s and not c.open_at_start
    for scale in (0.97, 1.03):  # robust: the same pairs for a slightly smaller or larger zone
        assert scenario_truth(s, p.d_hor_m * scale, p.d_ver_m * scale).pairs() == truth.pairs()
    near_misses = scenario_truth(s, p.d_hor_m * 1.5, p.d_ver_m * 1.7).pairs() - truth.pairs()
    assert near_misses  # and some pass just outside
    first_second = {f"sys:{m.get_srcSystem()}" if m.get_type() == "GLOBAL_POSITION_INT" else f"icao:{m.ICAO_address:06X}"
                    for m in _read(tmp_path / "a.tlog")
                    if m.get_type() in ("GLOBAL_POSITION_INT", "ADSB_VEHICLE") and m._timestamp < p.start_unix_s + 1.0}
    assert first_second == {tid for tid, _ in s.tracks()}


def test_encounters_cli_writes_log_truth_and_config(tmp_path: Path) -> None:
    out = {k: tmp_path / f"enc.{k}" for k in ("tlog", "json", "toml", "scenario.toml")}
    run = subprocess.run([sys.executable, "-m", "sitl_fixtures.encounters", "--seed", "3", "--pairs", "6",
                          "--duration-s", "240", "--margin-s", "40", "--out", str(out["tlog"]), "--truth",
                          str(out["json"]), "--config-out", str(out["toml"]), "--scenario-out",
                          str(out["scenario.toml"])], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    truth = json.loads(out["json"].read_text())
    cfg = load_config(out["toml"].read_text())
    assert cfg.detection.horizontal_separation_m == truth["horizontal_separation_m"] == 300.0
    s = load_scenario(out["scenario.toml"])
    assert (cfg.station.lat_deg, cfg.station.lon_deg) == (s.station.lat_deg, s.station.lon_deg)
    assert truth["end_unix_s"] - truth["start_unix_s"] == 240.0
    _check_positions(s, _read(out["tlog"]))
