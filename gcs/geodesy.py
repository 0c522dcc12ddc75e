"""WGS84 <-> the station's local Cartesian frame (Section 1.2 of the seed).

The seed puts every target into "a local cartesian coordinate system with the ground
base station as the origin".  Here that frame is topocentric ENU: x = east, y = north,
z = up along the ellipsoid normal at the station, origin at the station.  It is built
by ONE pyproj pipeline per origin,
``+proj=cart`` (geodetic -> ECEF) then ``+proj=topocentric`` (ECEF -> ENU), which
converts millions of points a second when called on whole arrays: call it once per
detection cycle on all tracks, never once per message.

Heights.  pyproj's ``cart`` step takes the *ellipsoidal* height.  gcs hands it the
MAVLink / ADS-B altitude (above MSL, or pressure altitude) instead and uses the result
for the HORIZONTAL projection only: the geoid offset (tens of metres) moves all points of
a region alike along their normals, which changes their east/north by less than a
millimetre.  Vertical separation is judged on altitude, never on ENU ``up``: 50 km out
the local vertical tilts by ~0.45 deg against the station's, so ``up`` there mixes
1 km of horizontal distance into ~8 m of false vertical.

Angles.  Latitudes and longitudes are in degrees (WGS84).  Two heading conventions
meet here (see :func:`compass_to_seed_deg`): MAVLink and ADS-B measure a course
clockwise from north; the seed measures a heading counter-clockwise from +x (east).

A :class:`LocalFrame` wraps a pyproj ``Transformer``, which must not be shared between
threads; give each thread its own frame.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Transformer
from pyproj.enums import TransformDirection

FloatArray = NDArray[np.float64]

_ALT_TOLERANCE_M = 1e-4  # geodetic_at_altitude stops when every height is this close
_ALT_MAX_ITERATIONS = 10
_WGS84_A_M = 6378137.0  # semi-major axis
_WGS84_E2 = 6.69437999014e-3  # first eccentricity squared
EARTH_MEAN_RADIUS_M = 6371008.8  # IUGG mean radius: great-circle ranges (plausibility checks, not geometry)


def _arrays(*values: ArrayLike) -> list[FloatArray]:
    """Float64 arrays of one broadcast shape (pyproj wants equal shapes); no copy when they already agree."""
    arrays = [np.asarray(v, dtype=np.float64) for v in values]
    if all(a.shape == arrays[0].shape for a in arrays):
        return arrays
    return [np.array(a) for a in np.broadcast_arrays(*arrays)]


def _ecef_from_local(lat_deg: ArrayLike, lon_deg: ArrayLike, east: FloatArray, north: FloatArray,
                     up: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Rotate a vector given on the local east/north/up axes at (lat, lon) into ECEF axes."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sin_lat, cos_lat, sin_lon, cos_lon = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    horiz = cos_lat * up - sin_lat * north  # component in the equatorial plane, towards lon
    return (cos_lon * horiz - sin_lon * east,
            sin_lon * horiz + cos_lon * east,
            cos_lat * north + sin_lat * up)


def _local_from_ecef(lat_deg: ArrayLike, lon_deg: ArrayLike, x: FloatArray, y: FloatArray,
                     z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Rotate an ECEF vector onto the local east/north/up axes at (lat, lon): the inverse of the above."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sin_lat, cos_lat, sin_lon, cos_lon = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    radial = cos_lon * x + sin_lon * y  # component in the equatorial plane, towards lon
    return (cos_lon * y - sin_lon * x,
            cos_lat * z - sin_lat * radial,
            cos_lat * radial + sin_lat * z)


class LocalFrame:
    """WGS84 <-> local ENU (east, north, up; metres) with the ground station as origin.

    One pyproj Transformer per origin, from a ``cart`` + ``topocentric`` pipeline.
    Vectorised: every method takes scalars or arrays (broadcast together) and returns
    float64 arrays of the broadcast shape.  Non-finite or out-of-range inputs give
    non-finite outputs (inf/nan), never an exception.
    """

    __slots__ = ("_alt_m", "_lat_deg", "_lon_deg", "_transformer")

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0 and np.isfinite(alt_m)):
            raise ValueError(f"invalid frame origin lat={lat_deg!r} deg, lon={lon_deg!r} deg, alt={alt_m!r} m")
        self._lat_deg = float(lat_deg)
        self._lon_deg = float(lon_deg)
        self._alt_m = float(alt_m)
        self._transformer = Transformer.from_pipeline(
            "+proj=pipeline +step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={self._lat_deg!r} +lon_0={self._lon_deg!r} "
            f"+h_0={self._alt_m!r}"
        )

    @property
    def lat_deg(self) -> float:
        return self._lat_deg

    @property
    def lon_deg(self) -> float:
        return self._lon_deg

    @property
    def alt_m(self) -> float:
        return self._alt_m

    def __repr__(self) -> str:
        return f"LocalFrame(lat_deg={self._lat_deg!r}, lon_deg={self._lon_deg!r}, alt_m={self._alt_m!r})"

    def to_enu(self, lat_deg: ArrayLike, lon_deg: ArrayLike,
               h_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Geodetic (deg, deg, m) -> east, north, up (m) in the station frame."""
        lat, lon, h = _arrays(lat_deg, lon_deg, h_m)
        east, north, up = self._transformer.transform(lon, lat, h)
        return np.asarray(east), np.asarray(north), np.asarray(up)

    def to_geodetic(self, east_m: ArrayLike, north_m: ArrayLike,
                    up_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """East, north, up (m) in the station frame -> lat (deg), lon (deg), h (m)."""
        east, north, up = _arrays(east_m, north_m, up_m)
        lon, lat, h = self._transformer.transform(east, north, up, direction=TransformDirection.INVERSE)
        return np.asarray(lat), np.asarray(lon), np.asarray(h)

    def geodetic_at_altitude(self, east_m: ArrayLike, north_m: ArrayLike,
                             alt_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Lat, lon (deg) of the point with topocentric (east, north) and height ``alt_m``.

        The inverse of ``to_enu(lat, lon, alt)[:2]``: iterates on ``up`` (the frame's
        up is not the point's vertical, so the height alone does not give it).  Used by
        the simulator so that gcs finds its targets exactly where they were put.
        """
        east, north, alt = _arrays(east_m, north_m, alt_m)
        # First guess: the ellipsoid falls away from the tangent plane by ~d^2 / 2R.
        up = alt - self._alt_m - (east * east + north * north) / (2.0 * _WGS84_A_M)
        for _ in range(_ALT_MAX_ITERATIONS):
            lat, lon, h = self.to_geodetic(east, north, up)
            error = alt - h
            if not np.any(np.abs(error) > _ALT_TOLERANCE_M):  # also stops on nan
                break
            up = up + error  # d h / d up = cos(tilt) ~ 1: converges in 2-3 steps
        return lat, lon

    def velocity_to_frame(self, lat_deg: ArrayLike, lon_deg: ArrayLike, v_north_mps: ArrayLike,
                          v_east_mps: ArrayLike, v_up_mps: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """A velocity on the target's own north/east/up axes at (lat, lon) -> station east, north, up (m/s).

        Rotation through ECEF basis vectors; the target's and the station's axes differ
        by the angle between their normals (~0.45 deg at 50 km).
        """
        lat, lon, vn, ve, vu = _arrays(lat_deg, lon_deg, v_north_mps, v_east_mps, v_up_mps)
        return _local_from_ecef(self._lat_deg, self._lon_deg, *_ecef_from_local(lat, lon, ve, vn, vu))

    def velocity_from_frame(self, lat_deg: ArrayLike, lon_deg: ArrayLike, v_east_mps: ArrayLike,
                            v_north_mps: ArrayLike, v_up_mps: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Station east, north, up (m/s) -> the target's own north, east, up at (lat, lon): the inverse."""
        lat, lon, ve, vn, vu = _arrays(lat_deg, lon_deg, v_east_mps, v_north_mps, v_up_mps)
        east, north, up = _local_from_ecef(lat, lon, *_ecef_from_local(self._lat_deg, self._lon_deg, ve, vn, vu))
        return north, east, up


def north_east_offset_m(lat0_deg: float, lon0_deg: float, lat1_deg: float, lon1_deg: float,
                        h_m: float = 0.0) -> tuple[float, float]:
    """North, east (m) from point 0 to point 1 on the local level at their mid-latitude.

    For nearby points (a few km: finite differences of one target's successive
    positions); scalar and cheap, no pyproj.  Uses the WGS84 meridional and
    prime-vertical radii of curvature at height ``h_m``.
    """
    lat_mid = math.radians(0.5 * (lat0_deg + lat1_deg))
    sin_lat = math.sin(lat_mid)
    w2 = 1.0 - _WGS84_E2 * sin_lat * sin_lat
    prime_vertical_m = _WGS84_A_M / math.sqrt(w2)
    meridional_m = prime_vertical_m * (1.0 - _WGS84_E2) / w2
    d_lon_deg = (lon1_deg - lon0_deg + 180.0) % 360.0 - 180.0  # across the antimeridian too
    return (math.radians(lat1_deg - lat0_deg) * (meridional_m + h_m),
            math.radians(d_lon_deg) * (prime_vertical_m + h_m) * math.cos(lat_mid))


def great_circle_m(lat0_deg: float, lon0_deg: float, lat1_deg: float, lon1_deg: float) -> float:
    """Great-circle distance (m) on the mean-radius sphere, any distance (haversine; within 0.5 % of the ellipsoid's).

    For plausibility ranges (``input.max_range_m``), not for detection geometry.  Scalar, no pyproj.
    """
    phi0, phi1 = math.radians(lat0_deg), math.radians(lat1_deg)
    s_lat = math.sin(0.5 * (phi1 - phi0))
    s_lon = math.sin(0.5 * math.radians(lon1_deg - lon0_deg))
    h = s_lat * s_lat + math.cos(phi0) * math.cos(phi1) * s_lon * s_lon
    return 2.0 * EARTH_MEAN_RADIUS_M * math.asin(math.sqrt(min(1.0, h)))


@overload
def compass_to_seed_deg(course_deg: float) -> float: ...
@overload
def compass_to_seed_deg(course_deg: FloatArray) -> FloatArray: ...
def compass_to_seed_deg(course_deg: float | FloatArray) -> float | FloatArray:
    """Course clockwise from north (MAVLink, ADS-B) -> seed heading counter-clockwise from +x (east).

    ``90 - course``, wrapped to (-180, 180].
    """
    wrapped = _wrap_360(180.0 - (90.0 - np.asarray(course_deg, dtype=np.float64)))
    return _like(course_deg, 180.0 - wrapped)


@overload
def seed_to_compass_deg(heading_deg: float) -> float: ...
@overload
def seed_to_compass_deg(heading_deg: FloatArray) -> FloatArray: ...
def seed_to_compass_deg(heading_deg: float | FloatArray) -> float | FloatArray:
    """Seed heading counter-clockwise from +x (east) -> course clockwise from north, wrapped to [0, 360)."""
    return _like(heading_deg, _wrap_360(90.0 - np.asarray(heading_deg, dtype=np.float64)))


def _wrap_360(angle_deg: FloatArray) -> FloatArray:
    """Wrap to [0, 360).  (``-1e-20 % 360`` is 360.0 in floating point: fold that back to 0.)"""
    wrapped = np.mod(angle_deg, 360.0)
    return np.where(wrapped >= 360.0, wrapped - 360.0, wrapped)


def _like(template: float | FloatArray, value: FloatArray) -> float | FloatArray:
    return value if isinstance(template, np.ndarray) else float(value)
