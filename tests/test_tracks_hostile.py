"""gcs.tracks against hostile reports (issue 7): the auto origin, out-of-range reports, lagging clocks, floods.

Everything runs on real PositionReports through the real TrackStore and Monitor (no mocks).
"""

from __future__ import annotations

import gc
import logging
import math
import tracemalloc

import numpy as np
import pytest

from gcs.config import Config, DetectionConfig, FleetConfig, InputConfig, StationConfig
from gcs.counters import Counters
from gcs.detection import DetectionParams, detect
from gcs.events import ConflictEvent, Event, TrackEvent
from gcs.geodesy import LocalFrame, great_circle_m
from gcs.model import PositionReport, Source, adsb_track_id, vehicle_track_id
from gcs.monitor import Monitor
from gcs.resolution import PlanEvent, ResolutionHandler
from gcs.tracks import HOLD_MAX_REPORTS, MAX_TRACKS, TrackStore

T0 = 1_700_000_000.0
HOME = (45.0, 7.0)
HOME_FRAME = LocalFrame(*HOME, 0.0)
STATION = StationConfig(lat_deg=HOME[0], lon_deg=HOME[1], alt_m=0.0)
AUTO = StationConfig(alt_m=0.0)  # auto origin, auto_origin_reports = 5 (the default)


def pos(track_id: str, t: float, lat: float, lon: float, alt_m: float = 100.0,
        vel_ne: tuple[float, float] = (0.0, 0.0)) -> PositionReport:
    source = Source.ADSB if track_id.startswith("icao:") else Source.GLOBAL_POSITION
    return PositionReport(track_id, t, lat, lon, alt_m, vel_ne[0], vel_ne[1], 0.0, source)


def enu_report(frame: LocalFrame, track_id: str, t: float, east_m: float, north_m: float, alt_m: float = 100.0,
               vel_en: tuple[float, float] = (0.0, 0.0)) -> PositionReport:
    """A report of the point (east, north) of ``frame`` with the velocity (east, north) on ``frame``'s axes."""
    lat, lon = frame.geodetic_at_altitude(east_m, north_m, alt_m)
    vn, ve, _ = frame.velocity_from_frame(lat, lon, vel_en[0], vel_en[1], 0.0)
    return pos(track_id, t, float(lat), float(lon), alt_m, (float(vn), float(ve)))


def track_events(events: list[Event], track_id: str) -> list[str]:
    return [e.kind for e in events if isinstance(e, TrackEvent) and e.track_id == track_id]


# -- the auto origin -------------------------------------------------------------------


def test_one_far_report_first_does_not_set_the_origin(caplog: pytest.LogCaptureFixture) -> None:
    counters = Counters()
    store = TrackStore(AUTO, 10.0, counters)
    assert store.ingest(pos("icao:ABCDEF", T0, 0.0, 98.5))  # held, not yet judged
    assert store.frame is None and store.held == 1
    with caplog.at_level(logging.INFO, logger="gcs.tracks"):
        for k in range(5):
            assert store.ingest(pos("sys:1", T0 + 0.2 * k, 45.0, 7.0))
    assert store.frame is not None and (store.frame.lat_deg, store.frame.lon_deg) == HOME
    assert store.held == 0
    assert "sys:1" in store and "icao:ABCDEF" not in store
    assert store.info("sys:1").reports == 5  # every held report of the vehicle was ingested
    assert counters["out_of_range"] == 1
    origin_lines = [r.getMessage() for r in caplog.records if "origin" in r.getMessage()]
    assert len(origin_lines) == 1 and "sys:1" in origin_lines[0]
    assert "5 of the 6 reports held" in origin_lines[0] and "1 out of range" in origin_lines[0]
    far = [r.getMessage() for r in caplog.records if "out_of_range" in r.getMessage()]
    assert far and "icao:ABCDEF" in far[0] and " km from the station" in far[0]
    distance_km = great_circle_m(*HOME, 0.0, 98.5) / 1000.0
    assert f"{distance_km:.1f} km" in far[0]


def test_a_lone_vehicle_sets_the_origin_after_five_reports() -> None:
    store = TrackStore(AUTO, 10.0, Counters())
    for k in range(4):
        store.ingest(pos("sys:1", T0 + k, 45.0 + 1e-5 * k, 7.0))
        assert store.frame is None and store.held == k + 1
        assert len(store.snapshot(T0 + k)) == 0  # held: not in detection yet
    store.ingest(pos("sys:1", T0 + 4.0, 45.0 + 4e-5, 7.0))
    assert store.frame is not None and store.held == 0
    assert store.frame.lat_deg == pytest.approx(45.0 + 2e-5)  # the medoid of the five: the middle one
    assert store.info("sys:1").reports == 5
    assert store.snapshot(T0 + 4.0).ids == ("sys:1",)


def test_a_stray_report_within_range_of_the_group_is_not_the_origin() -> None:
    store = TrackStore(AUTO, 10.0, Counters())
    store.ingest(pos("icao:000001", T0, 45.0, 9.0))  # 157 km east of the vehicles: in range, but at the edge
    for k in range(4):
        store.ingest(pos(f"sys:{k + 1}", T0 + 0.1 * k, 45.0, 7.0 + 1e-4 * k))
    assert store.frame is not None
    assert 7.0 <= store.frame.lon_deg <= 7.0003 and store.frame.lat_deg == 45.0  # a vehicle (the medoid), not the stray
    assert "icao:000001" in store and len(store) == 5  # in range: nothing lost


def test_the_origin_is_reproducible() -> None:
    rng = np.random.default_rng(5)
    reports = [pos(f"icao:{k:06X}", T0 + 0.01 * k, float(rng.uniform(-60, 60)), float(rng.uniform(-180, 180)))
               for k in range(40)]
    reports += [pos("sys:1", T0 + 1.0 + k, 45.0, 7.0 + 1e-4 * k) for k in range(5)]
    origins = []
    for _ in range(2):
        store = TrackStore(AUTO, 10.0, Counters())
        for r in reports:
            store.ingest(r)
        assert store.frame is not None
        origins.append((store.frame.lat_deg, store.frame.lon_deg, tuple(store.snapshot(T0 + 5.0).ids)))
    assert origins[0] == origins[1]


def test_the_hold_is_bounded_and_the_least_agreed_go_first() -> None:
    counters = Counters()
    store = TrackStore(AUTO, 1e6, counters)
    # Points 10 deg apart (>= 700 km at |lat| <= 50): none agrees with another.
    grid = [(lat, lon) for lat in range(-50, 51, 10) for lon in range(-175, 180, 10)]
    assert len(grid) > HOLD_MAX_REPORTS + 100
    for k, (lat, lon) in enumerate(grid):
        store.ingest(pos(f"icao:{k:06X}", T0 + 0.001 * k, float(lat), float(lon)))
        assert store.held <= HOLD_MAX_REPORTS
    assert store.frame is None and store.held == HOLD_MAX_REPORTS
    assert counters["origin_hold_full"] == len(grid) - HOLD_MAX_REPORTS
    # Two vehicles agree (with each other only) and are kept over the strays that agree with nothing.
    for k in range(2):
        store.ingest(pos("sys:1", T0 + 10.0 + k, 45.0, 7.0))
    for k, (lat, lon) in enumerate(grid[:50]):  # more strays: the vehicle's reports are not the ones let go
        store.ingest(pos(f"icao:{0xF00000 + k:06X}", T0 + 20.0 + k, lat + 5.0, lon + 5.0))
    for k in range(3):
        store.ingest(pos("sys:1", T0 + 80.0 + k, 45.0, 7.0))
    assert store.frame is not None and (store.frame.lat_deg, store.frame.lon_deg) == HOME
    assert store.info("sys:1").reports == 5
    assert len(store) == 1 + sum(1 for lat, lon in grid[-HOLD_MAX_REPORTS:] if great_circle_m(*HOME, lat, lon) <= 3e5)


def test_the_hold_has_room_for_as_many_reports_as_must_agree() -> None:
    store = TrackStore(StationConfig(alt_m=0.0, auto_origin_reports=HOLD_MAX_REPORTS + 50), 10.0, Counters())
    for k in range(HOLD_MAX_REPORTS + 50):
        assert store.frame is None
        store.ingest(pos("sys:1", T0 + 0.01 * k, 45.0, 7.0))
    assert store.frame is not None and store.info("sys:1").reports == HOLD_MAX_REPORTS + 50


def test_one_report_is_enough_when_configured_so() -> None:
    store = TrackStore(StationConfig(alt_m=0.0, auto_origin_reports=1), 10.0, Counters())
    store.ingest(pos("icao:ABCDEF", T0, 0.0, 98.5))
    assert store.frame is not None and (store.frame.lat_deg, store.frame.lon_deg) == (0.0, 98.5)


# -- out of range ----------------------------------------------------------------------


def test_reports_beyond_max_range_are_bad_input_with_a_station_set(caplog: pytest.LogCaptureFixture) -> None:
    counters = Counters()
    store = TrackStore(STATION, 10.0, counters, InputConfig(max_range_m=100_000.0))
    assert store.ingest(enu_report(HOME_FRAME, "sys:1", T0, 0.0, 99_000.0))
    with caplog.at_level(logging.WARNING):
        assert not store.ingest(enu_report(HOME_FRAME, "sys:2", T0, 0.0, 101_000.0))
    assert "sys:2" not in store and counters["out_of_range"] == 1
    lat, lon = HOME_FRAME.geodetic_at_altitude(0.0, 101_000.0, 100.0)
    km = f"{great_circle_m(*HOME, float(lat), float(lon)) / 1000.0:.1f} km from the station"
    assert any("sys:2" in r.getMessage() and km in r.getMessage() for r in caplog.records)
    # A glitch of a known track is skipped; the track keeps its last good state.
    assert not store.ingest(pos("sys:1", T0 + 1.0, 0.0, 98.5))
    assert counters["out_of_range"] == 2
    assert store.info("sys:1").last_report_s == T0
    np.testing.assert_allclose(store.snapshot(T0 + 1.0).pos_m[0], [0.0, 99_000.0], atol=1e-3)


@pytest.mark.parametrize("origin", [(45.0, 7.0), (0.0, 0.0), (-33.9, 151.2), (52.0, 179.8), (0.5, -179.9),
                                    (88.0, 20.0), (-89.5, 0.0)])
def test_range_check_agrees_with_the_great_circle_everywhere(origin: tuple[float, float]) -> None:
    """The cheap box on the hot path never accepts a far report nor refuses a near one, poles and antimeridian too."""
    range_m = 300_000.0
    store = TrackStore(StationConfig(lat_deg=origin[0], lon_deg=origin[1]), 10.0, Counters())
    rng = np.random.default_rng(int(abs(origin[0] * 100 + origin[1])))
    bearing = rng.uniform(0.0, 2 * math.pi, 600)
    distance = range_m * rng.uniform(0.5, 1.5, 600)
    phi0, lam0 = math.radians(origin[0]), math.radians(origin[1])
    delta = distance / 6371008.8
    phi = np.arcsin(np.sin(phi0) * np.cos(delta) + np.cos(phi0) * np.sin(delta) * np.cos(bearing))
    lam = lam0 + np.arctan2(np.sin(bearing) * np.sin(delta) * np.cos(phi0), np.cos(delta) - np.sin(phi0) * np.sin(phi))
    lats, lons = np.degrees(phi), (np.degrees(lam) + 180.0) % 360.0 - 180.0
    t = T0
    for k in range(600):
        lat, lon = float(lats[k]), float(lons[k])
        near = great_circle_m(origin[0], origin[1], lat, lon) <= range_m
        for track_id in ("sys:1", f"icao:{k:06X}"):  # a known track (hot path) and a new one (admission)
            t += 1e-3
            assert store.ingest(pos(track_id, t, lat, lon)) == near, (lat, lon, distance[k])


# -- detection anywhere in range -------------------------------------------------------


def _edge_frame(bearing_deg: float, range_m: float) -> LocalFrame:
    lat, lon = HOME_FRAME.geodetic_at_altitude(range_m * math.sin(math.radians(bearing_deg)),
                                               range_m * math.cos(math.radians(bearing_deg)), 0.0)
    return LocalFrame(float(lat), float(lon), 0.0)


def _detect(store: TrackStore, reports: list[PositionReport], now_s: float) -> list[tuple[float, float, float, float]]:
    for r in reports:
        assert store.ingest(r)
    snap = store.snapshot(now_s)
    found = detect(snap.pos_m, snap.vel_mps, snap.alt_m, snap.vs_mps, DetectionParams.from_config(DetectionConfig()))
    return [(float(found.t_in_s[k]), float(found.t_out_s[k]), float(found.t_cpa_s[k]), float(found.d_cpa_m[k]))
            for k in range(len(found))]


@pytest.mark.parametrize("bearing_deg", [0.0, 45.0, 90.0, 200.0])
@pytest.mark.parametrize("course_deg", [0.0, 60.0, 90.0])  # 0: along the station's east axis of the encounter
def test_detection_at_the_range_edge_matches_the_same_geometry_at_the_origin(bearing_deg: float,
                                                                             course_deg: float) -> None:
    """Parallel 300 m apart: no conflict; head-on: the same t_in/t_cpa/d_cpa as next to the station."""
    c, s = math.cos(math.radians(course_deg)), math.sin(math.radians(course_deg))

    def geometry(frame: LocalFrame, prefix: str) -> tuple[list[PositionReport], list[PositionReport]]:
        def at(k: int, along_m: float, across_m: float, speed_mps: float, alt_m: float) -> PositionReport:
            return enu_report(frame, f"{prefix}:{k}", T0, along_m * c - across_m * s, along_m * s + across_m * c,
                              alt_m, (speed_mps * c, speed_mps * s))
        parallel = [at(1, 0.0, 0.0, 20.0, 120.0), at(2, 0.0, 300.0, 20.0, 110.0)]
        head_on = [at(3, -1000.0, 0.0, 20.0, 120.0), at(4, 1000.0, 20.0, -20.0, 110.0)]
        return parallel, head_on

    edge = _edge_frame(bearing_deg, 295_000.0)
    for parallel_frame, tag in ((edge, "edge"), (HOME_FRAME, "home")):
        parallel, _ = geometry(parallel_frame, f"sys{tag}")
        assert _detect(TrackStore(STATION, 10.0, Counters()), parallel, T0) == [], tag
    _, head_on_edge = geometry(edge, "e")
    _, head_on_home = geometry(HOME_FRAME, "h")
    at_edge = _detect(TrackStore(STATION, 10.0, Counters()), head_on_edge, T0)
    at_home = _detect(TrackStore(STATION, 10.0, Counters()), head_on_home, T0)
    assert len(at_edge) == len(at_home) == 1
    (t_in, t_out, t_cpa, d_cpa), (t_in0, t_out0, t_cpa0, d_cpa0) = at_edge[0], at_home[0]
    assert t_in0 == pytest.approx((2000.0 - math.sqrt(100.0**2 - 20.0**2)) / 40.0, abs=1e-3)
    assert t_cpa0 == pytest.approx(50.0, abs=1e-3) and d_cpa0 == pytest.approx(20.0, abs=1e-3)
    assert t_in == pytest.approx(t_in0, abs=0.1) and t_out == pytest.approx(t_out0, abs=0.1)
    assert t_cpa == pytest.approx(t_cpa0, abs=0.1) and d_cpa == pytest.approx(d_cpa0, abs=1.0)  # 0.5 m at 300 km


# -- the monitor: the scene, lagging clocks, floods ---------------------------


def test_a_far_first_report_costs_neither_a_false_conflict_nor_a_real_one() -> None:
    """The issue's case: one ADS-B report at lat 0, lon 98.5 first, then traffic at the station (auto origin).

    The parallel pair stays clear; the head-on is predicted ahead, confirmed and planned (a feasible plan)."""
    counters = Counters()
    config = Config(station=AUTO, fleet=FleetConfig(sysids=(1, 2, 3, 4)))
    monitor = Monitor(config, counters, handler=ResolutionHandler(config))
    monitor.ingest(pos("icao:ABCDEF", T0 - 0.5, 0.0, 98.5))
    events: list[Event] = []
    for k in range(20):
        t = T0 + k
        for n, (e, n_m, ve) in enumerate(((0.0, 0.0, 20.0), (0.0, 300.0, 20.0),  # parallel, 300 m apart
                                          (-1000.0, 5000.0, 20.0), (1000.0, 5020.0, -20.0))):  # head-on
            monitor.ingest(enu_report(HOME_FRAME, vehicle_track_id(n + 1), t, e + ve * k, n_m, 100.0, (ve, 0.0)))
        events.extend(monitor.cycle(t).events)
    assert monitor.store.frame is not None
    assert great_circle_m(monitor.store.frame.lat_deg, monitor.store.frame.lon_deg, *HOME) < 10_000.0
    conflicts = [e for e in events if isinstance(e, ConflictEvent)]
    assert {(e.a, e.b) for e in conflicts} == {("sys:3", "sys:4")}
    first = conflicts[0]
    assert first.t_in_s > 0.0 and first.t_cpa_s > first.t_in_s  # predicted ahead, not "in conflict now"
    assert any(e.confirmed for e in conflicts)
    plans = [e for e in events if isinstance(e, PlanEvent)]
    assert plans and plans[0].cluster == ("sys:3", "sys:4") and plans[0].to_dict()["feasible"]
    assert counters["out_of_range"] == 1 and "icao:ABCDEF" not in monitor.store


def test_a_lagging_vehicle_is_ignored_and_counted_without_flapping() -> None:
    counters = Counters()
    monitor = Monitor(Config(station=STATION), counters)
    events: list[Event] = []
    for k in range(30):
        t = T0 + k
        monitor.ingest(pos("sys:1", t, 45.0, 7.0))
        monitor.ingest(pos("sys:7", t - 30.0, 45.01, 7.0))  # its clock lags by 30 s (> the 10 s timeout)
        events.extend(monitor.cycle(t).events)
    assert track_events(events, "sys:1") == ["track_new"]
    assert track_events(events, "sys:7") == []  # neither new nor lost, ever
    assert "sys:7" not in monitor.store
    assert counters["late_report"] == 29  # all but the first, which came before any cycle
    assert monitor.reports == 30 + 1


def test_a_track_that_stops_then_returns_is_lost_then_new() -> None:
    monitor = Monitor(Config(station=STATION), Counters())
    events: list[Event] = []
    for k in range(40):
        t = T0 + k
        if not 5 <= k < 20:  # silent for 15 s (> the timeout)
            monitor.ingest(pos("sys:1", t, 45.0, 7.0))
        events.extend(monitor.cycle(t).events)
    assert track_events(events, "sys:1") == ["track_new", "track_lost", "track_new"]
    times = [e.time_s for e in events if isinstance(e, TrackEvent)]
    assert times == [T0, T0 + 15.0, T0 + 20.0]


def test_a_track_born_and_dropped_between_two_cycles_is_never_lost() -> None:
    """A report just inside the timeout starts a track that times out before any cycle shows it: no events."""
    counters = Counters()
    monitor = Monitor(Config(station=STATION), counters)
    monitor.ingest(pos("sys:1", T0, 45.0, 7.0))
    monitor.cycle(T0)
    monitor.ingest(pos("sys:7", T0 - 9.5, 45.0, 7.01))  # 9.5 s old: accepted (not late)
    assert "sys:7" in monitor.store
    result = monitor.cycle(T0 + 1.0)  # 10.5 s old now: dropped
    assert "sys:7" not in monitor.store and "sys:7" in result.snapshot.dropped
    assert track_events(list(result.events), "sys:7") == []
    assert counters["late_report"] == 0


def _flood_positions(seed: int, addresses: int) -> tuple[list[float], list[float]]:
    rng = np.random.default_rng(seed)
    east, north = rng.uniform(-150_000.0, 150_000.0, (2, addresses))
    lat, lon = HOME_FRAME.geodetic_at_altitude(east, north, 3000.0)
    return lat.tolist(), lon.tolist()


def _flood(monitor: Monitor, seed: int, t: float, positions: tuple[list[float], list[float]]) -> None:
    """One report from each of ``len(positions[0])`` new ADS-B addresses, made one at a time as a link would."""
    lat, lon = positions
    base = 0x100000 * seed
    for k in range(len(lat)):
        monitor.ingest(PositionReport(adsb_track_id(base + k), t, lat[k], lon[k], 3000.0, None, None, None,
                                      Source.ADSB, callsign=f"F{k:06d}"))


def _steady(monitor: Monitor, t0: float, seconds: int) -> list[Event]:
    events: list[Event] = []
    for k in range(seconds):
        t = t0 + k
        for n in range(4):
            monitor.ingest(enu_report(HOME_FRAME, vehicle_track_id(n + 1), t, 1000.0 * n, 0.0, 100.0 + 50 * n))
        events.extend(monitor.cycle(t).events)
    return events


def test_python_allocations_return_to_the_baseline_after_floods_are_dropped() -> None:
    monitor = Monitor(Config(station=STATION, fleet=FleetConfig(sysids=(1, 2, 3, 4))), Counters())
    t = T0
    _steady(monitor, t, 12)
    t += 12
    positions = {seed: _flood_positions(seed, 8_000) for seed in (1, 2)}  # allocated before the baseline
    gc.collect()
    tracemalloc.start()
    try:
        baseline = tracemalloc.get_traced_memory()[0]
        peaks = []
        for seed in (1, 2):
            _flood(monitor, seed, t, positions[seed])
            peaks.append(tracemalloc.get_traced_memory()[0] - baseline)
            _steady(monitor, t, 12)  # the flood falls silent and times out
            t += 12
            assert len(monitor.store) == 4
        gc.collect()
        retained = tracemalloc.get_traced_memory()[0] - baseline
    finally:
        tracemalloc.stop()
    assert min(peaks) > 2_000_000  # the flood did cost memory while held (~300 B a track and more)
    assert retained < 100_000, f"{retained} bytes still allocated after the floods were dropped"


def test_the_track_cap_refuses_new_flood_tracks_but_not_vehicles() -> None:
    counters = Counters()
    monitor = Monitor(Config(station=STATION, fleet=FleetConfig(sysids=(1,))), counters)
    _flood(monitor, 1, T0, _flood_positions(1, MAX_TRACKS + 500))
    assert len(monitor.store) == MAX_TRACKS and counters["track_limit"] == 500
    monitor.ingest(pos("sys:1", T0, 45.0, 7.0))  # the fleet vehicle (any MAVLink system) is still admitted
    monitor.ingest(pos("sys:9", T0, 45.0, 7.001))
    assert "sys:1" in monitor.store and "sys:9" in monitor.store
    monitor.ingest(pos("sys:1@B", T0, 45.0, 7.002))  # another station's vehicle (share_tracks) is not
    assert "sys:1@B" not in monitor.store and counters["track_limit"] == 501
    events = list(monitor.cycle(T0).events)
    assert len(track_events(events, "sys:1")) == 1
    # A known track keeps being updated at the cap.
    known = adsb_track_id(0x100000)
    before = monitor.store.info(known).reports
    monitor.ingest(pos(known, T0 + 1.0, 45.0, 7.0))
    assert monitor.store.info(known).reports == before + 1
