"""Sectors (gcs/sectors.py): the geometry, the claim rule, and the split of a busy airspace.

The split tests replay one busy log through one whole-airspace daemon and through four
sector daemons (in process here; as four processes behind a real Zenoh router in the slow
test) and compare their conflict events, pair for pair.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.output import JsonLinesSink
from adapters.runner import replay
from gcs.config import ConfigError, load_config
from gcs.counters import Counters
from gcs.detection import DetectionParams
from gcs.geodesy import LocalFrame
from gcs.model import PositionReport, Source
from gcs.monitor import Monitor
from gcs.sectors import Sector, SectorSplit, sector_vertices_deg
from sitl_fixtures.airspace import STATION, busy_airspace, config_toml, quadrant_sectors
from sitl_fixtures.record import record_tlog
from tests import simproc

ROOT = Path(__file__).resolve().parents[1]
SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


# -- geometry -------------------------------------------------------------------------------
def test_contains_a_square_and_a_concave_polygon() -> None:
    sq = Sector(SQUARE)
    pts = np.array([[5.0, 5.0], [-1.0, 5.0], [11.0, 5.0], [5.0, -0.1], [5.0, 10.1], [0.5, 9.5]])
    assert sq.contains(pts).tolist() == [True, False, False, False, False, True]
    # A "U": the notch between the arms is outside.
    u = Sector(np.array([[0, 0], [9, 0], [9, 9], [6, 9], [6, 3], [3, 3], [3, 9], [0, 9]], dtype=float))
    assert u.contains(np.array([[1.5, 6.0], [4.5, 6.0], [7.5, 6.0], [4.5, 1.5]])).tolist() == [True, False, True, True]


def test_points_on_a_shared_edge_belong_to_exactly_one_side() -> None:
    rng = np.random.default_rng(3)
    # Two quadrilaterals sharing a slanted edge, listed in opposite directions.
    p, q = np.array([3.3, -1.7]), np.array([6.1, 12.9])
    left = Sector(np.array([[-5.0, -2.0], p, q, [-4.0, 13.0]]))
    right = Sector(np.array([p, [15.0, -3.0], [14.0, 14.0], q]))
    t = rng.uniform(0.0, 1.0, 5000)
    on_edge = p + t[:, None] * (q - p)
    jitter = on_edge + rng.normal(0.0, 1e-9, on_edge.shape)
    for pts in (on_edge, jitter, np.array([p, q])):
        both = left.contains(pts).astype(int) + right.contains(pts).astype(int)
        inside_hull = (pts[:, 1] >= -1.7) & (pts[:, 1] < 12.9)
        assert (both[inside_hull] == 1).all()


def test_four_quadrant_boxes_tile_the_airspace() -> None:
    frame = LocalFrame(STATION.lat_deg, STATION.lon_deg, STATION.alt_m)
    sectors = [Sector.from_config(box, frame) for _, box in quadrant_sectors()]
    rng = np.random.default_rng(7)
    pts = np.vstack([rng.uniform(-30_000.0, 30_000.0, (20_000, 2)),
                     np.column_stack([rng.uniform(-30_000, 30_000, 500), np.zeros(500)]),  # on the borders
                     np.column_stack([np.zeros(500), rng.uniform(-30_000, 30_000, 500)]), [[0.0, 0.0]]])
    owners = sum(s.contains(pts).astype(int) for s in sectors)
    assert (owners == 1).all()


def test_distance_matches_a_dense_sampling_of_the_edges() -> None:
    rng = np.random.default_rng(11)
    poly = np.array([[0.0, 0.0], [8.0, -2.0], [12.0, 6.0], [5.0, 4.0], [1.0, 9.0]])
    sec = Sector(poly)
    pts = rng.uniform(-10.0, 25.0, (300, 2))
    s = np.linspace(0.0, 1.0, 20001)
    edges = np.vstack([a + s[:, None] * (b - a) for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)])
    brute = np.sqrt(((pts[:, None, :] - edges[None]) ** 2).sum(axis=2)).min(axis=1)
    d = sec.distance_m(pts)
    inside = sec.contains(pts)
    assert (d[inside] == 0.0).all() and inside.any() and (~inside).any()
    np.testing.assert_allclose(d[~inside], brute[~inside], atol=1e-3)


def test_degenerate_sectors_are_refused() -> None:
    with pytest.raises(ValueError, match="3 or more"):
        Sector(np.array([[0.0, 0.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="finite"):
        Sector(np.array([[0.0, 0.0], [1.0, math.nan], [2.0, 0.0]]))
    zero_area = Sector(np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]))  # a flat polygon contains nothing
    assert not zero_area.contains(np.array([[2.0, 0.0], [5.0, 1e-12]])).any()


@pytest.mark.parametrize(("value", "message"), [
    ("[47.0, 8.0, 48.0]", "got 3 numbers"),
    ("[47.0, 8.0, 48.0, 9.0, 49.0]", "got 5 numbers"),
    ("[48.0, 8.0, 47.0, 9.0]", "lat_min < lat_max"),
    ("[47.0, 8.0, 91.0, 9.0, 47.5, 9.5]", "vertex 1 (91.0, 9.0)"),
])
def test_bad_sector_config_names_the_problem(value: str, message: str) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.sector_deg") as err:
        load_config(overrides=[f"zenoh.sector_deg={value}"])
    assert message in str(err.value)


def test_box_and_polygon_configs() -> None:
    box = load_config(overrides=["zenoh.sector_deg=[47.0, 8.0, 48.0, 9.0]"]).zenoh.sector_deg
    assert sector_vertices_deg(box) == [(47.0, 8.0), (47.0, 9.0), (48.0, 9.0), (48.0, 8.0)]
    poly = load_config("[zenoh]\nsector_deg = [47.0, 8.0, 47.5, 9.0, 48.0, 8.2]\nsector_margin_m = 2500\n").zenoh
    assert sector_vertices_deg(poly.sector_deg) == [(47.0, 8.0), (47.5, 9.0), (48.0, 8.2)]
    assert poly.sector_margin_m == 2500.0


# -- the claim rule, on two tracks ----------------------------------------------------------
def _two_track_monitor(sector: tuple[float, ...], margin: float | None = None,
                       timeout_s: float | None = None) -> Monitor:
    text = config_toml(sector, "x") + (f"sector_margin_m = {margin}\n" if margin is not None else "")
    sets = [] if timeout_s is None else [f"detection.track_timeout_s={timeout_s}"]
    return Monitor(load_config(text, overrides=sets), Counters())


def _fly(monitors: list[Monitor], seconds: int, churn: bool = False) -> list[list[dict[str, Any]]]:
    """Two ADS-B tracks converging head-on across the east-west border at the station's latitude:
    icao:000001 (the lower id) flies north from the south, icao:000002 south from the north,
    slightly offset in east, level.  Both cross the border during the conflict.  ``churn``: also,
    every second, a pair of new tracks in conflict near the border that report once and time out."""
    frame = LocalFrame(STATION.lat_deg, STATION.lon_deg, STATION.alt_m)
    t0 = 1_760_000_000.0
    out: list[list[dict[str, Any]]] = [[] for _ in monitors]
    for k in range(seconds):
        t = t0 + k
        tracks = {"icao:000001": (200.0, -9000.0, 40.0), "icao:000002": (0.0, 9000.0, -40.0)}
        if churn:
            tracks |= {f"icao:{0x100000 + 2 * k:06X}": (3000.0, 30.0 * (k % 7) - 100.0 - 40.0 * k, 40.0),
                       f"icao:{0x100001 + 2 * k:06X}": (3100.0, 30.0 * (k % 7) + 100.0 - 40.0 * k, -40.0)}
        for tid, (e0, n0, vn) in tracks.items():
            lat, lon, _ = frame.to_geodetic(np.array([e0]), np.array([n0 + vn * k]), np.array([900.0]))
            rep = PositionReport(tid, t, float(lat[0]), float(lon[0]), 900.0, vn, 0.0, 0.0, Source.ADSB)
            for m in monitors:
                m.ingest(rep)
        for m, got in zip(monitors, out, strict=True):
            got.extend(e.to_dict() for e in m.cycle(t + 0.5).events if e.to_dict()["event"].startswith("conflict"))
    return out


def test_a_conflict_across_a_border_is_reported_once_by_the_owner_of_its_lower_id() -> None:
    _, (_, se), _, (_, ne) = quadrant_sectors()
    whole = Monitor(load_config(config_toml()), Counters())
    south, north = _two_track_monitor(se), _two_track_monitor(ne)  # both tracks fly at east 0..200 m
    single, s_ev, n_ev = _fly([whole, south, north], 400)
    kinds = [e["event"] for e in single]
    assert "conflict" in kinds and kinds[-1] == "conflict_cleared"
    assert s_ev == single  # icao:000001 was in the south when the conflict began: the south reports all of it
    assert n_ev == []
    split = south.split
    assert split is not None and not split.owned  # cleared, so no longer held


def test_track_numbers_are_renumbered_as_tracks_come_and_go(monkeypatch: pytest.MonkeyPatch) -> None:
    import gcs.sectors

    monkeypatch.setattr(gcs.sectors, "RENUMBER_SLACK", 0)
    _, (_, se), _, (_, ne) = quadrant_sectors()
    whole = Monitor(load_config(config_toml(), overrides=["detection.track_timeout_s=1.5"]), Counters())
    parts = [_two_track_monitor(box, timeout_s=1.5) for box in (se, ne)]
    single, *got = _fly([whole, *parts], 300, churn=True)
    assert sum(e["event"] == "conflict" for e in single) > 100  # the churn's pairs conflict too
    assert Counter(json.dumps(e) for evs in got for e in evs) == Counter(json.dumps(e) for e in single)
    for m in parts:
        assert m.split is not None and len(m.split._num) < 40  # renumbered: not one number per track ever seen


def test_without_the_margin_the_split_misses_the_conflict() -> None:
    _, (_, se), _, (_, ne) = quadrant_sectors()
    south, north = _two_track_monitor(se, margin=0.0), _two_track_monitor(ne, margin=0.0)
    s_ev, n_ev = _fly([south, north], 400)
    assert s_ev == [] and n_ev == []  # each sees only its own track until they are too close to matter


def test_the_automatic_margin_is_r_ta_for_slow_tracks() -> None:
    params = DetectionParams(500.0, 100.0, 120.0, 60.0, 10.0)
    split = SectorSplit(Sector(SQUARE * 1000.0), params, cycle_s=1.0)
    frame = LocalFrame(STATION.lat_deg, STATION.lon_deg, STATION.alt_m)
    m = Monitor(load_config(config_toml((47.0, 8.0, 48.0, 9.0), "x")), Counters())
    t = 1_760_000_000.0
    for k, v in enumerate((0.0, 30.0, 60.0)):
        lat, lon, _ = frame.to_geodetic(np.array([1000.0 * k]), np.array([0.0]), np.array([900.0]))
        m.ingest(PositionReport(f"icao:00000{k}", t, float(lat[0]), float(lon[0]), 900.0, 0.0, v, 0.0, Source.ADSB))
    snap = m.store.snapshot(t)
    r_ta = params.screen_radius_m
    margins = split.margins_m(snap)
    # s_ref = v_mh: a track at v_mh gets R_TA (plus two cycles of travel, 5 % and 50 m); slower ones less.
    assert margins[2] == pytest.approx((r_ta + 2.0 * 120.0) * 1.05 + 50.0)
    assert margins[0] < margins[1] < margins[2]


# -- the split of a busy airspace ----------------------------------------------------------
def _conflict_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith('{"event": "conflict')]


def _replay_json(tlog: Path, toml: str) -> str:
    out = io.StringIO()
    replay(tlog, load_config(toml), Counters(), [JsonLinesSink(out)])
    return out.getvalue()


def test_four_sectors_equal_one_daemon_pair_for_pair(tmp_path: Path) -> None:
    tlog = tmp_path / "busy.tlog"
    record_tlog(busy_airspace(600, seed=5, duration_s=50.0), tlog)
    whole = _conflict_lines(_replay_json(tlog, config_toml()))
    parts = {name: _conflict_lines(_replay_json(tlog, config_toml(box, name))) for name, box in quadrant_sectors()}
    assert len(whole) > 200 and all(parts.values())
    union = Counter(line for lines in parts.values() for line in lines)
    assert union == Counter(whole)  # each event once, by exactly one daemon
    # ... and in the same order per pair.
    def per_pair(lines: list[str]) -> dict[tuple[str, str], list[str]]:
        out: dict[tuple[str, str], list[str]] = {}
        for line in lines:
            d = json.loads(line)
            out.setdefault((d["a"], d["b"]), []).append(line)
        return out
    merged: dict[tuple[str, str], list[str]] = {}
    for lines in parts.values():
        for pair, evs in per_pair(lines).items():
            assert pair not in merged  # a pair's whole life is reported by one daemon
            merged[pair] = evs
    assert merged == per_pair(whole)


def _collect_events(port: int, into: list[str], ready: threading.Event, stop: threading.Event) -> None:
    """A Zenoh subscriber to every station's events, in this process (a thread), until ``stop``."""
    import zenoh

    from adapters.zenoh_session import open_session
    from gcs.config import ZenohConfig

    lock = threading.Lock()
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        def got(sample: zenoh.Sample) -> None:
            text = sample.payload.to_string()
            if text.startswith('{"event": "conflict'):
                with lock:
                    into.append(text)
        sub = session.declare_subscriber("gcs/*/events", got)
        try:
            ready.set()
            stop.wait()
        finally:
            sub.undeclare()
    finally:
        session.close()


@pytest.mark.slow
def test_busy_5000_track_split_over_four_daemon_processes_and_a_router(tmp_path: Path) -> None:
    """The issue's demonstration: 5,000 busy tracks, four sector daemons (own processes) publishing
    over one router, their conflicts collected from Zenoh, equal to one daemon's --json."""
    tlog = tmp_path / "busy5000.tlog"
    record_tlog(busy_airspace(5000, seed=1, duration_s=40.0), tlog)
    whole_cfg = tmp_path / "whole.gcs.toml"
    whole_cfg.write_text(config_toml())
    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    got: list[str] = []
    ready, stop = threading.Event(), threading.Event()
    with simproc.router_process(port):
        collector = threading.Thread(target=_collect_events, args=(port, got, ready, stop), daemon=True)
        collector.start()
        assert ready.wait(15.0)
        procs = []
        for name, box in quadrant_sectors():
            cfg = tmp_path / f"{name}.gcs.toml"
            cfg.write_text(config_toml(box, name, {"enabled": True, "connect": (endpoint,), "state_queue": 2000}))
            procs.append(subprocess.Popen([sys.executable, "-m", "adapters.cli", "replay", str(tlog), "--config",
                                           str(cfg), "--json"], cwd=ROOT, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
        whole = subprocess.run([sys.executable, "-m", "adapters.cli", "replay", str(tlog), "--config", str(whole_cfg),
                                "--json"], cwd=ROOT, capture_output=True, text=True, timeout=600)
        outs = [p.communicate(timeout=600) for p in procs]
        stop.set()
        collector.join(15.0)
    assert whole.returncode == 0, whole.stderr[-2000:]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-2000:]
    single = _conflict_lines(whole.stdout)
    assert len(single) > 5000
    stdout_union = Counter(line for out, _ in outs for line in _conflict_lines(out))
    assert stdout_union == Counter(single)
    assert Counter(got) == Counter(single)  # what arrived over Zenoh, from the four stations
