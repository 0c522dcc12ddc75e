"""``gcs view``: another station's view from its Zenoh feeds equals that station's own view.

Real processes on loopback: a router (``gcs router``), ``gcs replay --http`` publishing over
Zenoh, and ``gcs view --connect`` serving the same page from what it receives.  Also: a bad
payload on a followed key is counted and ignored (never a crash, never a phantom track)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.zenoh_session import ENCODING
from tests.simproc import free_port, router_process

ROOT = Path(__file__).resolve().parent.parent
SAME = ("station", "origin", "view", "sector", "tracks", "conflicts", "plans", "alarms", "fleet", "distances")


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def wait_for(cond: Any, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if cond():
                return True
        except OSError:
            pass
        time.sleep(0.1)
    return False


def stop(proc: subprocess.Popen[str]) -> str:
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return err


@pytest.fixture
def router() -> Iterator[str]:
    port = free_port()
    with router_process(port):
        yield f"tcp/127.0.0.1:{port}"


def station_config(tmp: Path, endpoint: str) -> Path:
    path = tmp / "station.toml"
    path.write_text(SEED4_CONFIG.read_text() + f'\n[zenoh]\nenabled = true\nstation = "alpha"\nconnect = ["{endpoint}"]\n'
                    "state_queue = 200000\n")
    return path


def start_view(endpoint: str, port: int, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "view", "--connect", endpoint, "--http",
                             f"127.0.0.1:{port}", "--snapshot-timeout", "1", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert wait_for(lambda: get_json(f"http://127.0.0.1:{port}/api/history") is not None), "gcs view did not start"
    return proc


@pytest.mark.slow
def test_the_view_over_zenoh_equals_the_local_view_cycle_for_cycle(tmp_path: Path, router: str) -> None:
    remote_port, local_port = free_port(), free_port()
    view = start_view(router, remote_port, "--station", "alpha")
    replay = None
    try:
        time.sleep(1.0)  # its subscriptions reach the router before the station publishes
        replay = subprocess.Popen([sys.executable, "-m", "adapters.cli", "replay", str(SEED4_TLOG), "--config",
                                   str(station_config(tmp_path, router)), "--json", "--http", f"127.0.0.1:{local_port}"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        local_base, remote_base = f"http://127.0.0.1:{local_port}/api/", f"http://127.0.0.1:{remote_port}/api/"
        end = 1700001799.0
        assert wait_for(lambda: get_json(local_base + "frame")["time"] >= end, 90)
        assert wait_for(lambda: get_json(remote_base + "frame")["time"] >= end, 90)
        local, remote = get_json(local_base + "history"), get_json(remote_base + "history")
        assert remote["times"] == local["times"]  # one frame per cycle, every cycle, on both
        compared = 0
        for i in range(0, len(local["times"]), 9):
            lf = get_json(local_base + f"frame?i={i + local['first']}")
            rf = get_json(remote_base + f"frame?i={i + remote['first']}")
            assert (rf["mode"], lf["mode"]) == ("remote", "replay")
            for k in SAME:
                assert rf[k] == lf[k], (lf["time"], k)
            compared += 1
        assert compared > 150
        final = get_json(remote_base + "frame")
        assert len(final["tracks"]) == 4 and final["plans"] == [] and final["distances"]["cluster"]
    finally:
        if replay is not None:
            stop(replay)
        err = stop(view)
    assert view.returncode == 0, err[-2000:]


def test_bad_payloads_are_counted_never_a_crash_or_a_phantom_track(tmp_path: Path, router: str) -> None:
    port = free_port()
    view = start_view(router, port, "--station", "alpha")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    base = f"http://127.0.0.1:{port}/api/"
    try:
        time.sleep(1.0)
        enc = zenoh.Encoding(ENCODING)
        good = {"event": "track", "time": 1700000000.0, "track": "sys:7", "source": "global_position_int",
                "callsign": None, "lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 50.0, "alt_kind": "msl",
                "east_m": 10.0, "north_m": 20.0, "vel_north_mps": 0.0, "vel_east_mps": 1.0, "vs_mps": 0.0,
                "age_s": 0.0}
        bad = [("tracks/sys:8", b"{not json"), ("tracks/sys:8", json.dumps({**good, "track": "sys:8",
                                                                          "east_m": "far"}).encode()),
               ("tracks/sys:9", json.dumps({**good, "track": "sys:8"}).encode()),  # key and payload disagree
               ("tracks/sys:8", json.dumps({**good, "track": "sys:8", "vel_east_mps": 1e9}).encode()),
               ("events", json.dumps({"event": "conflict", "time": 1.0, "a": "sys:1"}).encode()),
               ("health", json.dumps({"event": "health", "time": "now"}).encode())]
        for key, payload in bad:
            session.put(f"gcs/alpha/{key}", payload, encoding=enc)
        session.put("gcs/alpha/tracks/sys:7", json.dumps(good).encode(), encoding=enc)
        health = {"event": "health", "time": 1700000000.0, "cycle_s": None, "tracks": 1, "conflicts": 0,
                  "counters": {}, "links": {}, "dropped": 0,
                  "station": {"name": "alpha", "origin": None, "sector_deg": [], "horizontal_separation_m": 30.0,
                              "vertical_separation_m": 20.0, "lookahead_s": 40.0, "plan_separation_m": 45.0},
                  "vehicles": []}
        session.put("gcs/alpha/health", json.dumps(health).encode(), encoding=enc)
        assert wait_for(lambda: get_json(base + "frame")["time"] == 1700000000.0, 15)
        frame = get_json(base + "frame")
        assert [t["id"] for t in frame["tracks"]] == ["sys:7"]  # the valid sample, and no phantom
        assert frame["conflicts"] == []
    finally:
        session.close()
        err = stop(view)
    assert view.returncode == 0, err[-2000:]
    assert f"zenoh_bad_payload={len(bad)}" in err, err[-3000:]
    for problem in ("not JSON", "'east_m'", "does not match the key", "'vel_east_mps' = 1e+09 out of range",
                    "without 'b'"):  # the counter logs the first five of a kind
        assert problem in err, (problem, err.splitlines())


def test_gcs_view_without_a_station_names_the_problem(router: str) -> None:
    run = subprocess.run([sys.executable, "-m", "adapters.cli", "view", "--connect", router, "--http",
                          f"127.0.0.1:{free_port()}", "--snapshot-timeout", "1"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 1
    assert "no station answered gcs/*/snapshot: name one with --station" in run.stderr
