"""The closed loop end to end: the simulator and gcs as real processes, the simulator's truth as the referee.

Every run flies AUTO copters on a collision course (the seed's Table 1 scaled to copters,
unless said otherwise) with gcs in the loop at 4x real time.  The referee
(:mod:`sitl_fixtures.referee`) computes separations exactly in continuous time from the
simulator's own truth, and lists every command-type message the simulator received on its
links: that is the sniffer for "no command to a system outside the fleet".
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl_fixtures import referee
from tests.closed_loop_harness import SCENARIOS, TABLE1, TABLE1_CONFIG, closed_loop, with_keys

pytestmark = pytest.mark.slow

D_HOR_M = 30.0  # detection.horizontal_separation_m of the demo config
FLEET = ["sys:1", "sys:2", "sys:3", "sys:4"]


def min_distance(run: object, ids: list[str]) -> float:
    truth = run.truth  # type: ignore[attr-defined]
    worst = referee.min_separation(truth, ids=ids)
    assert worst is not None
    return worst.distance_m


def assert_only_fleet_commanded(run: object, fleet: set[int]) -> None:
    cmds = run.flight_commands()  # type: ignore[attr-defined]
    assert cmds, "gcs commanded nothing"
    strangers = [c for c in cmds if c.get("target_system") not in fleet]
    assert not strangers, strangers[:5]


def test_table1_copters_are_kept_apart_arrive_and_are_handed_back(tmp_path: Path) -> None:
    run = closed_loop(tmp_path, TABLE1.read_text())
    assert run.returncode == 0, run.stderr[-3000:]
    assert min_distance(run, FLEET) >= D_HOR_M
    arrived = referee.arrivals(run.truth)
    assert set(FLEET) <= set(arrived), arrived
    modes = referee.final_modes(run.truth)
    assert all(modes[t] == "AUTO" for t in FLEET), modes
    assert {e["vehicle"] for e in run.of("release")} == set(FLEET)
    assert {e["vehicle"] for e in run.of("command", action="takeover")} <= set(FLEET)
    assert run.of("plan") and all(p["feasible"] for p in run.of("plan"))
    assert not run.of("alarm"), run.of("alarm")
    assert_only_fleet_commanded(run, {1, 2, 3, 4})


def test_a_vehicle_outside_the_fleet_is_never_commanded_and_is_kept_clear_of(tmp_path: Path) -> None:
    run = closed_loop(tmp_path, TABLE1.read_text(), args=("--set", "fleet.sysids=1,2,3"))
    assert run.returncode == 0, run.stderr[-3000:]
    assert_only_fleet_commanded(run, {1, 2, 3})
    assert referee.final_modes(run.truth)["sys:4"] == "AUTO"
    assert min_distance(run, FLEET) >= D_HOR_M  # sys:4 flew straight through; the others went round it
    assert all("sys:4" not in p["cluster"] for p in run.of("plan"))


TRAFFIC = """
[[traffic]]
icao = "A1B2C3"
callsign = "INTR1"
start_m = [-150.0, 380.0]
velocity_mps = [8.0, 0.0]
alt_m = 60.0

[[traffic]]
icao = "C0FFEE"
callsign = "INTR2"
start_m = [230.0, -150.0]
velocity_mps = [0.0, 8.0]
alt_m = 60.0
"""


def test_two_adsb_intruders_crossing_the_cluster(tmp_path: Path) -> None:
    run = closed_loop(tmp_path, TABLE1.read_text() + TRAFFIC)
    assert run.returncode == 0, run.stderr[-3000:]
    ids = [*FLEET, "icao:A1B2C3", "icao:C0FFEE"]
    assert min_distance(run, ids) >= D_HOR_M
    assert any({"icao:A1B2C3", "icao:C0FFEE"} & set(p["intruders"]) for p in run.of("plan"))
    assert set(FLEET) <= set(referee.arrivals(run.truth))
    assert_only_fleet_commanded(run, {1, 2, 3, 4})


def test_eight_copters_on_a_circle_to_their_antipodes(tmp_path: Path) -> None:
    config = tmp_path / "circle8.gcs.toml"
    config.write_text(TABLE1_CONFIG.read_text()
                      .replace("lat_deg = 30.0", "lat_deg = 47.397742").replace("lon_deg = 120.0", "lon_deg = 8.545594")
                      .replace("alt_m = 10.0", "alt_m = 488.0").replace("sysids = [1, 2, 3, 4]",
                                                                         "sysids = [1, 2, 3, 4, 5, 6, 7, 8]"))
    run = closed_loop(tmp_path, (SCENARIOS / "circle8_copters.toml").read_text(), config, sim_s=150.0)
    assert run.returncode == 0, run.stderr[-3000:]
    fleet = [f"sys:{i}" for i in range(1, 9)]
    assert min_distance(run, fleet) >= D_HOR_M
    assert set(fleet) <= set(referee.arrivals(run.truth))
    assert all(referee.final_modes(run.truth)[t] == "AUTO" for t in fleet)


def test_a_vehicle_that_ignores_commands_gets_an_alarm_and_the_others_keep_clear(tmp_path: Path) -> None:
    # sys:4 takes GUIDED but flies its mission on, whatever it is told.  (It is caught as soon as its plan
    # asks for something else; see docs/closed_loop.md for a vehicle whose plan asks nothing different
    # until late.)
    run = closed_loop(tmp_path, with_keys(TABLE1.read_text(), 4, "ignore_commands = true"))
    assert run.returncode == 0, run.stderr[-3000:]
    alarms = run.of("alarm", vehicle="sys:4")
    assert any(a["reason"] in ("off_plan", "non_conforming") for a in alarms), run.of("alarm")
    assert not [a for a in run.of("alarm") if a["vehicle"] not in ("sys:4", None)], run.of("alarm")
    assert min_distance(run, FLEET) >= D_HOR_M
    replans = [p for p in run.of("plan") if p.get("reason") in ("non_cooperative", "conformance")]
    assert replans and all("sys:4" not in p["cluster"] and "sys:4" in p["intruders"] for p in replans)


def test_a_pilot_who_takes_a_vehicle_mid_plan_is_let_go_and_planned_around(tmp_path: Path) -> None:
    # sys:2 is under command from t ~ 10 s; at t = 30 s its pilot takes it to STABILIZE and flies on south.
    run = closed_loop(tmp_path, with_keys(TABLE1.read_text(), 2, 'pilot_takeover_s = 30.0\npilot_velocity_mps = [0.0, -5.0]'))
    assert run.returncode == 0, run.stderr[-3000:]
    assert any(a["reason"] == "pilot_took_over" for a in run.of("alarm", vehicle="sys:2")), run.of("alarm")
    t_pilot = min(e["t_s"] for e in run.truth.of_kind("mode") if e.get("by") == "pilot")
    to_sys2 = [c for c in run.flight_commands() if c.get("target_system") == 2]
    # Never fought the pilot: no mode change at all once it had the vehicle, and the setpoints already
    # in flight stop within a heartbeat or two (1 Hz of sim time).
    assert not [c for c in to_sys2 if c["t_s"] > t_pilot and c["msg"] in ("COMMAND_LONG", "SET_MODE")], to_sys2[-3:]
    assert not [c for c in to_sys2 if c["t_s"] > t_pilot + 2.5], to_sys2[-3:]
    assert referee.final_modes(run.truth)["sys:2"] == "STABILIZE"
    assert min_distance(run, FLEET) >= D_HOR_M


def test_sigterm_mid_plan_hands_every_vehicle_back(tmp_path: Path) -> None:
    run = closed_loop(tmp_path, TABLE1.read_text(), sigterm_after_s=9.0)  # ~36 s of sim time: mid-plan
    assert run.returncode == 0, run.stderr[-3000:]
    taken = {e["vehicle"] for e in run.of("command", action="takeover")}
    assert taken
    assert {e["vehicle"] for e in run.of("release", reason="shutdown")} | {
        e["vehicle"] for e in run.of("release")} >= taken
    modes = referee.final_modes(run.truth)
    assert all(modes[t] == "AUTO" for t in taken), modes


def test_a_tcp_link_that_drops_mid_plan_then_returns(tmp_path: Path) -> None:
    # Each vehicle on its own TCP port (as SITL instances); sys:1's port closes at t = 25 s, back at 35 s.
    # Heard again, it holds (in GUIDED, where ArduPilot stopped it) until its way is clear, so it arrives late.
    run = closed_loop(tmp_path, with_keys(TABLE1.read_text(), 1, "link_down_s = [25.0, 35.0]"), transport="tcp-base",
                      sim_s=170.0)
    assert run.returncode == 0, run.stderr[-3000:]
    assert any(a["reason"] == "link_lost" for a in run.of("alarm", vehicle="sys:1")), run.of("alarm")
    assert min_distance(run, FLEET) >= D_HOR_M
    assert set(FLEET) <= set(referee.arrivals(run.truth))
    assert all(referee.final_modes(run.truth)[t] == "AUTO" for t in FLEET)


def test_gcs_demo_runs_the_closed_loop_and_draws_the_figure(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    png = tmp_path / "demo.png"
    res = subprocess.run([sys.executable, "-m", "adapters.cli", "demo", "--json", "--plot", str(png)],
                         capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]  # 0: all four arrived and were handed back
    events = [json.loads(line) for line in res.stdout.splitlines()]
    kinds = {e["event"] for e in events}
    assert {"conflict", "plan", "command", "ack", "release", "summary"} <= kinds
    assert {e["vehicle"] for e in events if e["event"] == "release"} == set(FLEET)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "4 of 4 arrived" in res.stderr


def test_signed_commands_fly_and_unsigned_ones_are_refused(tmp_path: Path) -> None:
    import os

    key = tmp_path / "fleet.key"
    key.write_text(os.urandom(32).hex() + "\n")
    # The simulator enforces signing: an unsigned ground station is refused everything, even telemetry.
    unsigned_dir = tmp_path / "unsigned"
    unsigned_dir.mkdir()
    unsigned = closed_loop(unsigned_dir, TABLE1.read_text(), sim_s=20.0, sim_extra=("--signing-key-file", str(key)))
    assert unsigned.truth.of_kind("refused") and not unsigned.truth.of_kind("received")
    assert not unsigned.of("track_new")
    # Signed with the same key (fleet.signing_key_file): the closed loop flies as usual.
    signed = closed_loop(tmp_path, TABLE1.read_text(), args=("--set", f"fleet.signing_key_file={key}"),
                         sim_extra=("--signing-key-file", str(key)))
    assert signed.returncode == 0, signed.stderr[-3000:]
    assert not signed.truth.of_kind("refused")
    assert_only_fleet_commanded(signed, {1, 2, 3, 4})
    assert min_distance(signed, FLEET) >= D_HOR_M
    assert set(FLEET) <= set(referee.arrivals(signed.truth))
