"""The live view end to end in a real headless Chromium (Debian's, through Playwright).

Real processes on loopback: ``gcs replay --http`` (and ``gcs router`` and ``gcs view`` for the
view over Zenoh, ``gcs demo --http`` for the closed loop against the simulator).  What the page
drew is read from ``window.gcsView.scene`` (the render's own record of what it drew) and from
the tables' DOM; what it should show comes from the same run's ``--json`` events.
"""

from __future__ import annotations

import json
import signal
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
from tests import browser
from tests.simproc import free_port, router_process
from tests.test_view import open_at as open_conflicts

pytestmark = pytest.mark.slow

page = browser.page  # the fixtures, bound in this module
page_errors = browser.page_errors

ROOT = Path(__file__).resolve().parent.parent
SEED4_END_S = 1700001799.0


class Daemon:
    """A gcs process whose stdout (``--json``) and stderr are read on threads as they come."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.events: list[dict[str, Any]] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._read, args=(True,), daemon=True),
                         threading.Thread(target=self._read, args=(False,), daemon=True)]
        for t in self._threads:
            t.start()

    def _read(self, out: bool) -> None:
        stream = self.proc.stdout if out else self.proc.stderr
        assert stream is not None
        for line in stream:
            if out:
                if line.strip():
                    self.events.append(json.loads(line))
            else:
                self.err.append(line)

    def wait_log(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in self.err):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no {text!r} on stderr:\n" + "".join(self.err[-30:]))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        for t in self._threads:
            t.join(5)
        return code


def open_at(events: list[dict[str, Any]], t: float) -> set[tuple[str, str, str]]:
    """The open conflicts after every event up to ``t``, as the table's rows: (a, b, "true"/"false")."""
    return {(a, b, "true" if c else "false") for a, b, c in open_conflicts(events, t)}


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def seed4() -> Iterator[tuple[int, Daemon]]:
    """``gcs replay seed4.tlog --json --http``, over and lingering: its view holds every cycle."""
    port = free_port()
    d = Daemon("replay", str(SEED4_TLOG), "--config", str(SEED4_CONFIG), "--json", "--http", f"127.0.0.1:{port}")
    try:
        d.wait_log("the view stays up", 120)
        yield port, d
    finally:
        assert d.stop() == 0, "".join(d.err[-20:])


def scene(pg: Any) -> dict[str, Any]:
    return dict(pg.evaluate("() => window.gcsView.scene"))


def show(pg: Any, index: int, t: float) -> None:
    """Move the time slider to history frame ``index`` and wait for the frame of time ``t`` to be drawn."""
    pg.eval_on_selector("#slider", "(el, v) => { el.value = String(v); el.dispatchEvent(new Event('input')); }",
                        index)
    pg.wait_for_function("t => Number(document.body.dataset.time) === t && !window.gcsView.following", arg=t)


def table(pg: Any) -> list[tuple[str, str, str]]:
    return [tuple(r) for r in pg.eval_on_selector_all(
        "#conflicts tbody tr[data-a]", "rows => rows.map(r => [r.dataset.a, r.dataset.b, r.dataset.confirmed])")]


def open_page(pg: Any, port: int) -> None:
    pg.goto(f"http://127.0.0.1:{port}/")
    pg.wait_for_function("() => window.gcsView && window.gcsView.framesReceived > 0 && window.gcsView.history.length > 1")


def test_replay_view_shows_four_tracks_then_the_conflicts_then_the_plans(
        page: Any, page_errors: list[str], seed4: tuple[int, Daemon], tmp_path: Path) -> None:
    port, d = seed4
    open_page(page, port)
    assert sorted(scene(page)["tracks"]) == ["sys:1", "sys:2", "sys:3", "sys:4"]  # the last frame, followed live
    times = get_json(f"http://127.0.0.1:{port}/api/history")["times"]
    first_conflict = next(e for e in d.events if e["event"] == "conflict")
    first_plan = next(e for e in d.events if e["event"] == "plan")
    assert first_conflict["time"] < first_plan["time"]
    before = times.index(first_conflict["time"]) - 1
    show(page, before, times[before])
    s = scene(page)
    assert sorted(s["tracks"]) == ["sys:1", "sys:2", "sys:3", "sys:4"] and s["highlighted"] == [] and s["plans"] == []
    k = times.index(first_conflict["time"])
    show(page, k, times[k])
    s = scene(page)
    assert s["highlighted"] == [[first_conflict["a"], first_conflict["b"]]] and s["cpa"] == 1
    assert s["plans"] == []  # predicted, not yet confirmed: nothing planned
    assert table(page) == [(first_conflict["a"], first_conflict["b"], "false")]
    k = times.index(first_plan["time"])
    show(page, k, times[k])
    s = scene(page)
    assert [sorted(p["uavs"]) for p in s["plans"]] == [sorted(first_plan["cluster"])]
    start = first_plan.get("start", first_plan["time"])
    assert s["plans"][0]["current_step"] == (None if times[k] < start else int((times[k] - start) // first_plan["step_s"]))
    assert table(page) == [(first_conflict["a"], first_conflict["b"], "true")]
    later = times.index(first_plan["time"] + 200)
    show(page, later, times[later])
    latest = [e for e in d.events if e["event"] == "plan" and e["time"] <= times[later]][-1]  # supersedes the others
    (drawn,) = scene(page)["plans"]
    assert sorted(drawn["uavs"]) == sorted(latest["cluster"])
    assert drawn["current_step"] == int((times[later] - latest.get("start", latest["time"])) // latest["step_s"]) > 0
    page.screenshot(path=str(tmp_path / "plan.png"))
    assert not page_errors, page_errors


def test_the_conflict_table_matches_the_json_events(page: Any, page_errors: list[str],
                                                    seed4: tuple[int, Daemon]) -> None:
    port, d = seed4
    open_page(page, port)
    times = get_json(f"http://127.0.0.1:{port}/api/history")["times"]
    changes = sorted({e["time"] for e in d.events if e["event"] in ("conflict", "conflict_cleared")})
    picks = sorted({times.index(t) for t in changes} | {times.index(t) - 1 for t in changes} | {len(times) - 1})
    rows_seen = 0
    for k in picks:
        show(page, k, times[k])
        rows = table(page)
        assert set(rows) == open_at(d.events, times[k]), times[k]
        assert len(rows) == len(set(rows))
        frame = page.evaluate("() => window.gcsView.frame")
        assert [(c["a"], c["b"]) for c in frame["conflicts"]] == [(a, b) for a, b, _ in rows]  # most urgent first
        rows_seen += len(rows)
    assert rows_seen >= 30 and len(picks) >= 12
    assert not page_errors, page_errors


def test_a_view_over_zenoh_shows_the_same_as_the_local_one(page: Any, page_errors: list[str],
                                                          tmp_path: Path) -> None:
    rport = free_port()
    with router_process(rport):
        endpoint = f"tcp/127.0.0.1:{rport}"
        vport, lport = free_port(), free_port()
        view = Daemon("view", "--connect", endpoint, "--station", "alpha", "--http", f"127.0.0.1:{vport}")
        station = None
        try:
            view.wait_log("view of station alpha", 30)
            time.sleep(1.0)  # its subscription reaches the router before the station publishes
            config = tmp_path / "alpha.toml"
            config.write_text(SEED4_CONFIG.read_text() + f'\n[zenoh]\nenabled = true\nstation = "alpha"\n'
                              f'connect = ["{endpoint}"]\nstate_queue = 200000\n')
            station = Daemon("replay", str(SEED4_TLOG), "--config", str(config), "--json", "--http",
                             f"127.0.0.1:{lport}")
            station.wait_log("the view stays up", 120)
            deadline = time.monotonic() + 60
            while get_json(f"http://127.0.0.1:{vport}/api/frame")["time"] < SEED4_END_S:
                assert time.monotonic() < deadline, "the remote view never reached the end of the replay"
                time.sleep(0.2)
            remote = page.context.new_page()
            try:
                open_page(page, lport)
                open_page(remote, vport)
                times = get_json(f"http://127.0.0.1:{lport}/api/history")["times"]
                assert get_json(f"http://127.0.0.1:{vport}/api/history")["times"] == times
                plan_t = [e["time"] for e in station.events if e["event"] == "plan"]
                for t in [times[0], *plan_t, times[len(times) // 2], times[-1]]:
                    k = times.index(t)
                    show(page, k, t)
                    show(remote, k, t)
                    assert scene(remote) == scene(page), t
                    assert table(remote) == table(page), t
                    assert remote.inner_text("#fleet tbody") == page.inner_text("#fleet tbody"), t
            finally:
                remote.close()
        finally:
            if station is not None:
                assert station.stop() == 0, "".join(station.err[-20:])
            assert view.stop() == 0, "".join(view.err[-20:])
    assert not page_errors, page_errors


def test_a_stalled_browser_slows_nothing(page: Any, page_errors: list[str], tmp_path: Path) -> None:
    """A browser that never reads, beside one that does, while a busy replay runs: the run's events are
    exactly those without a view, the stalled browser's frames are dropped (counted) and the reading
    browser is shown the run's last cycle.  (How long cycles take with and without it: bench/bench_view.py.)"""
    log, conf = tmp_path / "busy.tlog", tmp_path / "busy.toml"
    subprocess.run([sys.executable, "-m", "sitl_fixtures.airspace", "--tracks", "1500", "--duration-s", "30",
                    "--out", str(log), "--config-out", str(conf)], cwd=ROOT, check=True, capture_output=True)
    plain = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", str(log), "--config", str(conf), "--json"],
                           cwd=ROOT, check=True, capture_output=True, text=True)
    want = [json.loads(line) for line in plain.stdout.splitlines()]
    assert sum(e["event"] == "conflict" for e in want) > 100
    port = free_port()
    stalled = None
    d = Daemon("replay", str(log), "--config", str(conf), "--json", "--http", f"127.0.0.1:{port}", "--speed", "3")
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                stalled = browser_stalled(port)
                break
            except OSError:
                assert time.monotonic() < deadline, "".join(d.err[-20:])
                time.sleep(0.1)
        open_page(page, port)
        d.wait_log("the view stays up", 120)
        last = want[-1]["time"]
        page.wait_for_function("t => window.gcsView.following && Number(document.body.dataset.time) >= t",
                               arg=float(int(last)))
        assert page.evaluate("() => window.gcsView.framesReceived") > 5
    finally:
        if stalled is not None:
            stalled.close()
        assert d.stop() == 0, "".join(d.err[-20:])
    got = d.events
    assert got[:-1] == want[:-1]  # the same events, cycle for cycle
    summary = got[-1]
    assert {k: v for k, v in summary.items() if k != "counters"} == {k: v for k, v in want[-1].items()
                                                                      if k != "counters"}
    assert summary["counters"].get("view_frames_dropped", 0) > 0  # the stalled browser's, and only counted
    assert "view_cycles_dropped" not in summary["counters"]
    assert not page_errors, page_errors


def browser_stalled(port: int) -> Any:
    """A browser that asks for the frames and never reads them (a 4 kB receive buffer)."""
    import socket

    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    return s


def test_a_view_on_another_address_works_only_with_its_token(page: Any, page_errors: list[str]) -> None:
    port = free_port()
    token = "view-token-0123456789"
    d = Daemon("demo", "--replay", "--json", "--http", f"0.0.0.0:{port}", "--set", f"view.token={token}")
    try:
        d.wait_log("the view stays up", 120)
        assert any(f"?token={token}" in line for line in d.err)  # the URL to open, logged
        with pytest.raises(urllib.error.HTTPError) as err:
            get_json(f"http://127.0.0.1:{port}/api/frame")
        assert err.value.code == 401
        page.goto(f"http://127.0.0.1:{port}/?token={token}")
        page.wait_for_function("() => window.gcsView && window.gcsView.framesReceived > 0")
        assert sorted(scene(page)["tracks"]) == ["sys:1", "sys:2", "sys:3", "sys:4"]
    finally:
        assert d.stop() == 0, "".join(d.err[-20:])
    assert not page_errors, page_errors


def test_a_newcomer_watches_the_closed_loop_demo(page: Any, page_errors: list[str]) -> None:
    """``gcs demo --http``: it waits for the page, then the page shows the copters converging, the plan
    drawn and flown by vehicles under command, and all four handed back to their missions."""
    port = free_port()
    d = Daemon("demo", "--json", "--http", f"127.0.0.1:{port}", "--plot", "")
    seen: dict[str, set[Any]] = {"roles": set(), "plans": set(), "highlighted": set(), "modes": set()}
    try:
        d.wait_log("the demo starts when a browser connects", 60)
        assert not any(e["event"] == "track_new" for e in d.events)  # nothing runs before the page is open
        page.goto(f"http://127.0.0.1:{port}/")
        while not any("the view stays up" in line for line in d.err):
            assert d.proc.poll() is None, "".join(d.err[-20:])
            if page.evaluate("() => window.gcsView.frame !== null && window.gcsView.following"):
                f = page.evaluate("() => window.gcsView.frame")
                s = scene(page)
                seen["roles"] |= {t["role"] for t in f["tracks"]}
                seen["plans"] |= {tuple(sorted(p["uavs"])) for p in s["plans"]}
                seen["highlighted"] |= {tuple(h) for h in s["highlighted"]}
                seen["modes"] |= {(v["id"], v["mode"]) for v in f["fleet"]}
            time.sleep(0.25)
        page.wait_for_function("() => window.gcsView.following && window.gcsView.frame.fleet.length === 4")
        final = page.evaluate("() => window.gcsView.frame")
    finally:
        assert d.stop() == 0, "".join(d.err[-20:])
    plans = {tuple(sorted(e["cluster"])) for e in d.events if e["event"] == "plan"}
    assert plans and seen["plans"] <= plans and seen["plans"], (seen["plans"], plans)  # the plans, as drawn live
    assert {"fleet", "commanded"} <= seen["roles"]  # under command, then not
    assert {("sys:1", "GUIDED"), ("sys:1", "AUTO")} <= seen["modes"]
    assert seen["highlighted"]
    released = {e["vehicle"] for e in d.events if e["event"] == "release"}
    assert released == {"sys:1", "sys:2", "sys:3", "sys:4"}
    assert all(v["mode"] == "AUTO" and not v["commanded"] for v in final["fleet"])  # all handed back
    assert all(t["role"] == "fleet" for t in final["tracks"])
    assert not page_errors, page_errors
