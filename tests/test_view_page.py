"""The view's page alone in a real browser: fixture frames (docs/view.md) through ``page.route``, no back end.

The page's static files are served from ``adapters/web/static`` the way the server does (``/`` the page,
``/static/<file>``), ``events`` answers one or more ``frame`` server-sent events, ``api/frame`` and
``api/history`` the fixture history. What the page drew is read from ``window.gcsView.scene``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import pytest

from tests import browser

page = browser.page  # the pytest fixtures (a real browser page, its console errors)
page_errors = browser.page_errors

STATIC = Path(__file__).resolve().parent.parent / "adapters" / "web" / "static"
BASE = "http://gcs.test/"  # never resolved: every request is answered by the route below
T0 = 1700000042.0
SEPARATION_M = 30.0

Vec = tuple[float, float]


def _cpa(pa: Vec, va: Vec, pb: Vec, vb: Vec, sep_m: float) -> dict[str, Any]:
    """Straight-line closest approach of b relative to a, and when they come within ``sep_m``."""
    rx, ry = pb[0] - pa[0], pb[1] - pa[1]
    wx, wy = vb[0] - va[0], vb[1] - va[1]
    w2 = wx * wx + wy * wy
    t_cpa = max(0.0, -(rx * wx + ry * wy) / w2) if w2 > 0 else 0.0
    d_cpa = math.hypot(rx + wx * t_cpa, ry + wy * t_cpa)
    b, c = 2 * (rx * wx + ry * wy), rx * rx + ry * ry - sep_m * sep_m
    disc = math.sqrt(max(0.0, b * b - 4 * w2 * c))
    t_in, t_out = (-b - disc) / (2 * w2), (-b + disc) / (2 * w2)
    return {"t_in_s": round(t_in, 1), "t_out_s": round(t_out, 1), "t_cpa_s": round(t_cpa, 1),
            "d_cpa_m": round(d_cpa, 1),
            "cpa_a_m": [round(pa[0] + va[0] * t_cpa, 1), round(pa[1] + va[1] * t_cpa, 1)],
            "cpa_b_m": [round(pb[0] + vb[0] * t_cpa, 1), round(pb[1] + vb[1] * t_cpa, 1)]}


def _lerp_path(path: list[list[float]], start_s: float, step_s: float, t: float) -> Vec:
    k = (t - start_s) / step_s
    i = max(0, min(len(path) - 2, math.floor(k)))
    u = k - i
    a, b = path[i], path[i + 1]
    return a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u


def make_frame(seq: int = 42, time_s: float = T0, mode: str = "replay") -> dict[str, Any]:
    """Four copters: sys:1 and sys:2 under command, flying a plan around their head-on conflict
    (confirmed), sys:3 of the fleet and sys:4 (traffic) crossing (predicted); an alarm, the distances."""
    created, start = T0 - 13.0, T0 - 12.0
    step_s, steps = 6.0, 10
    lift = [0, 25, 50, 70, 80, 80, 70, 50, 25, 5, 0]
    path1 = [[-420.0 + 60.0 * k, 38.0 + lift[k]] for k in range(steps + 1)]
    path2 = [[420.0 - 60.0 * k, 42.0 - lift[k]] for k in range(steps + 1)]

    def p1(t: float) -> Vec:
        return (-420.0 + 10.0 * (t - start), 38.0) if t < start else _lerp_path(path1, start, step_s, t)

    def p2(t: float) -> Vec:
        return (420.0 - 10.0 * (t - start), 42.0) if t < start else _lerp_path(path2, start, step_s, t)

    def p3(t: float) -> Vec:
        return 250.0, -390.0 + 8.0 * (t - T0)

    def p4(t: float) -> Vec:
        return 520.0 - 8.0 * (t - T0), -112.0

    now = time_s
    where = {"sys:1": p1, "sys:2": p2, "sys:3": p3, "sys:4": p4}
    role = {"sys:1": "commanded", "sys:2": "commanded", "sys:3": "fleet", "sys:4": "traffic"}
    alt = {"sys:1": 60.0, "sys:2": 62.0, "sys:3": 45.0, "sys:4": 50.0}
    tracks = []
    vel: dict[str, Vec] = {}
    for tid, fn in where.items():
        (e, n), (e1, n1) = fn(now), fn(now + 0.5)
        vel[tid] = (round((e1 - e) * 2, 2), round((n1 - n) * 2, 2))
        tracks.append({
            "id": tid, "callsign": "SURVEY-3" if tid == "sys:3" else None,
            "east_m": round(e, 1), "north_m": round(n, 1), "alt_m": alt[tid],
            "vel_east_mps": vel[tid][0], "vel_north_mps": vel[tid][1],
            "source": "mavlink", "role": role[tid], "in_conflict": True,
            "trail_m": [[round(fn(now - k)[0], 1), round(fn(now - k)[1], 1)] for k in range(20, 0, -1)],
        })
    # the head-on pair's conflict is the one its plan resolves: predicted on their courses before the plan
    c12 = _cpa((-420.0 + 10.0 * (now - start), 38.0), (10.0, 0.0),
               (420.0 - 10.0 * (now - start), 42.0), (-10.0, 0.0), SEPARATION_M)
    c34 = _cpa(p3(now), vel["sys:3"], p4(now), vel["sys:4"], SEPARATION_M)
    conflicts = [{"a": "sys:1", "b": "sys:2", "confirmed": True, **c12, "since": created - 4.0},
                 {"a": "sys:3", "b": "sys:4", "confirmed": False, **c34, "since": T0 - 2.0}]
    conflicts.sort(key=lambda c: (c["t_in_s"], c["d_cpa_m"]))
    plan_id = f"sys:1+sys:2@{created:.3f}"
    current = math.floor((now - start) / step_s)
    series_t = [float(k) for k in range(int(now - created) + 1)]
    return {
        "kind": "frame", "schema": 1, "station": "gcs-north", "mode": mode, "time": now, "seq": seq,
        "origin": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 10.0},
        "view": {"range_rings_m": [100, 200, 300, 400, 500], "separation_m": SEPARATION_M,
                 "plan_separation_m": 45.0, "tile_url": None, "trail_s": 60.0},
        "sector": None,
        "tracks": tracks,
        "conflicts": conflicts,
        "plans": [{"id": plan_id, "cluster": ["sys:1", "sys:2"], "reason": "conflict", "feasible": True,
                   "start": start, "step_s": step_s, "steps": steps,
                   "current_step": current if 0 <= current < steps else (None if current < 0 else steps),
                   "uavs": [{"id": "sys:1", "path_m": path1}, {"id": "sys:2", "path_m": path2}]}],
        "alarms": [
            {"time": T0 - 90.0, "vehicle": "sys:3", "reason": "link_lost", "detail": "no heartbeat for 5 s"},
            {"time": T0 - 1.0, "vehicle": "sys:2", "reason": "off_plan",
             "detail": "velocity 3.1 m/s off its setpoint for 3 cycles: replanning the others around it; "
                       "it is told to keep its velocity"},
        ],
        "fleet": [
            {"id": "sys:1", "sysid": 1, "mode": "GUIDED", "autopilot": "ardupilot", "commanded": True,
             "link": "tcp:127.0.0.1:5760"},
            {"id": "sys:2", "sysid": 2, "mode": "GUIDED", "autopilot": "ardupilot", "commanded": True,
             "link": "tcp:127.0.0.1:5770"},
            {"id": "sys:3", "sysid": 3, "mode": "AUTO", "autopilot": "px4", "commanded": False,
             "link": "udp:0.0.0.0:14550"},
        ],
        "distances": {
            "cluster": ["sys:1", "sys:2"], "plan": plan_id, "t0": created, "separation_m": 45.0, "alert_m": 30.0,
            "series": [{"a": "sys:1", "b": "sys:2", "t_s": series_t,
                        "d_m": [round(math.dist(p1(created + t), p2(created + t)), 1) for t in series_t]}],
            "planned": [{"a": "sys:1", "b": "sys:2",
                         "t_s": [start - created + step_s * k for k in range(steps + 1)],
                         "d_m": [round(math.dist(path1[k], path2[k]), 1) for k in range(steps + 1)]}],
        },
        "health": {"cycle_s": 1.0, "tracks": 4, "conflicts": 2, "cycles": seq},
        "counters": {},
    }


def make_history(n: int = 3, mode: str = "replay") -> list[dict[str, Any]]:
    """``n`` consecutive frames, one a second, the last at seq 42 + n - 1."""
    return [make_frame(seq=42 + i, time_s=T0 + i, mode=mode) for i in range(n)]


def serve(pg: Any, history: list[dict[str, Any]], stream: list[dict[str, Any]] | None = None,
          requests: list[str] | None = None, first: int = 0) -> None:
    """Answer the page's requests: static files, ``events`` (the ``stream`` frames), ``api/*`` (``history``,
    its oldest frame's index ``first``, as a bounded history that has dropped older frames)."""
    stream = history if stream is None else stream

    def handle(route: Any) -> None:
        url = route.request.url
        if requests is not None:
            requests.append(url)
        parts = urlsplit(url)
        path = parts.path
        query = parse_qs(parts.query)
        if path == "/":
            route.fulfill(status=200, content_type="text/html; charset=utf-8",
                          body=(STATIC / "index.html").read_bytes())
        elif path.startswith("/static/") and (STATIC / path[len("/static/"):]).is_file():
            name = path[len("/static/"):]
            ctype = {"js": "text/javascript", "css": "text/css"}.get(name.rsplit(".", 1)[-1], "text/plain")
            route.fulfill(status=200, content_type=ctype, body=(STATIC / name).read_bytes())
        elif path == "/events":
            body = "retry: 600000\n\n" + "".join(f"event: frame\ndata: {json.dumps(f)}\n\n" for f in stream)
            route.fulfill(status=200, content_type="text/event-stream", body=body,
                          headers={"Cache-Control": "no-store"})
        elif path == "/api/history":
            route.fulfill(status=200, content_type="application/json",
                          body=json.dumps({"first": first, "times": [f["time"] for f in history]}))
        elif path == "/api/frame":
            k = int(query["i"][0]) - first if "i" in query else len(history) - 1
            if 0 <= k < len(history):
                route.fulfill(status=200, content_type="application/json", body=json.dumps(history[k]))
            else:
                route.fulfill(status=404, body="no such frame\n")
        else:
            route.fulfill(status=404, body="")

    pg.route("http://gcs.test/**", handle)


def open_page(pg: Any, history: list[dict[str, Any]], query: str = "", **kw: Any) -> None:
    serve(pg, history, **kw)
    pg.goto(BASE + query)
    last = history[-1] if kw.get("stream") is None else kw["stream"][-1]
    pg.wait_for_function("s => document.body.dataset.seq === s", arg=str(last["seq"]))


def scene(pg: Any) -> dict[str, Any]:
    return pg.evaluate("window.gcsView.scene")


def test_the_page_draws_the_frame(page: Any, page_errors: list[str]) -> None:
    history = make_history(1)
    frame = history[-1]
    open_page(page, history)
    s = scene(page)
    assert sorted(s["tracks"]) == ["sys:1", "sys:2", "sys:3", "sys:4"]
    assert s["highlighted"] == [[c["a"], c["b"]] for c in frame["conflicts"]]
    assert s["cpa"] == len(frame["conflicts"]) == 2
    assert s["plans"] == [{"id": frame["plans"][0]["id"], "uavs": ["sys:1", "sys:2"], "current_step": 2}]
    assert page.evaluate("window.gcsView.frame.seq") == frame["seq"]
    assert page.evaluate("document.body.dataset.time") == str(frame["time"]).removesuffix(".0")
    assert page.evaluate("window.gcsView.framesReceived") == 1
    assert page.evaluate("window.gcsView.following") is True
    assert page_errors == []


def test_conflict_and_fleet_tables_follow_the_frame(page: Any, page_errors: list[str]) -> None:
    history = make_history(1)
    frame = history[-1]
    open_page(page, history)
    rows = page.eval_on_selector_all(
        "#conflicts tbody tr", "rs => rs.map(r => [r.dataset.a, r.dataset.b, r.dataset.confirmed, r.className])")
    assert [r[:3] for r in rows] == [[c["a"], c["b"], "true" if c["confirmed"] else "false"]
                                     for c in frame["conflicts"]]
    assert rows[0][2] == "true" and rows[0][3] == "urgent"
    assert page.inner_text("#conflicts tbody tr:first-child").startswith("sys:1 – sys:2\tCONFIRMED")
    fleet = page.eval_on_selector_all("#fleet tbody tr", "rs => rs.map(r => [r.dataset.id, r.innerText])")
    assert [f[0] for f in fleet] == ["sys:1", "sys:2", "sys:3"]
    assert "UNDER COMMAND" in fleet[0][1] and "UNDER COMMAND" not in fleet[2][1]
    assert page.inner_text("#n-tracks") == "4" and page.inner_text("#n-conflicts") == "2"
    assert page.inner_text("#mode") == "REPLAY"
    assert page.inner_text("#time") == "22:14:02"  # 1700000042 UTC
    assert page_errors == []


def test_the_alarm_banner_shows_the_recent_alarm_until_dismissed(page: Any, page_errors: list[str]) -> None:
    open_page(page, make_history(1))
    assert page.is_visible("#alarm-banner")
    assert scene(page)["alarms"] == 1  # the alarm 90 s old is not shown
    text = page.inner_text("#alarm-banner")
    assert "sys:2" in text and "OFF PLAN" in text.upper() and "link" not in text.lower()
    page.click("#alarm-dismiss")
    assert not page.is_visible("#alarm-banner")
    assert scene(page)["alarms"] == 0
    page.click("#alarm-count")  # the header's alarm count shows them again
    assert page.is_visible("#alarm-banner")
    later = make_frame(seq=50, time_s=T0 + 120.0)  # two minutes on: the alarm seen fresh stays until dismissed
    later["alarms"] = make_frame()["alarms"]
    page.evaluate("f => window.gcsView.render(f)", later)
    assert scene(page)["alarms"] == 1 and page.is_visible("#alarm-banner")
    page.click("#alarm-dismiss")
    assert scene(page)["alarms"] == 0 and not page.is_visible("#alarm-banner")
    newer = dict(later, seq=51, alarms=[*later["alarms"], {"time": T0 + 119.0, "vehicle": "sys:1", "reason": "link_lost",
                                                          "detail": "no heartbeat for 5 s"}])
    page.evaluate("f => window.gcsView.render(f)", newer)  # a new alarm shows, the dismissed ones stay hidden
    assert scene(page)["alarms"] == 1 and "sys:1" in page.inner_text("#alarm-banner")
    assert page_errors == []


def test_hover_zoom_and_fit(page: Any, page_errors: list[str]) -> None:
    open_page(page, make_history(1))
    box = page.locator("#plan").bounding_box()
    xy = page.evaluate("() => window.gcsView.toScreen(250, -390)")  # sys:3
    page.mouse.move(box["x"] + xy["x"] + 2, box["y"] + xy["y"] + 1)
    page.wait_for_selector("#hover:not([hidden])")
    assert "SURVEY-3" in page.inner_text("#hover") and "fleet" in page.inner_text("#hover")
    before = page.evaluate("() => window.gcsView.toScreen(0, 0)")
    page.mouse.wheel(0, -600)
    page.wait_for_function("b => window.gcsView.toScreen(0, 0).x !== b.x", arg=before)
    xy2 = page.evaluate("() => window.gcsView.toScreen(250, -390)")
    assert abs(xy2["x"] - xy["x"]) < 6 and abs(xy2["y"] - xy["y"]) < 6  # zoomed about the cursor
    assert len(scene(page)["tracks"]) < 4  # sys:1 and sys:2 are out of the zoomed view
    page.click("#fit")
    assert sorted(scene(page)["tracks"]) == ["sys:1", "sys:2", "sys:3", "sys:4"]
    assert page_errors == []


def test_render_hook_and_no_cluster(page: Any, page_errors: list[str]) -> None:
    open_page(page, make_history(1))
    frame = make_frame(seq=99)
    frame["conflicts"], frame["plans"], frame["alarms"], frame["distances"] = [], [], [], None
    frame["tracks"] = frame["tracks"][2:]
    page.evaluate("f => window.gcsView.render(f)", frame)
    s = scene(page)
    assert sorted(s["tracks"]) == ["sys:3", "sys:4"]
    assert (s["highlighted"], s["cpa"], s["plans"], s["alarms"]) == ([], 0, [], 0)
    assert page.evaluate("window.gcsView.frame.seq") == 99
    assert page.evaluate("document.body.dataset.seq") == "99"
    assert not page.is_visible("#alarm-banner")
    assert page.eval_on_selector_all("#conflicts tbody tr", "rs => rs.length") == 0
    assert page_errors == []


def test_sparse_and_odd_frames_render_without_errors(page: Any, page_errors: list[str]) -> None:
    open_page(page, make_history(1))
    odd = [
        {"kind": "frame", "schema": 1, "time": T0 + 5, "seq": 1},
        {"kind": "frame", "schema": 1, "time": T0 + 6, "seq": 2, "mode": "live", "origin": None, "view": {},
         "sector": {"polygon_m": [[-50, -50], [50, -50], [50, 50]]}, "tracks": [
             {"id": "sys:9", "east_m": 1.0, "north_m": 2.0, "role": "fleet", "callsign": "<b>x</b>",
              "vel_east_mps": None, "vel_north_mps": None, "alt_m": None, "trail_m": None}],
         "conflicts": [{"a": "sys:9", "b": "icao:ABCDEF", "confirmed": True, "t_in_s": -3.0}],
         "plans": [{"id": "p", "uavs": [{"id": "sys:9", "path_m": []}], "current_step": None}],
         "alarms": [{"time": T0 + 6, "vehicle": None, "reason": "infeasible", "detail": "<i>no plan</i>"}],
         "fleet": [{"id": "sys:9"}], "distances": {"series": [], "planned": []}, "health": {}},
        {"kind": "frame", "schema": 1, "time": T0 + 7, "seq": 3, "tracks": [None, 3], "conflicts": [None],
         "plans": [None, {"uavs": [None]}], "alarms": [None], "fleet": [None],
         "distances": {"series": [None, {"t_s": [0, 1], "d_m": [None, 5]}], "planned": [None]}},
    ]
    for f in odd:
        page.evaluate("f => window.gcsView.render(f)", f)
        assert page.evaluate("document.body.dataset.seq") == str(f["seq"])
        s = scene(page)
        if f["seq"] == 2:
            assert s["tracks"] == ["sys:9"] and s["highlighted"] == [] and s["alarms"] == 1
            assert s["plans"] == [{"id": "p", "uavs": [], "current_step": None}]
            assert page.inner_text("#conflicts tbody tr").split("\t")[2] == "INSIDE"
            assert "<i>no plan</i>" in page.inner_text("#alarm-banner")  # text, never markup
    assert page_errors == []


def test_the_slider_shows_history_and_live_resumes(page: Any, page_errors: list[str]) -> None:
    history = make_history(3)
    requests: list[str] = []
    open_page(page, history, query="?token=s3cret", requests=requests)
    assert page.evaluate("window.gcsView.framesReceived") == 3
    assert page.is_visible("#slider")
    page.wait_for_function("() => document.getElementById('slider').max === '2'")
    page.fill("#slider", "0")  # fires input
    page.wait_for_function("() => document.body.dataset.seq === '42'")
    assert page.evaluate("window.gcsView.following") is False
    assert page.is_visible("#paused")
    page.click("#live")
    assert page.evaluate("document.body.dataset.seq") == "44"
    assert page.evaluate("window.gcsView.following") is True
    api = [u for u in requests if "/static/" not in u and urlsplit(u).path != "/"]
    assert any("/api/frame?i=0&token=s3cret" in u for u in api), api
    assert api and all("token=s3cret" in u for u in api), api
    assert page_errors == []


def test_the_slider_uses_the_history_indices_of_a_bounded_history(page: Any, page_errors: list[str]) -> None:
    history = make_history(3, mode="remote")
    requests: list[str] = []
    open_page(page, history, requests=requests, first=100)
    page.wait_for_function("() => document.getElementById('slider').min === '100'")
    assert page.eval_on_selector("#slider", "s => [s.min, s.max, s.value]") == ["100", "102", "102"]
    page.fill("#slider", "101")
    page.wait_for_function("() => document.body.dataset.seq === '43'")
    assert any(u.endswith("/api/frame?i=101") for u in requests), requests
    assert page.inner_text("#mode") == "REMOTE"
    page.click("#live")
    assert page.evaluate("document.body.dataset.seq") == "44"
    assert page_errors == []


def test_five_thousand_tracks_render_as_dots(page: Any, page_errors: list[str]) -> None:
    open_page(page, make_history(1))
    ms = page.evaluate("""() => {
        const f = structuredClone(window.gcsView.frame);
        const base = f.tracks[3];
        for (let i = 0; i < 5000; i++) {
            const a = i * 2.399963, r = 60 + 440 * Math.sqrt(i / 5000);
            f.tracks.push({...base, id: `icao:${(0x100000 + i).toString(16).toUpperCase()}`,
                           east_m: r * Math.cos(a), north_m: r * Math.sin(a), in_conflict: false,
                           role: "traffic", trail_m: [[0, 0], [1, 1]]});
        }
        const t = performance.now();
        window.gcsView.render(f);
        return performance.now() - t;
    }""")
    assert len(scene(page)["tracks"]) == 5004
    assert ms < 1500, ms  # typically ~50 ms; generous for a loaded 2-core CI machine
    assert page_errors == []


def test_a_missing_chromium_fails_not_skips(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(browser, "CHROMIUM", Path("/nonexistent/chromium"))
    with pytest.raises(pytest.fail.Exception, match="chromium"):
        browser.require_chromium()
