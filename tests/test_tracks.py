"""gcs.tracks: ingest, snapshot into the station frame, timeouts and unknown fields."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from gcs.config import StationConfig
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import AltitudeKind, HeartbeatReport, PositionReport, Source
from gcs.tracks import TrackStore

STATION = StationConfig(lat_deg=45.0, lon_deg=7.0, alt_m=200.0)
FRAME = LocalFrame(45.0, 7.0, 200.0)
T0 = 1_700_000_000.0


def at(east_m: float, north_m: float, alt_m: float = 100.0) -> tuple[float, float]:
    """(lat, lon) of the station-frame point (east, north) at altitude alt_m."""
    lat, lon = FRAME.geodetic_at_altitude(east_m, north_m, alt_m)
    return float(lat), float(lon)


def report(track_id: str, t: float, east_m: float = 0.0, north_m: float = 0.0, alt_m: float | None = 100.0,
           vel: tuple[float | None, float | None, float | None] = (0.0, 0.0, 0.0),
           latlon: tuple[float, float] | None = None, source: Source = Source.GLOBAL_POSITION,
           callsign: str | None = None, alt_kind: AltitudeKind = AltitudeKind.MSL) -> PositionReport:
    known_alt = alt_m if alt_m is not None and math.isfinite(alt_m) else 100.0
    lat, lon = latlon if latlon is not None else at(east_m, north_m, known_alt)
    return PositionReport(track_id, t, lat, lon, alt_m, vel[0], vel[1], vel[2], source, alt_kind, callsign)


def heartbeat(track_id: str, t: float, autopilot: int = 3, custom_mode: int = 4) -> HeartbeatReport:
    return HeartbeatReport(track_id, t, sysid=int(track_id.split(":")[1]), compid=1, vehicle_type=2,
                           autopilot=autopilot, base_mode=81, custom_mode=custom_mode, system_status=4)


@pytest.fixture
def counters() -> Counters:
    return Counters()


@pytest.fixture
def store(counters: Counters) -> TrackStore:
    return TrackStore(STATION, timeout_s=10.0, counters=counters)


def test_positions_land_in_the_station_frame(store: TrackStore) -> None:
    assert store.ingest(report("sys:1", T0, east_m=0.0, north_m=1000.0, alt_m=120.0))
    assert store.ingest(report("sys:2", T0, east_m=-30_000.0, north_m=40_000.0, alt_m=2500.0))
    snap = store.snapshot(T0)
    assert snap.ids == ("sys:1", "sys:2") and len(snap) == 2 and len(store) == 2
    np.testing.assert_allclose(snap.pos_m, [[0.0, 1000.0], [-30_000.0, 40_000.0]], atol=1e-3)
    np.testing.assert_allclose(snap.alt_m, [120.0, 2500.0])
    np.testing.assert_allclose(snap.vel_mps, 0.0)
    np.testing.assert_allclose(snap.age_s, 0.0)
    assert snap.time_s == T0 and snap.dropped == ()
    assert snap.index("sys:2") == 1
    with pytest.raises(KeyError):
        snap.index("sys:3")


def test_each_track_is_extrapolated_from_its_own_report_time(store: TrackStore) -> None:
    store.ingest(report("sys:1", T0, 0.0, 0.0, vel=(10.0, 0.0, 0.0)))  # north 10 m/s
    store.ingest(report("sys:2", T0 + 1.5, 500.0, 0.0, alt_m=50.0, vel=(0.0, 5.0, 2.0)))  # east 5, climbing 2
    snap = store.snapshot(T0 + 2.0)
    np.testing.assert_allclose(snap.age_s, [2.0, 0.5])
    np.testing.assert_allclose(snap.pos_m, [[0.0, 20.0], [502.5, 0.0]], atol=1e-3)
    np.testing.assert_allclose(snap.alt_m, [100.0, 51.0])
    np.testing.assert_allclose(snap.vs_mps, [0.0, 2.0])
    np.testing.assert_allclose(snap.vel_mps, [[0.0, 10.0], [5.0, 0.0]], atol=1e-3)  # ~1e-4 rotation at 500 m
    # A report stamped after the cycle time is extrapolated back to it.
    store.ingest(report("sys:3", T0 + 3.0, 0.0, 0.0, vel=(0.0, 4.0, -1.0)))
    snap = store.snapshot(T0 + 2.0)
    k = snap.index("sys:3")
    assert snap.age_s[k] == pytest.approx(-1.0)
    np.testing.assert_allclose(snap.pos_m[k], [-4.0, 0.0], atol=1e-3)
    assert snap.alt_m[k] == pytest.approx(101.0)


def test_velocities_are_rotated_into_the_station_axes(store: TrackStore) -> None:
    # 50 km east, flying due north on its own axes: on the station's axes it heads ~0.45 deg west of north.
    store.ingest(report("sys:1", T0, 50_000.0, 0.0, vel=(100.0, 0.0, 0.0)))
    snap = store.snapshot(T0)
    v_east, v_north = snap.vel_mps[0]
    assert -0.46 < math.degrees(math.atan2(v_east, v_north)) < -0.44
    lat, lon = at(50_000.0, 0.0)
    want = FRAME.velocity_to_frame(lat, lon, 100.0, 0.0, 0.0)
    np.testing.assert_allclose([v_east, v_north], [float(want[0]), float(want[1])], atol=1e-9)
    # The extrapolated position follows the rotated velocity.
    later = store.snapshot(T0 + 10.0)
    np.testing.assert_allclose(later.pos_m[0], snap.pos_m[0] + 10.0 * snap.vel_mps[0], atol=1e-6)


def test_tracks_not_updated_for_the_timeout_are_dropped(store: TrackStore) -> None:
    store.ingest(report("sys:1", T0))
    store.ingest(report("sys:2", T0 + 5.0))
    snap = store.snapshot(T0 + 10.0)  # exactly the timeout: kept
    assert snap.ids == ("sys:1", "sys:2") and snap.dropped == ()
    snap = store.snapshot(T0 + 10.5)
    assert snap.ids == ("sys:2",) and snap.dropped == ("sys:1",)
    assert len(store) == 1
    with pytest.raises(KeyError):
        store.info("sys:1")
    assert store.snapshot(T0 + 11.0).dropped == ()  # reported once
    # The same id comes back as a new track.
    assert store.ingest(report("sys:1", T0 + 1.0))
    assert store.info("sys:1").reports == 1
    assert store.snapshot(T0 + 11.0).ids == ("sys:2", "sys:1")
    snap = store.snapshot(T0 + 100.0)
    assert snap.dropped == ("sys:2", "sys:1") and len(snap) == 0 and len(store) == 0
    assert snap.pos_m.shape == (0, 2) and snap.alt_m.shape == (0,)


def test_a_report_not_newer_than_the_last_one_is_ignored(store: TrackStore, counters: Counters) -> None:
    assert store.ingest(report("sys:1", T0 + 5.0, 100.0, 0.0))
    assert not store.ingest(report("sys:1", T0 + 4.0, 200.0, 0.0))
    assert not store.ingest(report("sys:1", T0 + 5.0, 300.0, 0.0))
    assert counters["stale_report"] == 2
    assert counters.total() == 2
    info = store.info("sys:1")
    assert info.reports == 1 and info.last_report_s == T0 + 5.0
    np.testing.assert_allclose(store.snapshot(T0 + 5.0).pos_m[0], [100.0, 0.0], atol=1e-3)
    assert store.ingest(report("sys:1", T0 + 5.01, 400.0, 0.0))
    np.testing.assert_allclose(store.snapshot(T0 + 5.01).pos_m[0], [400.0, 0.0], atol=1e-3)


def test_auto_origin_of_one_report_is_the_first_valid_report(counters: Counters,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    # auto_origin_reports = 1: the first valid report sets the origin (the default, 5, is in test_tracks_hostile)
    store = TrackStore(StationConfig(alt_m=35.0, auto_origin_reports=1), timeout_s=10.0, counters=counters)
    assert store.frame is None
    empty = store.snapshot(T0)
    assert empty.ids == () and empty.pos_m.shape == (0, 2)
    assert not store.ingest(PositionReport("sys:1", T0, math.nan, 7.0, 100.0, 0.0, 0.0, 0.0, Source.GLOBAL_POSITION))
    assert store.frame is None and len(store) == 0
    with caplog.at_level(logging.INFO, logger="gcs.tracks"):
        assert store.ingest(report("sys:2", T0, latlon=(48.5, -3.25)))
    assert store.frame is not None
    assert (store.frame.lat_deg, store.frame.lon_deg, store.frame.alt_m) == (48.5, -3.25, 35.0)
    assert any("origin" in r.getMessage() and "sys:2" in r.getMessage() for r in caplog.records)
    frame = store.frame
    store.ingest(report("sys:3", T0, latlon=(48.5, -3.2)))
    assert store.frame is frame  # the origin does not move afterwards
    snap = store.snapshot(T0)
    np.testing.assert_allclose(snap.pos_m[0], [0.0, 0.0], atol=1e-6)
    assert 3600.0 < snap.pos_m[1, 0] < 3720.0  # 0.05 deg of longitude at 48.5 N ~ 3.69 km


def _adsb_north(store: TrackStore, times: list[float], speed_mps: float) -> None:
    for t in times:
        assert store.ingest(report("icao:ABC123", t, 0.0, speed_mps * (t - T0), vel=(None, None, None),
                                   source=Source.ADSB))


def test_unknown_velocity_is_estimated_from_the_previous_report(store: TrackStore) -> None:
    _adsb_north(store, [T0], 20.0)
    info = store.info("icao:ABC123")
    assert info.velocity_estimated and info.source is Source.ADSB
    np.testing.assert_allclose(store.snapshot(T0).vel_mps[0], [0.0, 0.0])  # nothing to estimate from: 0
    _adsb_north(store, [T0 + 1.0], 20.0)
    np.testing.assert_allclose(store.snapshot(T0 + 1.0).vel_mps[0], [0.0, 20.0], atol=1e-3)
    # Then a report with a velocity: that one is used and the flag clears.
    store.ingest(report("icao:ABC123", T0 + 2.0, 0.0, 40.0, vel=(0.0, -7.0, 0.0), source=Source.ADSB))
    assert not store.info("icao:ABC123").velocity_estimated
    np.testing.assert_allclose(store.snapshot(T0 + 2.0).vel_mps[0], [-7.0, 0.0], atol=1e-6)


def test_fast_reports_without_velocity_use_a_window_of_at_least_half_a_second(store: TrackStore) -> None:
    times = [T0 + 0.1 * k for k in range(31)]  # 10 Hz for 3 s
    _adsb_north(store, times[:4], 15.0)  # 0.3 s: no estimate possible yet, velocity held at 0
    np.testing.assert_allclose(store.snapshot(times[3]).vel_mps[0], [0.0, 0.0])
    _adsb_north(store, times[4:], 15.0)
    snap = store.snapshot(times[-1])
    np.testing.assert_allclose(snap.vel_mps[0], [0.0, 15.0], atol=1e-3)
    np.testing.assert_allclose(snap.pos_m[0], [0.0, 45.0], atol=1e-3)
    assert store.info("icao:ABC123").velocity_estimated


def test_estimation_holds_the_last_velocity_between_estimates(store: TrackStore) -> None:
    _adsb_north(store, [T0, T0 + 1.0], 10.0)
    # 0.2 s later, now at 12 m/s: too short a base, the 10 m/s estimate is held.
    store.ingest(report("icao:ABC123", T0 + 1.2, 0.0, 12.4, vel=(None, None, None), source=Source.ADSB))
    np.testing.assert_allclose(store.snapshot(T0 + 1.2).vel_mps[0], [0.0, 10.0], atol=1e-3)


def test_non_finite_positions_are_counted_and_skipped(store: TrackStore, counters: Counters) -> None:
    store.ingest(report("sys:1", T0, 10.0, 0.0))
    for bad in [(math.nan, 7.0), (45.0, math.inf), (-math.inf, math.nan)]:
        assert not store.ingest(report("sys:1", T0 + 1.0, latlon=bad))
        assert not store.ingest(report("sys:9", T0 + 1.0, latlon=bad))
    assert not store.ingest(report("sys:1", math.nan))
    assert not store.ingest(report("sys:8", math.inf))
    assert counters["non_finite_position"] == 8
    assert len(store) == 1 and store.info("sys:1").reports == 1
    snap = store.snapshot(T0 + 1.0)
    assert snap.ids == ("sys:1",)
    assert np.all(np.isfinite(snap.pos_m))
    np.testing.assert_allclose(snap.pos_m[0], [10.0, 0.0], atol=1e-3)


def test_non_finite_altitude_and_velocity_are_taken_as_unknown(store: TrackStore, counters: Counters) -> None:
    store.ingest(report("sys:1", T0, 0.0, 0.0, alt_m=80.0, vel=(0.0, 10.0, 1.0)))
    assert store.ingest(report("sys:1", T0 + 1.0, 10.0, 0.0, alt_m=math.nan, vel=(math.nan, 10.0, math.inf)))
    assert counters["non_finite_field"] == 3
    snap = store.snapshot(T0 + 1.0)
    assert np.all(np.isfinite(snap.pos_m)) and np.all(np.isfinite(snap.vel_mps))
    assert snap.alt_m[0] == pytest.approx(80.0)  # held
    assert snap.vs_mps[0] == 0.0
    np.testing.assert_allclose(snap.vel_mps[0], [10.0, 0.0], atol=1e-3)  # estimated over the 1 s
    assert store.info("sys:1").velocity_estimated


def test_a_track_without_altitude_is_held_out_of_snapshots(store: TrackStore, counters: Counters) -> None:
    assert store.ingest(report("icao:00BEEF", T0, 0.0, 0.0, alt_m=None, source=Source.ADSB))
    assert store.ingest(report("sys:1", T0, 0.0, 500.0))
    assert counters["no_altitude"] == 1
    assert len(store) == 2
    assert not store.info("icao:00BEEF").has_altitude
    assert store.snapshot(T0).ids == ("sys:1",)
    store.ingest(report("icao:00BEEF", T0 + 1.0, 0.0, 0.0, alt_m=None, source=Source.ADSB))
    assert counters["no_altitude"] == 2
    store.ingest(report("icao:00BEEF", T0 + 2.0, 0.0, 0.0, alt_m=900.0, source=Source.ADSB,
                        alt_kind=AltitudeKind.PRESSURE))
    snap = store.snapshot(T0 + 2.0)
    assert snap.ids == ("icao:00BEEF", "sys:1")
    assert snap.alt_m[0] == 900.0 and store.info("icao:00BEEF").alt_kind is AltitudeKind.PRESSURE
    # Later reports without altitude keep the last one.
    store.ingest(report("icao:00BEEF", T0 + 3.0, 0.0, 0.0, alt_m=None, source=Source.ADSB))
    assert counters["no_altitude"] == 2
    assert store.snapshot(T0 + 3.0).alt_m[0] == 900.0


def test_dropped_lists_only_tracks_that_could_appear_in_snapshots(store: TrackStore) -> None:
    store.ingest(report("icao:00BEEF", T0, alt_m=None, source=Source.ADSB))
    store.ingest(report("sys:1", T0))
    snap = store.snapshot(T0 + 11.0)
    assert snap.dropped == ("sys:1",) and len(store) == 0


def test_unknown_vertical_speed_is_zero(store: TrackStore) -> None:
    store.ingest(report("sys:1", T0, vel=(1.0, 2.0, None)))
    snap = store.snapshot(T0 + 5.0)
    assert snap.vs_mps[0] == 0.0 and snap.alt_m[0] == 100.0
    assert not store.info("sys:1").velocity_estimated


def test_callsign_is_kept_when_later_reports_carry_none(store: TrackStore) -> None:
    store.ingest(report("icao:ABC123", T0, callsign="AFR123", source=Source.ADSB))
    store.ingest(report("icao:ABC123", T0 + 1.0, source=Source.ADSB))
    assert store.info("icao:ABC123").callsign == "AFR123"
    store.ingest(report("icao:ABC123", T0 + 2.0, callsign="AFR124", source=Source.ADSB))
    info = store.info("icao:ABC123")
    assert info.callsign == "AFR124" and info.reports == 3 and info.last_report_s == T0 + 2.0


def test_heartbeats_give_identity_and_mode(store: TrackStore, counters: Counters) -> None:
    store.ingest_heartbeat(heartbeat("sys:1", T0, custom_mode=4))
    store.ingest(report("sys:1", T0))
    info = store.info("sys:1")
    assert info.heartbeat is not None and info.heartbeat.custom_mode == 4 and info.heartbeat.autopilot == 3
    store.ingest_heartbeat(heartbeat("sys:1", T0 + 1.0, custom_mode=6))
    store.ingest_heartbeat(heartbeat("sys:1", T0 + 0.5, custom_mode=9))  # out of order: ignored
    assert counters["stale_heartbeat"] == 1
    store.ingest_heartbeat(heartbeat("sys:1", T0 + 2.0, autopilot=8, custom_mode=0))  # a companion computer
    hb = store.info("sys:1").heartbeat
    assert hb is not None and hb.custom_mode == 6
    assert store.info("sys:1").heartbeat is hb


def test_heartbeats_of_systems_without_a_track_are_forgotten_after_the_timeout(store: TrackStore) -> None:
    store.ingest_heartbeat(heartbeat("sys:7", T0))
    store.snapshot(T0 + 20.0)
    store.ingest(report("sys:7", T0 + 20.0))
    assert store.info("sys:7").heartbeat is None
    store.ingest_heartbeat(heartbeat("sys:7", T0 + 20.0))
    store.ingest(report("sys:7", T0 + 25.0))
    store.snapshot(T0 + 34.0)  # heartbeat 14 s old, but its track lives: kept
    assert store.info("sys:7").heartbeat is not None


def test_snapshot_arrays_are_read_only(store: TrackStore) -> None:
    store.ingest(report("sys:1", T0))
    snap = store.snapshot(T0)
    for array in (snap.pos_m, snap.alt_m, snap.vel_mps, snap.vs_mps, snap.age_s):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0


def test_many_tracks_match_a_direct_conversion(counters: Counters) -> None:
    store = TrackStore(STATION, timeout_s=10.0, counters=counters, max_tracks=20_000)  # above the default cap
    rng = np.random.default_rng(11)
    n = 20_000
    east, north = rng.uniform(-50_000.0, 50_000.0, (2, n))
    alt = rng.uniform(0.0, 3000.0, n)
    vn, ve, vu = rng.uniform(-40.0, 40.0, n), rng.uniform(-40.0, 40.0, n), rng.uniform(-5.0, 5.0, n)
    t = T0 + rng.uniform(0.0, 5.0, n)
    lat, lon = FRAME.geodetic_at_altitude(east, north, alt)
    ids = [f"icao:{k:06X}" for k in range(n)]
    for k in range(n):
        assert store.ingest(PositionReport(ids[k], float(t[k]), float(lat[k]), float(lon[k]), float(alt[k]),
                                           float(vn[k]), float(ve[k]), float(vu[k]), Source.ADSB))
    now = T0 + 6.0
    snap = store.snapshot(now)
    assert snap.ids == tuple(ids) and len(store) == n
    assert all(snap.index(ids[k]) == k for k in range(0, n, 997))
    sve, svn, _ = FRAME.velocity_to_frame(lat, lon, vn, ve, vu)
    age = now - t
    np.testing.assert_allclose(snap.pos_m[:, 0], east + sve * age, atol=1e-3)
    np.testing.assert_allclose(snap.pos_m[:, 1], north + svn * age, atol=1e-3)
    np.testing.assert_allclose(snap.alt_m, alt + vu * age, atol=1e-9)
    np.testing.assert_allclose(snap.age_s, age)
    # Half of them report again; the other half time out.  Order is kept.
    for k in range(0, n, 2):
        store.ingest(PositionReport(ids[k], T0 + 8.0, float(lat[k]), float(lon[k]), float(alt[k]), 0.0, 0.0, 0.0,
                                    Source.ADSB))
    snap = store.snapshot(T0 + 15.5)
    assert snap.ids == tuple(ids[::2])
    assert snap.dropped == tuple(ids[1::2])
    np.testing.assert_allclose(snap.pos_m[:, 0], east[::2], atol=1e-3)
    assert all(store.info(tid).reports == 2 for tid in ids[:100:2])
    assert counters.total() == 0


def test_bad_timeout_is_refused(counters: Counters) -> None:
    with pytest.raises(ValueError, match="timeout"):
        TrackStore(STATION, timeout_s=0.0, counters=counters)
