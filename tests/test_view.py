"""The browser view's back end: the model (pure), the server over real loopback HTTP, and the
daemon serving it (``docs/view.md``).  The page itself is tested in a real Chromium in
``tests/test_view_page.py`` and ``tests/test_view_browser.py``."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.web.model import ViewModel, ViewOptions, nice_rings
from adapters.web.server import ViewServer
from gcs.config import load_config
from gcs.counters import Counters
from gcs.errors import ConfigError, ViewError
from tests.simproc import free_port

ROOT = Path(__file__).resolve().parent.parent
T = 1_700_000_000.0
STATION = {"name": "A", "origin": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 10.0}, "sector_deg": [],
           "horizontal_separation_m": 30.0, "vertical_separation_m": 20.0, "lookahead_s": 40.0,
           "plan_separation_m": 45.0}


def track(tid: str, t: float, e: float, n: float, ve: float = 0.0, vn: float = 0.0) -> dict[str, Any]:
    return {"event": "track", "time": t, "track": tid, "source": "global_position_int", "callsign": None,
            "lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 60.0, "alt_kind": "msl", "east_m": e, "north_m": n,
            "vel_north_mps": vn, "vel_east_mps": ve, "vs_mps": 0.0, "age_s": 0.0}


def health(t: float, commanded: tuple[str, ...] = (), station: dict[str, Any] = STATION) -> dict[str, Any]:
    vehicles = [{"id": f"sys:{i}", "sysid": i, "autopilot": "ardupilot", "mode": "GUIDED" if f"sys:{i}" in commanded
                 else "AUTO", "link": "tcp:127.0.0.1:5760", "in_fleet": i <= 2, "commanded": f"sys:{i}" in commanded}
                for i in (1, 2, 3)]
    return {"event": "health", "time": t, "cycle_s": 1.0, "tracks": 3, "conflicts": 0, "counters": {}, "links": {},
            "dropped": 0, "station": station, "vehicles": vehicles}


def conflict(t: float, a: str, b: str, t_in: float, d_cpa: float, confirmed: bool = True) -> dict[str, Any]:
    return {"event": "conflict", "time": t, "a": a, "b": b, "t_in_s": t_in, "t_out_s": t_in + 10.0,
            "t_cpa_s": t_in + 5.0, "d_cpa_m": d_cpa, "confirmed": confirmed}


def plan(t: float, cluster: list[str], start: float) -> dict[str, Any]:
    uavs = [{"id": u, "delay_m": 0.0, "arrived_step": None, "speed_mps": [5.0, 5.0],
             "path_m": [[-100.0 + 100 * k, 0.0], [-70.0 + 100 * k, 0.0], [-40.0 + 100 * k, 0.0]]}
            for k, u in enumerate(cluster)]
    return {"event": "plan", "time": t, "plan_id": f"{'+'.join(cluster)}@{t:.3f}", "reason": "conflict",
            "start": start, "cluster": cluster, "intruders": [], "step_s": 6.0, "feasible": True, "uavs": uavs}


# -- the model (pure) -------------------------------------------------------------------------

def test_nice_rings() -> None:
    assert nice_rings(430.0) == [100.0, 200.0, 300.0, 400.0, 500.0]
    assert nice_rings(18_000.0) == [5000.0, 10000.0, 15000.0, 20000.0, 25000.0]
    assert nice_rings(0.0) == [2.0, 4.0, 6.0, 8.0, 10.0]  # no tracks yet: small, never empty
    assert nice_rings(1000.0)[-1] == 1000.0


def test_frame_roles_conflicts_by_urgency_cpa_points_and_plan_step() -> None:
    m = ViewModel("replay", "A", ViewOptions(trail_s=5.0))
    for k in range(8):  # sys:1 east at 5 m/s, sys:2 west, sys:3 (not in the fleet) still
        m.on_tracks([track("sys:1", T + k, -100 + 5 * k, 0.0, ve=5.0), track("sys:2", T + k, 100 - 5 * k, 0.0, ve=-5.0),
                     track("sys:3", T + k, 0.0, 300.0)])
    m.on_event(conflict(T + 5, "sys:1", "sys:3", t_in=20.0, d_cpa=10.0, confirmed=False))
    m.on_event(conflict(T + 6, "sys:1", "sys:2", t_in=4.0, d_cpa=0.0))
    m.on_event(plan(T + 6, ["sys:1", "sys:2"], start=T + 9))
    m.on_event({"event": "alarm", "time": T + 7, "vehicle": "sys:2", "reason": "off_plan", "detail": "15 m off"})
    f = m.on_health(health(T + 7, commanded=("sys:1", "sys:2")))
    assert {t["id"]: t["role"] for t in f["tracks"]} == {"sys:1": "commanded", "sys:2": "commanded", "sys:3": "traffic"}
    assert [(c["a"], c["b"]) for c in f["conflicts"]] == [("sys:1", "sys:2"), ("sys:1", "sys:3")]  # most urgent first
    c = f["conflicts"][0]
    assert c["t_in_s"] == 3.0 and c["t_cpa_s"] == 8.0  # seconds from the frame's time, not the event's
    # sys:1 at -65 m at T+7 flying east at 5 m/s: at the CPA (T + 15) it is at -25 m; sys:2 at +25 m
    assert c["cpa_a_m"] == [-25.0, 0.0] and c["cpa_b_m"] == [25.0, 0.0]
    assert f["conflicts"][1]["confirmed"] is False
    assert all(t["in_conflict"] for t in f["tracks"])
    (p,) = f["plans"]
    assert p["current_step"] is None and p["steps"] == 2 and len(p["uavs"]) == 2  # before its start
    assert [a["reason"] for a in f["alarms"]] == ["off_plan"]
    assert [v["id"] for v in f["fleet"]] == ["sys:1", "sys:2"]
    trail = next(t for t in f["tracks"] if t["id"] == "sys:1")["trail_m"]
    assert trail[0] == [-90.0, 0.0] and trail[-1] == [-65.0, 0.0] and len(trail) == 6  # the last 5 s
    m.on_tracks([track("sys:1", T + 16, -20.0, 0.0), track("sys:2", T + 16, 20.0, 0.0), track("sys:3", T + 16, 0, 300)])
    f = m.on_health(health(T + 16, commanded=("sys:1", "sys:2")))
    assert f["plans"][0]["current_step"] == 1  # T+16 is 7 s after the start: the second 6 s step
    d = f["distances"]
    assert d["cluster"] == ["sys:1", "sys:2"] and d["active"] and d["separation_m"] == 45.0 and d["alert_m"] == 30.0
    (series,) = d["series"]
    assert series["t_s"] == [1.0, 10.0] and series["d_m"] == [130.0, 40.0]
    (planned,) = d["planned"]  # linear within a step: 4 samples a step and the last point
    assert planned["t_s"][0] == 3.0 and planned["t_s"][-1] == 15.0 and len(planned["t_s"]) == 9
    assert planned["d_m"] == [100.0] * 9  # both planned east at the same speed


def test_cleared_lost_and_finished() -> None:
    m = ViewModel("live", "A")
    m.on_tracks([track("sys:1", T, 0, 0), track("sys:2", T, 50, 0)])
    m.on_event(conflict(T, "sys:1", "sys:2", 5.0, 1.0))
    m.on_event(plan(T, ["sys:1", "sys:2"], T + 3))
    assert m.on_health(health(T, commanded=("sys:1",)))["plans"]
    m.on_event({"event": "conflict_cleared", "time": T + 1, "a": "sys:1", "b": "sys:2", "reason": "resolved"})
    f = m.on_health(health(T + 1, commanded=("sys:1",)))
    assert not f["conflicts"] and f["plans"]  # still under command: its plan is flown
    f = m.on_health(health(T + 2))
    assert not f["plans"] and f["distances"] is not None and not f["distances"]["active"]  # done; the figure stays
    m.on_event({"event": "track_lost", "time": T + 3, "track": "sys:2"})
    assert [t["id"] for t in m.on_health(health(T + 3))["tracks"]] == ["sys:1"]


def test_sector_box_and_no_origin() -> None:
    m = ViewModel("live", "A")
    f = m.on_health(health(T, station={**STATION, "sector_deg": [29.99, 119.99, 30.01, 120.01]}))
    poly = f["sector"]["polygon_m"]
    assert len(poly) == 4 and poly[0][0] == pytest.approx(-963.0, abs=2) and poly[0][1] == pytest.approx(-1112.0, abs=2)
    assert m.on_health(health(T, station={**STATION, "origin": None, "sector_deg": [1, 2, 3, 4]}))["sector"] is None


# -- configuration ------------------------------------------------------------------------------

def test_view_config_is_checked() -> None:
    assert load_config("[view]\nhttp = \"127.0.0.1:8080\"\n").view.http == "127.0.0.1:8080"
    with pytest.raises(ConfigError, match=r"view\.token"):
        load_config("[view]\nhttp = \"0.0.0.0:8080\"\n")
    assert load_config("[view]\nhttp = \"0.0.0.0:8080\"\ntoken = \"0123456789abcdef\"\n").view.token
    with pytest.raises(ConfigError, match=r"view\.http.*HOST:PORT"):
        load_config("[view]\nhttp = \"8080\"\n")
    with pytest.raises(ConfigError, match=r"view\.http.*port"):
        load_config("[view]\nhttp = \"127.0.0.1:http\"\n")
    with pytest.raises(ConfigError, match=r"view\.tile_url"):
        load_config("[view]\ntile_url = \"https://tiles.example/tile.png\"\n")
    with pytest.raises(ConfigError, match=r"view\.token"):
        load_config("[view]\ntoken = \"short\"\n")
    with pytest.raises(ConfigError, match=r"view\.range_rings_m"):
        load_config("[view]\nrange_rings_m = [100, -5]\n")


# -- the server, over real loopback HTTP -------------------------------------------------------------

@pytest.fixture
def server() -> Iterator[ViewServer]:
    with ViewServer("127.0.0.1:0", counters=Counters()) as s:
        yield s


def get(url: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def frame(seq: int, pad: int = 0) -> dict[str, Any]:
    return {"kind": "frame", "schema": 1, "time": T + seq, "seq": seq, "tracks": [], "pad": "x" * pad}


def wait_for(cond: Any, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_page_assets_and_read_only(server: ViewServer) -> None:
    base = f"http://127.0.0.1:{server.port}"
    status, body = get(base + "/")
    assert status == 200 and b"<html" in body.lower()
    status, body = get(base + "/static/app.js")
    assert status == 200 and body
    assert get(base + "/static/../server.py")[0] == 404
    assert get(base + "/api/frame")[0] == 404  # no frame yet
    req = urllib.request.Request(base + "/api/frame", data=b"{}", method="POST")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=10)
    assert err.value.code == 405


def test_csp_allows_a_subdomain_placeholder_as_a_wildcard() -> None:
    with ViewServer("127.0.0.1:0", tile_url="https://{s}.tiles.example.org/{z}/{x}/{y}.png") as s, \
            urllib.request.urlopen(f"http://127.0.0.1:{s.port}/", timeout=10) as r:
        assert "img-src 'self' data: https://*.tiles.example.org" in r.headers["Content-Security-Policy"]


def test_csp_allows_only_the_page_itself_and_the_sites_tiles() -> None:
    with ViewServer("127.0.0.1:0", tile_url="https://tiles.example.org/{z}/{x}/{y}.png") as s, \
            urllib.request.urlopen(f"http://127.0.0.1:{s.port}/", timeout=10) as r:
        csp = r.headers["Content-Security-Policy"]
    assert "default-src 'self'" in csp and "connect-src 'self'" in csp
    assert "img-src 'self' data: https://tiles.example.org" in csp


def test_loopback_view_refuses_other_host_names(server: ViewServer) -> None:
    base = f"http://127.0.0.1:{server.port}/"
    assert get(base, {"Host": f"localhost:{server.port}"})[0] == 200
    status, body = get(base, {"Host": "attacker.example:80"})  # a DNS-rebinding page
    assert status == 403 and b"loopback" in body
    assert server.counters["view_refused"] == 1


def test_a_non_loopback_bind_needs_a_token() -> None:
    with pytest.raises(ViewError, match="token"):
        ViewServer("0.0.0.0:0")
    with ViewServer("0.0.0.0:0", token="0123456789abcdef", counters=Counters()) as s:
        base = f"http://127.0.0.1:{s.port}"
        assert get(base + "/")[0] == 200 and get(base + "/static/app.js")[0] == 200  # no data: the page loads
        assert get(base + "/api/history")[0] == 401
        assert get(base + "/events")[0] == 401
        assert get(base + "/api/frame?token=wrong-token-wrong-token")[0] == 401
        assert get(base + "/api/history?token=0123456789abcdef")[0] == 200
        assert get(base + "/api/history", {"Authorization": "Bearer 0123456789abcdef"})[0] == 200
        assert s.counters["view_refused"] == 3
        assert s.url.endswith("/?token=0123456789abcdef")


def test_a_port_in_use_is_a_clear_error() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ViewError, match=f"serving the view on 127.0.0.1:{port}"):
            ViewServer(f"127.0.0.1:{port}").start()


def read_sse_frames(sock: socket.socket, want_seq: int, timeout_s: float = 15.0) -> list[dict[str, Any]]:
    """Frames from a raw SSE stream until one with ``seq`` >= ``want_seq``."""
    sock.settimeout(timeout_s)
    buf = b""
    out: list[dict[str, Any]] = []
    while not out or out[-1]["seq"] < want_seq:
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
        while b"\n\n" in buf:
            block, buf = buf.split(b"\n\n", 1)
            lines = block.split(b"\n")
            if b"event: frame" in lines:
                data = b"".join(line[6:] for line in lines if line.startswith(b"data: "))
                out.append(json.loads(data))
    return out


def sse_connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n\r\n".encode())
    return s


def test_frames_stream_in_order_and_a_stalled_browser_costs_only_its_own_frames(server: ViewServer) -> None:
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # and it never reads
    stalled.connect(("127.0.0.1", server.port))
    stalled.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode())
    reader = sse_connect(server.port)
    try:
        assert wait_for(lambda: server.clients == 2)
        n = 400
        for k in range(1, n + 1):  # 400 frames of 50 kB: 20 MB the stalled browser never takes
            server.publish(frame(k, pad=50_000))
            if k % 50 == 0:
                got = read_sse_frames(reader, k)
                assert got[-1]["seq"] == k  # the reading browser keeps up with the newest frame
        assert server.dropped > 0 and server.counters["view_frames_dropped"] == server.dropped
        assert server.frames == n
        status, body = get(f"http://127.0.0.1:{server.port}/api/frame")
        assert status == 200 and json.loads(body)["seq"] == n
    finally:
        stalled.close()
        reader.close()


def test_history_is_indexed_and_bounded_in_bytes() -> None:
    with ViewServer("127.0.0.1:0", history_mb=0.25) as s:  # room for 4 frames of 50 kB
        for k in range(1, 11):
            s.publish(frame(k, pad=50_000))
        assert wait_for(lambda: s.frames == 10)
        base = f"http://127.0.0.1:{s.port}/api/"
        status, body = get(base + "history")
        hist = json.loads(body)
        assert hist["first"] == 6 and hist["times"] == [T + k for k in range(7, 11)]
        status, body = get(base + "frame?i=7")
        assert status == 200 and json.loads(body)["seq"] == 8
        status, body = get(base + "frame?i=2")
        assert status == 404 and b"6..9" in body
        assert get(base + "frame?i=x")[0] == 400


# -- the daemon serving it ---------------------------------------------------------------------

def open_at(events: list[dict[str, Any]], t: float) -> set[tuple[str, str, bool]]:
    """The open conflicts after every ``--json`` event up to ``t``: (a, b, confirmed)."""
    state: dict[tuple[str, str], bool] = {}
    for e in events:
        if e["time"] > t:
            break
        if e["event"] == "conflict":
            state[(e["a"], e["b"])] = e["confirmed"]
        elif e["event"] == "conflict_cleared":
            state.pop((e["a"], e["b"]), None)
    return {(a, b, c) for (a, b), c in state.items()}


@pytest.fixture(scope="module")
def seed4_view() -> Iterator[tuple[int, list[dict[str, Any]], subprocess.Popen[str]]]:
    """``gcs replay seed4.tlog --json --http``: the replay's events, then its view lingering."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "replay", str(SEED4_TLOG), "--config",
                             str(SEED4_CONFIG), "--json", "--http", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None and proc.stderr is not None
    events: list[dict[str, Any]] = []
    lines: list[str] = []
    err_lines: list[str] = []
    done = threading.Event()

    def read_err() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            err_lines.append(line)
            if "the view stays up" in line:
                done.set()

    threading.Thread(target=read_err, daemon=True).start()
    try:
        assert done.wait(120), "".join(err_lines[-20:])
        while True:  # the summary is the last event of the run: stdout holds them all by now
            line = proc.stdout.readline()
            lines.append(line)
            ev = json.loads(line)
            events.append(ev)
            if ev["event"] == "summary":
                break
        yield port, events, proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        finally:
            if proc.poll() is None:
                proc.kill()


def test_replay_view_frames_match_the_json_events(seed4_view: tuple[int, list[dict[str, Any]], Any]) -> None:
    port, events, _ = seed4_view
    plain = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", str(SEED4_TLOG), "--config",
                            str(SEED4_CONFIG), "--json"], capture_output=True, text=True, cwd=ROOT, check=True)
    assert events == [json.loads(line) for line in plain.stdout.splitlines()]  # the view changes nothing in the run
    base = f"http://127.0.0.1:{port}/api/"
    hist = json.loads(get(base + "history")[1])
    assert hist["first"] == 0 and len(hist["times"]) > 1000
    plan_times = [e["time"] for e in events if e["event"] == "plan"]
    checked = 0
    for i, t in enumerate(hist["times"]):
        if i % 7 and t not in plan_times and not any(abs(t - e["time"]) < 1.5 for e in events[:40]):
            continue
        f = json.loads(get(base + f"frame?i={i}")[1])
        assert f["time"] == t and f["mode"] == "replay"
        assert {(c["a"], c["b"], c["confirmed"]) for c in f["conflicts"]} == open_at(events, t), t
        planned = {tuple(p["cluster"]) for p in f["plans"]}
        latest = [e for e in events if e["event"] == "plan" and e["time"] <= t]
        if latest and open_at(events, t):
            assert tuple(latest[-1]["cluster"]) in planned
        if t >= events[3]["time"]:  # all four reported
            assert sorted(x["id"] for x in f["tracks"]) == ["sys:1", "sys:2", "sys:3", "sys:4"]
        checked += 1
    assert checked > 100


def test_the_replay_view_stays_up_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "demo", "--replay", "--json", "--http",
                             f"127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    try:
        assert wait_for(lambda: get(f"http://127.0.0.1:{port}/api/frame")[0] == 200 if _listening(port) else False,
                        60)
        assert wait_for(lambda: json.loads(get(f"http://127.0.0.1:{port}/api/frame")[1])["time"] >= 1700001799.0, 60)
        assert proc.poll() is None  # the replay is over; its view is still served
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err[-2000:]
    assert "the view stays up at http://127.0.0.1:" in err


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False
