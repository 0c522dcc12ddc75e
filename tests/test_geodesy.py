"""gcs.geodesy: station ENU frame, velocity rotation, heading conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pyproj import Geod

from gcs.geodesy import LocalFrame, compass_to_seed_deg, north_east_offset_m, seed_to_compass_deg

GEOD = Geod(ellps="WGS84")

# (lat, lon, alt): mid latitude, equator/prime meridian, high Arctic, southern hemisphere,
# and two whose 100 km area straddles the antimeridian.
ORIGINS = [
    (45.0, 7.0, 300.0),
    (0.0, 0.0, 0.0),
    (78.2, 15.6, 20.0),
    (-33.9, 151.2, 50.0),
    (10.0, 179.95, 0.0),
    (-45.0, -179.99, 1000.0),
]


def _points_around(lat0: float, lon0: float, n: int, radius_m: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n points (lat, lon) at geodesic distance <= radius_m of the origin, all bearings."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-180.0, 180.0, n)
    dist = radius_m * np.sqrt(rng.uniform(0.0, 1.0, n))
    lon, lat, _ = GEOD.fwd(np.full(n, lon0), np.full(n, lat0), az, dist)
    return np.asarray(lat), np.asarray(lon)


def _lon_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


def _ground_error_m(lat_a: np.ndarray, lon_a: np.ndarray, lat_b: np.ndarray, lon_b: np.ndarray) -> np.ndarray:
    _, _, dist = GEOD.inv(lon_a, lat_a, lon_b, lat_b)
    return np.asarray(dist)


@pytest.mark.parametrize(("lat0", "lon0", "alt0"), ORIGINS)
def test_geodetic_round_trip_is_identity_to_the_millimetre(lat0: float, lon0: float, alt0: float) -> None:
    frame = LocalFrame(lat0, lon0, alt0)
    lat, lon = _points_around(lat0, lon0, 5000, 70_000.0, seed=1)  # a 100 km square fits inside
    h = np.random.default_rng(2).uniform(-100.0, 5000.0, lat.size)
    east, north, up = frame.to_enu(lat, lon, h)
    assert np.all(np.hypot(east, north) < 70_100.0)
    lat2, lon2, h2 = frame.to_geodetic(east, north, up)
    assert np.max(_ground_error_m(lat, lon, lat2, lon2)) < 1e-3
    assert np.max(np.abs(h2 - h)) < 1e-3
    assert np.all((lon2 > -180.0) & (lon2 <= 180.0))


@pytest.mark.parametrize(("lat0", "lon0", "alt0"), ORIGINS)
def test_enu_round_trip_is_identity_to_the_millimetre(lat0: float, lon0: float, alt0: float) -> None:
    frame = LocalFrame(lat0, lon0, alt0)
    rng = np.random.default_rng(3)
    east, north = rng.uniform(-50_000.0, 50_000.0, (2, 5000))
    up = rng.uniform(-500.0, 3000.0, 5000)
    back = frame.to_enu(*frame.to_geodetic(east, north, up))
    for got, want in zip(back, (east, north, up), strict=True):
        assert np.max(np.abs(got - want)) < 1e-3


def test_origin_maps_to_zero_and_attributes_are_read_only() -> None:
    frame = LocalFrame(45.0, 7.0, 300.0)
    east, north, up = frame.to_enu(45.0, 7.0, 300.0)
    assert east.shape == () and isinstance(east, np.ndarray)
    assert abs(float(east)) < 1e-6 and abs(float(north)) < 1e-6 and abs(float(up)) < 1e-6
    assert (frame.lat_deg, frame.lon_deg, frame.alt_m) == (45.0, 7.0, 300.0)
    with pytest.raises(AttributeError):
        frame.lat_deg = 0.0  # type: ignore[misc]


@pytest.mark.parametrize(("lat0", "lon0", "alt0"), ORIGINS)
@pytest.mark.parametrize(("azimuth_deg", "want_east", "want_north"), [(0.0, 0.0, 1000.0), (90.0, 1000.0, 0.0),
                                                                      (180.0, 0.0, -1000.0)])
def test_a_point_one_km_away_is_one_km_away(lat0: float, lon0: float, alt0: float, azimuth_deg: float,
                                            want_east: float, want_north: float) -> None:
    frame = LocalFrame(lat0, lon0, alt0)
    lon, lat, _ = GEOD.fwd(lon0, lat0, azimuth_deg, 1000.0)
    # On the ellipsoid (h = 0: geodesic distances are measured there); east/north do not
    # depend on the origin's height, up does.  Chord vs arc differ by ~1e-5 m here; the
    # tangent-plane drop is d^2/2R ~ 8 cm.
    east, north, up = frame.to_enu(lat, lon, 0.0)
    assert abs(float(east) - want_east) < 1e-3
    assert abs(float(north) - want_north) < 1e-3
    assert -0.08 < float(up) + alt0 < -0.07


def test_vectors_broadcast_against_scalars() -> None:
    frame = LocalFrame(45.0, 7.0, 0.0)
    east, north, up = frame.to_enu(np.array([45.0, 45.01, 45.02]), 7.0, 100.0)
    assert east.shape == north.shape == up.shape == (3,)
    assert np.all(np.diff(north) > 1000.0)


def test_non_finite_inputs_give_non_finite_outputs_without_raising() -> None:
    frame = LocalFrame(45.0, 7.0, 0.0)
    east, north, _ = frame.to_enu(np.array([np.nan, 45.0, 95.0]), np.array([7.0, np.inf, 7.0]), 0.0)
    assert not np.any(np.isfinite(east)) and not np.any(np.isfinite(north))
    lat, lon = frame.geodetic_at_altitude(np.nan, 0.0, 0.0)
    assert not np.isfinite(lat) and not np.isfinite(lon)


@pytest.mark.parametrize(("lat", "lon", "alt"), [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (math.nan, 0.0, 0.0),
                                                 (0.0, 0.0, math.inf)])
def test_invalid_origin_is_refused(lat: float, lon: float, alt: float) -> None:
    with pytest.raises(ValueError, match="origin"):
        LocalFrame(lat, lon, alt)


@pytest.mark.parametrize(("lat0", "lon0", "alt0"), ORIGINS)
def test_geodetic_at_altitude_gives_back_east_north_at_that_altitude(lat0: float, lon0: float, alt0: float) -> None:
    frame = LocalFrame(lat0, lon0, alt0)
    rng = np.random.default_rng(4)
    east, north = rng.uniform(-50_000.0, 50_000.0, (2, 2000))
    alt = rng.uniform(0.0, 5000.0, 2000)
    lat, lon = frame.geodetic_at_altitude(east, north, alt)
    east2, north2, up2 = frame.to_enu(lat, lon, alt)
    assert np.max(np.abs(east2 - east)) < 1e-3
    assert np.max(np.abs(north2 - north)) < 1e-3
    # The point is really at alt: its up is not alt - alt0 far out (curvature drop up to ~200 m here).
    assert np.max(np.abs(frame.to_geodetic(east, north, up2)[2] - alt)) < 1e-3
    assert np.max(np.abs(up2 - (alt - alt0))) > 50.0


def test_geodetic_at_altitude_accepts_scalars() -> None:
    frame = LocalFrame(45.0, 7.0, 0.0)
    lat, lon = frame.geodetic_at_altitude(0.0, 1000.0, 0.0)
    assert lat.shape == () and lon.shape == ()
    _, _, dist = GEOD.inv(7.0, 45.0, float(lon), float(lat))
    assert abs(dist - 1000.0) < 1e-3


def test_velocity_rotation_is_identity_at_the_origin() -> None:
    frame = LocalFrame(45.0, 7.0, 100.0)
    ve, vn, vu = frame.velocity_to_frame(45.0, 7.0, np.array([3.0]), np.array([4.0]), np.array([-1.5]))
    np.testing.assert_allclose([ve[0], vn[0], vu[0]], [4.0, 3.0, -1.5], atol=1e-12)


def test_velocity_rotation_50_km_east_at_mid_latitude() -> None:
    frame = LocalFrame(45.0, 7.0, 0.0)
    lon, lat, _ = GEOD.fwd(7.0, 45.0, 90.0, 50_000.0)
    # The target's vertical leans east by the angle between the normals, ~0.45 deg.
    ve, vn, vu = frame.velocity_to_frame(lat, lon, 0.0, 0.0, 1.0)
    tilt_deg = math.degrees(math.acos(float(vu)))
    assert 0.44 < tilt_deg < 0.46
    assert float(ve) > 0.0 and abs(float(vn)) < 1e-3
    # Its north is turned west by meridian convergence: d_lon * sin(lat).
    ve, vn, _ = frame.velocity_to_frame(lat, lon, 1.0, 0.0, 0.0)
    turn_deg = math.degrees(math.atan2(float(ve), float(vn)))
    want_deg = -(float(lon) - 7.0) * math.sin(math.radians(45.0))
    assert abs(turn_deg - want_deg) < 0.01 * abs(want_deg)
    assert 0.44 < abs(turn_deg) < 0.46


@pytest.mark.parametrize(("lat0", "lon0", "alt0"), ORIGINS)
def test_velocity_rotation_matches_finite_differences_of_positions(lat0: float, lon0: float, alt0: float) -> None:
    """A 1 m step on the target's own north / east / up axes, projected by to_enu, is the rotated velocity."""
    frame = LocalFrame(lat0, lon0, alt0)
    lat, lon = _points_around(lat0, lon0, 300, 70_000.0, seed=5)
    h = np.zeros(lat.size)  # on the ellipsoid, where GEOD's 1 m steps are 1 m long
    base = np.stack(frame.to_enu(lat, lon, h))
    step = 1.0
    lon_n, lat_n, _ = GEOD.fwd(lon, lat, np.zeros_like(lat), np.full_like(lat, step))
    lon_e, lat_e, _ = GEOD.fwd(lon, lat, np.full_like(lat, 90.0), np.full_like(lat, step))
    moved = {
        "north": np.stack(frame.to_enu(lat_n, lon_n, h)),
        "east": np.stack(frame.to_enu(lat_e, lon_e, h)),
        "up": np.stack(frame.to_enu(lat, lon, h + step)),
    }
    unit = {"north": (1.0, 0.0, 0.0), "east": (0.0, 1.0, 0.0), "up": (0.0, 0.0, 1.0)}
    for axis, (vn, ve, vu) in unit.items():
        rotated = np.stack(frame.velocity_to_frame(lat, lon, vn, ve, vu))
        assert np.max(np.abs(rotated - (moved[axis] - base) / step)) < 2e-5, axis


def test_velocity_round_trip() -> None:
    frame = LocalFrame(60.0, 25.0, 0.0)
    lat, lon = _points_around(60.0, 25.0, 1000, 70_000.0, seed=6)
    rng = np.random.default_rng(7)
    vn, ve, vu = rng.uniform(-50.0, 50.0, (3, lat.size))
    sve, svn, svu = frame.velocity_to_frame(lat, lon, vn, ve, vu)
    assert np.max(np.abs(sve - ve)) > 1e-3  # the rotation is not the identity out there
    np.testing.assert_allclose(np.hypot(np.hypot(sve, svn), svu), np.hypot(np.hypot(ve, vn), vu), rtol=1e-12)
    vn2, ve2, vu2 = frame.velocity_from_frame(lat, lon, sve, svn, svu)
    for got, want in ((vn2, vn), (ve2, ve), (vu2, vu)):
        assert np.max(np.abs(got - want)) < 1e-9


@pytest.mark.parametrize(("course", "seed"), [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0), (270.0, 180.0),
                                              (360.0, 90.0), (-90.0, 180.0), (45.0, 45.0), (135.0, -45.0),
                                              (315.0, 135.0), (720.5, 89.5)])
def test_compass_to_seed_known_values(course: float, seed: float) -> None:
    assert compass_to_seed_deg(course) == pytest.approx(seed, abs=1e-12)


@pytest.mark.parametrize(("seed", "course"), [(0.0, 90.0), (90.0, 0.0), (180.0, 270.0), (-90.0, 180.0),
                                              (-180.0, 270.0), (45.0, 45.0), (-45.0, 135.0), (450.0, 0.0)])
def test_seed_to_compass_known_values(seed: float, course: float) -> None:
    assert seed_to_compass_deg(seed) == pytest.approx(course, abs=1e-12)


def test_heading_conversions_keep_floats_floats_and_arrays_arrays() -> None:
    assert type(compass_to_seed_deg(10.0)) is float
    assert type(seed_to_compass_deg(10.0)) is float
    out = compass_to_seed_deg(np.array([0.0, 90.0]))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [90.0, 0.0])


def test_wrapping_stays_in_range_at_the_rounding_edge() -> None:
    # 90 - nextafter(90) is a tiny negative number whose float "% 360" is 360.0.
    assert 0.0 <= seed_to_compass_deg(float(np.nextafter(90.0, 100.0))) < 360.0
    assert -180.0 < compass_to_seed_deg(float(np.nextafter(-90.0, -100.0))) <= 180.0


@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_heading_conversions_are_inverse_and_in_range(course: float) -> None:
    seed = compass_to_seed_deg(course)
    assert -180.0 < seed <= 180.0
    back = seed_to_compass_deg(seed)
    assert 0.0 <= back < 360.0
    diff = (back - course) % 360.0
    assert min(diff, 360.0 - diff) < 1e-9
    # Same direction: the seed's unit vector (cos, sin) on (east, north) is the compass (sin, cos).
    assert math.cos(math.radians(seed)) == pytest.approx(math.sin(math.radians(course)), abs=1e-9)
    assert math.sin(math.radians(seed)) == pytest.approx(math.cos(math.radians(course)), abs=1e-9)


@pytest.mark.parametrize(("lat0", "lon0"), [(45.0, 7.0), (0.0, 0.0), (78.2, 15.6), (-33.9, 151.2), (10.0, 179.9995)])
@pytest.mark.parametrize("azimuth_deg", [0.0, 37.0, 90.0, 200.0, 300.0])
def test_north_east_offset_of_nearby_points_matches_the_geodesic(lat0: float, lon0: float, azimuth_deg: float) -> None:
    lon1, lat1, _ = GEOD.fwd(lon0, lat0, azimuth_deg, 200.0)
    north, east = north_east_offset_m(lat0, lon0, lat1, lon1)
    assert math.hypot(north, east) == pytest.approx(200.0, abs=1e-3)
    # The direction is the geodesic's at mid-way: the mean of its azimuths at both ends.
    az12, az21, _ = GEOD.inv(lon0, lat0, lon1, lat1)
    mid = math.atan2(math.sin(math.radians(az12)) - math.sin(math.radians(az21)),
                     math.cos(math.radians(az12)) - math.cos(math.radians(az21)))
    assert math.atan2(east, north) == pytest.approx(mid, abs=1e-7)
    north_up, _ = north_east_offset_m(lat0, lon0, lat1, lon1, h_m=10_000.0)
    if abs(north) > 1.0:
        assert north_up / north == pytest.approx(1.0 + 10_000.0 / 6.37e6, rel=1e-3)
