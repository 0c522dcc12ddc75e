"""Tests of the pure detection core: analytic geometry, the screen against brute
force, and the reported intervals against sampled trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.config import DetectionConfig
from gcs.detection import Conflicts, DetectionParams, detect, detect_all_pairs, pair_intervals

# D_hor 100 m, D_ver 30 m, T_A 60 s, v_mh 30 m/s, v_mv 10 m/s
P = DetectionParams.from_config(DetectionConfig())
D, DV, TA = P.horizontal_separation_m, P.vertical_separation_m, P.lookahead_s

Tracks = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def two(dp: tuple[float, float], dv: tuple[float, float], dz: float = 0.0, dvz: float = 0.0,
        base_v: tuple[float, float] = (0.0, 0.0), base_vz: float = 0.0) -> Tracks:
    """Track 0 at (1000, -2000) m, 120 m altitude; track 1 offset by the relative state."""
    p0, v0 = np.array([1000.0, -2000.0]), np.array(base_v)
    pos = np.array([p0, p0 + dp])
    vel = np.array([v0, v0 + dv])
    return pos, vel, np.array([120.0, 120.0 + dz]), np.array([base_vz, base_vz + dvz])


def both(tracks: Tracks, params: DetectionParams = P) -> Conflicts:
    """detect() on the tracks, checked equal to the brute-force reference."""
    got = detect(*tracks, params)
    assert_same(got, detect_all_pairs(*tracks, params))
    return got


def assert_same(got: Conflicts, ref: Conflicts) -> None:
    np.testing.assert_array_equal(got.i, ref.i)
    np.testing.assert_array_equal(got.j, ref.j)
    for name in ("t_in_s", "t_out_s", "t_cpa_s", "d_cpa_m"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0, atol=1e-9, err_msg=name)


def one(tracks: Tracks) -> tuple[float, float, float, float]:
    c = both(tracks)
    assert len(c) == 1 and (c.i[0], c.j[0]) == (0, 1)
    return float(c.t_in_s[0]), float(c.t_out_s[0]), float(c.t_cpa_s[0]), float(c.d_cpa_m[0])


def none(tracks: Tracks) -> None:
    assert len(both(tracks)) == 0


BASES = [((0.0, 0.0), 0.0), ((7.0, -3.0), 1.5), ((-12.0, 20.0), -2.0)]


@pytest.fixture(params=BASES, ids=["still", "moving", "moving2"])
def base(request: pytest.FixtureRequest) -> dict[str, object]:
    """The same relative geometry seen with track 0 still or moving: only dp, dv count."""
    v, vz = request.param
    return {"base_v": v, "base_vz": vz}


# ---------------------------------------------------------------- analytic cases

def test_head_on(base: dict) -> None:
    # |1000 - 20 t| < 100  ->  t in (45, 55); closest at 50 s, 0 m
    assert one(two((1000, 0), (-20, 0), **base)) == pytest.approx((45, 55, 50, 0), abs=1e-9)


def test_crossing_at_90_degrees(base: dict) -> None:
    # A flies east from (-500, 0), B north from (0, -500), 10 m/s each: sqrt(2) |500 - 10 t| < 100
    half = 100 / math.sqrt(2) / 10
    got = one(two((500, -500), (-10, 10), **base))
    assert got == pytest.approx((50 - half, 50 + half, 50, 0), abs=1e-9)


def test_parallel_same_velocity_inside_is_whole_lookahead(base: dict) -> None:
    assert one(two((50, 0), (0, 0), **base)) == pytest.approx((0, TA, 0, 50), abs=1e-9)


def test_parallel_overtaking_inside(base: dict) -> None:
    # lateral offset 60 m, closing 20 m/s from 500 m behind: |-500 + 20 t| < 80 -> (21, 29)
    assert one(two((-500, 60), (20, 0), **base)) == pytest.approx((21, 29, 25, 60), abs=1e-9)


@pytest.mark.parametrize("dv", [(0.0, 0.0), (20.0, 0.0)], ids=["same-velocity", "overtaking"])
def test_parallel_outside_none(base: dict, dv: tuple[float, float]) -> None:
    none(two((-500, 150), dv, **base))


@pytest.mark.parametrize("dp", [(99.9, 0.0), (0.0, -99.9), (60.0, 79.9)])
def test_zero_relative_velocity_inside(dp: tuple[float, float]) -> None:
    t_in, t_out, t_cpa, d_cpa = one(two(dp, (0, 0), base_v=(3.0, 4.0)))
    assert (t_in, t_out, t_cpa) == (0.0, TA, 0.0)
    assert d_cpa == pytest.approx(math.hypot(*dp), abs=1e-9)


@pytest.mark.parametrize("dp", [(100.0, 0.0), (60.0, 80.0), (100.1, 0.0), (5000.0, 0.0)])
def test_zero_relative_velocity_at_or_outside_none(dp: tuple[float, float]) -> None:
    none(two(dp, (0, 0)))


def test_tiny_relative_velocity_is_zero_relative_velocity() -> None:
    # |dv|² = 1e-24 is below the epsilon: the Step 2 branch, whole look-ahead
    assert one(two((50, 0), (1e-12, 0))) == pytest.approx((0, TA, 0, 50), abs=1e-9)


def test_in_conflict_at_t0_diverging(base: dict) -> None:
    # |50 + 10 t| < 100 -> t < 5; closest approach is now
    assert one(two((50, 0), (10, 0), **base)) == pytest.approx((0, 5, 0, 50), abs=1e-9)


def test_in_conflict_at_t0_converging(base: dict) -> None:
    # |50 - 10 t| < 100 -> t in (-5, 15) -> [0, 15], closest at 5 s
    assert one(two((50, 0), (-10, 0), **base)) == pytest.approx((0, 15, 5, 0), abs=1e-9)


def test_vertical_only(base: dict) -> None:
    # co-located horizontally, 100 m apart converging at 5 m/s: |100 - 5 t| < 30 -> (14, 26)
    assert one(two((0, 0), (0, 0), dz=100, dvz=-5, **base)) == pytest.approx((14, 26, 0, 0), abs=1e-9)


def test_vertical_only_inside_and_separating() -> None:
    # 10 m apart climbing away at 2 m/s: |10 + 2 t| < 30 -> t < 10
    assert one(two((0, 0), (0, 0), dz=10, dvz=2)) == pytest.approx((0, 10, 0, 0), abs=1e-9)


def test_climbing_into_the_zone(base: dict) -> None:
    # head-on (45, 55) horizontally; B 100 m below climbing 2.5 m/s: |-100 + 2.5 t| < 30 -> (28, 52)
    assert one(two((1000, 0), (-20, 0), dz=-100, dvz=2.5, **base)) == pytest.approx((45, 52, 50, 0), abs=1e-9)


def test_climbing_through_before_the_horizontal_conflict_none() -> None:
    # vertical window (17.5, 32.5) closes before the horizontal one (45, 55) opens
    none(two((1000, 0), (-20, 0), dz=-100, dvz=4))


@pytest.mark.parametrize("dz", [30.0, -30.0, 31.0, 500.0])
def test_level_pairs_vertically_separated_none(dz: float) -> None:
    none(two((1000, 0), (-20, 0), dz=dz))


def test_level_pair_just_inside_vertically() -> None:
    assert one(two((1000, 0), (-20, 0), dz=29.9)) == pytest.approx((45, 55, 50, 0), abs=1e-9)


def test_tangent_at_exactly_d_none(base: dict) -> None:
    # passes at exactly 100 m: the open zone is never entered
    none(two((-1000, 100), (20, 0), **base))
    none(two((100, 1000), (0, -20), **base))


def test_just_inside_tangent_is_a_short_conflict() -> None:
    # min distance 99.99 m: |(-1000 + 20 t)| < sqrt(100² - 99.99²)
    half = math.sqrt(100**2 - 99.99**2) / 20
    got = one(two((-1000, 99.99), (20, 0)))
    assert got == pytest.approx((50 - half, 50 + half, 50, 99.99), abs=1e-7)


def test_conflict_beginning_after_lookahead_none() -> None:
    none(two((2000, 0), (-20, 0)))  # (95, 105)


def test_conflict_beginning_exactly_at_lookahead_none() -> None:
    none(two((1300, 0), (-20, 0)))  # (60, 70): only touches T_A


def test_conflict_running_past_lookahead_is_clipped() -> None:
    # (57.5, 67.5) -> [57.5, 60]; the CPA itself, at 62.5 s and 0 m, is reported as predicted
    # (beyond T_A: the distance at the horizon would be a misleading miss distance)
    assert one(two((1250, 0), (-20, 0))) == pytest.approx((57.5, 60, 62.5, 0), abs=1e-9)


def test_diverging_none(base: dict) -> None:
    none(two((200, 0), (10, 0), **base))
    none(two((-150, -150), (-5, -5), **base))


def test_exactly_d_apart_now_and_diverging_none(base: dict) -> None:
    none(two((100, 0), (10, 0), **base))
    none(two((60, -80), (3, -4), **base))


def test_exactly_d_apart_now_and_converging_starts_now() -> None:
    assert one(two((100, 0), (-10, 0))) == pytest.approx((0, 20, 10, 0), abs=1e-9)


def test_vertical_boundary_now_and_separating_none() -> None:
    none(two((0, 0), (0, 0), dz=30, dvz=1))


@pytest.mark.parametrize("heading_deg", [0.0, 45.0, 100.0, 225.0])  # counter-clockwise from east
def test_worst_case_of_eq1_is_found(heading_deg: float) -> None:
    # both at v_mh head-on, R_TA - 1 m apart: |3699 - 60 t| < 100 -> (59.98, 63.3) -> [59.98, 60];
    # they meet (CPA 0 m) at 3699 / 60 = 61.65 s, beyond the look-ahead
    u = np.array([math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))])
    got = one(two(tuple(3699.0 * u), tuple(-60.0 * u), base_v=tuple(30.0 * u)))
    assert got == pytest.approx((3599 / 60, 60, 3699 / 60, 0), abs=1e-9)


@pytest.mark.parametrize("axis", [(1.0, 0.0), (0.0, -1.0)])
def test_just_inside_r_ta_at_exactly_v_mh_is_found(axis: tuple[float, float]) -> None:
    # R_TA - 1 µm apart, both at exactly v_mh (slow, the grid path): in conflict for the last ~17 ns
    u = np.array(axis)
    got = one(two(tuple((3700.0 - 1e-6) * u), tuple(-60.0 * u), base_v=tuple(30.0 * u)))
    assert got[0] == pytest.approx((3600 - 1e-6) / 60, abs=1e-9) and got[1] == TA


def test_worst_case_of_layering_is_found() -> None:
    # co-located, 1229 m apart vertically (layer 1230 m) closing at 2 v_mv = 20 m/s: (59.95, 62.95)
    got = one(two((0, 0), (0, 0), dz=1229.0, dvz=-20.0, base_vz=10.0))
    assert got == pytest.approx((1199 / 20, 60, 0, 0), abs=1e-9)


def test_fast_track_beyond_r_ta_is_found() -> None:
    # an airliner at 200 m/s, 10 km out (R_TA = 3700 m), head-on with a slow drone
    c = both(two((10000, 0), (-210, 0), base_v=(10.0, 0.0)))
    assert len(c) == 1
    assert (c.t_in_s[0], c.t_out_s[0]) == pytest.approx((9900 / 210, 10100 / 210), abs=1e-9)


def test_fast_climber_beyond_layer_is_found() -> None:
    # 2000 m below (layer height 1230 m), climbing at 50 m/s, co-located horizontally
    assert one(two((0, 0), (0, 0), dz=-2000, dvz=50)) == pytest.approx((39.4, 40.6, 0, 0), abs=1e-9)


# ---------------------------------------------------------------- API and validation

def test_pairs_are_ordered_and_indices_are_original() -> None:
    far = [[50_000.0 * k, 0.0] for k in range(6)]
    pos = np.array(far)
    pos[4] = pos[1] + [40.0, 0.0]  # 1 and 4 in conflict
    pos[5] = pos[0] + [0.0, 30.0]  # 0 and 5 in conflict
    pos[2] = pos[0] + [0.0, -30.0]  # 0 and 2, and 2 and 5 (60 m apart)
    n = len(pos)
    c = both((pos, np.zeros((n, 2)), np.zeros(n), np.zeros(n)))
    assert list(zip(c.i.tolist(), c.j.tolist(), strict=True)) == [(0, 2), (0, 5), (1, 4), (2, 5)]
    assert c.i.dtype == np.int64 and c.t_in_s.dtype == np.float64


def test_empty_and_single() -> None:
    for n in (0, 1):
        c = detect(np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n), P)
        assert len(c) == 0 and c.candidates == 0
        assert c.i.shape == (0,) and c.d_cpa_m.shape == (0,)
        assert len(detect_all_pairs(np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n), P)) == 0


def test_accepts_lists() -> None:
    c = detect([[0, 0], [50, 0]], [[0, 0], [0, 0]], [0, 0], [0, 0], P)
    assert len(c) == 1


def test_results_are_read_only() -> None:
    c = detect(*two((50, 0), (0, 0)), P)
    with pytest.raises(ValueError):
        c.t_in_s[0] = 1.0


@pytest.mark.parametrize("bad", [
    (np.zeros((3, 2)), np.zeros((2, 2)), np.zeros(3), np.zeros(3)),
    (np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3), np.zeros(3)),
    (np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(4), np.zeros(3)),
    (np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), np.zeros((3, 1))),
    (np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)),
    (np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(3)),
])
def test_mismatched_shapes_raise(bad: Tracks) -> None:
    for fn in (detect, detect_all_pairs):
        with pytest.raises(ValueError, match="expected pos_m"):
            fn(*bad, P)


def test_non_finite_raises() -> None:
    pos, vel, alt, vs = two((50, 0), (0, 0))
    alt[1] = np.nan
    with pytest.raises(ValueError, match="alt_m contains non-finite"):
        detect(pos, vel, alt, vs, P)


def test_pair_intervals_shape_check() -> None:
    with pytest.raises(ValueError, match="pair_intervals"):
        pair_intervals(np.zeros((2, 2)), np.zeros((3, 2)), np.zeros(2), np.zeros(2), P)


def test_params_from_config_and_validation() -> None:
    cfg = DetectionConfig(horizontal_separation_m=50.0, lookahead_s=30.0)
    p = DetectionParams.from_config(cfg)
    assert (p.horizontal_separation_m, p.lookahead_s, p.vertical_separation_m) == (50.0, 30.0, 30.0)
    assert p.screen_radius_m == 2 * 30 * 30 + 50
    with pytest.raises(ValueError, match="lookahead_s"):
        DetectionParams(100.0, 30.0, 0.0, 30.0, 10.0)
    with pytest.raises(ValueError, match="max_vertical_speed_mps"):
        DetectionParams(100.0, 30.0, 60.0, 30.0, math.inf)


def test_screen_keeps_few_candidates_when_spread() -> None:
    """A cycle does not cost N²: spread over 100 km, few pairs pass the screen."""
    rng = np.random.default_rng(7)
    n = 3000
    c = detect(*random_tracks(rng, n, side_m=100_000.0, max_speed_mps=30.0), P)
    assert c.candidates < 0.002 * n * (n - 1) / 2


# ---------------------------------------------------------------- screen == brute force

def random_tracks(rng: np.random.Generator, n: int, side_m: float, max_speed_mps: float,
                  alt_span_m: float = 300.0, max_vs_mps: float = 12.0) -> Tracks:
    pos = rng.uniform(-side_m / 2, side_m / 2, (n, 2))
    heading = rng.uniform(0, 2 * np.pi, n)  # counter-clockwise from east
    speed = rng.uniform(0, max_speed_mps, n)
    vel = np.column_stack((speed * np.cos(heading), speed * np.sin(heading)))
    return pos, vel, rng.uniform(0, alt_span_m, n), rng.uniform(-max_vs_mps, max_vs_mps, n)


def clustered(rng: np.random.Generator, n: int) -> Tracks:
    """Blobs of tracks, many at identical positions or velocities, some fast."""
    pos, vel, alt, vs = random_tracks(rng, n, 30_000.0, 45.0, alt_span_m=2000.0, max_vs_mps=15.0)
    centres = rng.uniform(-15_000, 15_000, (8, 2))
    blob = rng.integers(0, 8, n)
    pos[: n // 2] = centres[blob[: n // 2]] + rng.normal(0, 150.0, (n // 2, 2))
    alt[: n // 2] = rng.normal(100.0, 20.0, n // 2)
    dup = rng.integers(0, n, n // 10)
    pos[dup[: len(dup) // 2]] = pos[dup[len(dup) // 2:][: len(dup) // 2]]  # identical positions
    alt[dup[::3]] = alt[0]
    vel[dup[::4]] = vel[1]  # identical velocities: zero relative velocity
    vs[dup[::2]] = 0.0  # level: dvz = 0
    pos[-5:] = pos[-10:-5] + [[100.0, 0.0]] * 5  # exactly D apart
    return pos, vel, alt, vs


def with_airliners(rng: np.random.Generator, n: int) -> Tracks:
    pos, vel, alt, vs = random_tracks(rng, n, 40_000.0, 30.0, alt_span_m=1500.0)
    k = n // 50
    vel[:k] *= 250.0 / 30.0  # up to 250 m/s
    vs[:k] = rng.uniform(-40.0, 40.0, k)
    return pos, vel, alt, vs


def very_fast(rng: np.random.Generator, n: int) -> Tracks:
    """A few tracks so fast (1-3 km/s) that their swept boxes cover far more grid cells than any other's: the
    compiled search tests them against every track instead of binning them (``detect_kernel.BIG_CELLS``)."""
    pos, vel, alt, vs = random_tracks(rng, n, 20_000.0, 30.0, alt_span_m=300.0, max_vs_mps=3.0)
    k = 12
    heading = rng.uniform(0, 2 * np.pi, k)
    speed = rng.uniform(1000.0, 3000.0, k)
    vel[:k] = np.column_stack((speed * np.cos(heading), speed * np.sin(heading)))
    pos[:k] -= vel[:k] * 20.0  # crossing the crowd 20 s from now
    return pos, vel, alt, vs


def test_very_fast_tracks_take_the_unbinned_path() -> None:
    from gcs.detect_kernel import BIG_CELLS
    from gcs.detection import _grid, _tracks

    tr = _tracks(*very_fast(np.random.default_rng(3), 1500))
    _, size, _ = _grid(tr, P)
    cell_xy = size[0]
    span_cells = (np.abs(tr.vx) * P.lookahead_s / cell_xy + 1) * (np.abs(tr.vy) * P.lookahead_s / cell_xy + 1)
    assert (span_cells[:12] > BIG_CELLS).sum() >= 6 and (span_cells[12:] < BIG_CELLS / 8).all()


def edge_of_screen(rng: np.random.Generator, pairs: int) -> Tracks:
    """Pairs at the limits of the screen, closing at the speed bounds: horizontally
    head-on from just inside R_TA (half along the grid axes, the worst case of the
    cells), and vertically from just inside a layer height."""
    h, v = pairs // 2, pairs - pairs // 2
    cap_h = P.max_horizontal_speed_mps * (1 - 1e-12)  # all slow: the grid path, not the fast one
    cap_v = P.max_vertical_speed_mps * (1 - 1e-12)
    bearing = np.where(rng.random(h) < 0.5, rng.integers(0, 4, h) * np.pi / 2 + rng.normal(0, 0.005, h),
                       rng.uniform(0, 2 * np.pi, h))  # counter-clockwise from east
    u = np.column_stack((np.cos(bearing), np.sin(bearing)))
    a_h = rng.uniform(-20_000, 20_000, (h, 2))
    b_h = a_h + u * (rng.uniform(0.995, 1.0, h) * P.screen_radius_m)[:, None]
    z_h = rng.uniform(0, 3000, h)
    a_v = rng.uniform(-20_000, 20_000, (v, 2))
    b_v = a_v + rng.uniform(-35, 35, (v, 2))
    vel_v = rng.uniform(-cap_h / 2, cap_h / 2, (v, 2))
    z_v = rng.uniform(0, 3000, v)
    dz = rng.choice([-1.0, 1.0], v) * rng.uniform(0.995, 1.0, v) * P.layer_height_m
    pos = np.vstack((a_h, b_h, a_v, b_v))
    vel = np.vstack((u * cap_h, -u * cap_h, vel_v, vel_v))
    alt = np.r_[z_h, z_h + rng.uniform(-20, 20, h), z_v, z_v + dz]
    vs = np.r_[np.zeros(2 * h), np.sign(dz) * cap_v, -np.sign(dz) * cap_v]
    return pos, vel, alt, vs


SCENARIOS = {
    "edge-of-screen": lambda rng: edge_of_screen(rng, 1500),
    "uniform-dense": lambda rng: random_tracks(rng, 3000, 20_000.0, 40.0),
    "uniform-wide-alt": lambda rng: random_tracks(rng, 3000, 50_000.0, 30.0, alt_span_m=12_000.0),
    "clustered": lambda rng: clustered(rng, 3000),
    "airliners": lambda rng: with_airliners(rng, 3000),
    "all-fast": lambda rng: random_tracks(rng, 800, 20_000.0, 200.0, max_vs_mps=30.0),
    "very-fast": lambda rng: very_fast(rng, 1500),
    "huge-span": lambda rng: (lambda t: (t[0] * 1e5, t[1], t[2], t[3]))(clustered(rng, 1500)),
    "integer-grid": lambda rng: (np.round(rng.uniform(0, 3000, (2000, 2)) / 50) * 50,
                                 np.round(rng.uniform(-30, 30, (2000, 2))),
                                 np.round(rng.uniform(0, 300, 2000) / 10) * 10,
                                 np.round(rng.uniform(-10, 10, 2000))),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_detect_equals_all_pairs(name: str) -> None:
    rng = np.random.default_rng(sum(map(ord, name)))
    tracks = SCENARIOS[name](rng)
    got, ref = detect(*tracks, P), detect_all_pairs(*tracks, P)
    assert len(ref) > 0  # the scenario must exercise something
    assert_same(got, ref)
    assert got.candidates <= ref.candidates


@pytest.mark.parametrize("params", [
    DetectionParams(300.0, 50.0, 120.0, 20.0, 5.0),
    DetectionParams(10.0, 3.0, 5.0, 2.0, 0.5),
    DetectionParams(1000.0, 150.0, 30.0, 80.0, 20.0),
], ids=["big-zone", "tiny", "airspace"])
def test_detect_equals_all_pairs_other_params(params: DetectionParams) -> None:
    rng = np.random.default_rng(11)
    for side in (2_000.0, 20_000.0):
        tracks = random_tracks(rng, 1500, side, 2.0 * params.max_horizontal_speed_mps,
                               alt_span_m=500.0, max_vs_mps=2.0 * params.max_vertical_speed_mps)
        assert_same(detect(*tracks, params), detect_all_pairs(*tracks, params))


coord = st.floats(-3000.0, 3000.0, allow_nan=False, allow_infinity=False)
speed = st.floats(-80.0, 80.0, allow_nan=False, allow_infinity=False)
rounded = st.integers(-60, 60).map(lambda k: k * 50.0)  # exact multiples of 50 m: boundary cases


@st.composite
def snapshots(draw: st.DrawFn) -> Tracks:
    n = draw(st.integers(0, 25))
    c = st.one_of(coord, rounded)
    pos = np.array([[draw(c), draw(c)] for _ in range(n)]).reshape(n, 2)
    vel = np.array([[draw(speed), draw(speed)] for _ in range(n)]).reshape(n, 2)
    alt = np.array([draw(st.one_of(st.floats(0.0, 400.0), st.sampled_from([0.0, 30.0, 60.0]))) for _ in range(n)])
    vs = np.array([draw(st.one_of(st.floats(-25.0, 25.0), st.just(0.0))) for _ in range(n)])
    return pos, vel, alt.reshape(n), vs.reshape(n)


@settings(max_examples=300, deadline=None)
@given(snapshots())
def test_detect_equals_all_pairs_hypothesis(tracks: Tracks) -> None:
    assert_same(detect(*tracks, P), detect_all_pairs(*tracks, P))


# ---------------------------------------------------------------- intervals against sampled trajectories

def test_intervals_against_sampled_trajectories() -> None:
    """At every sample time, a pair is in the zone iff the time is in its reported interval
    (up to a 1e-6 m tolerance on the distances, which keeps grazing pairs honest)."""
    rng = np.random.default_rng(3)
    n = 160
    pos, vel, alt, vs = random_tracks(rng, n, 2500.0, 25.0, alt_span_m=150.0, max_vs_mps=5.0)
    c = detect(pos, vel, alt, vs, P)
    assert len(c) > 50
    iu, ju = np.triu_indices(n, 1)
    interval = {(int(a), int(b)): (ti, to) for a, b, ti, to in zip(c.i, c.j, c.t_in_s, c.t_out_s, strict=True)}
    t_in = np.array([interval.get((int(a), int(b)), (np.inf, -np.inf))[0] for a, b in zip(iu, ju, strict=True)])
    t_out = np.array([interval.get((int(a), int(b)), (np.inf, -np.inf))[1] for a, b in zip(iu, ju, strict=True)])
    tol = 1e-6
    for t in np.linspace(0.0, TA, 2401):  # every 25 ms
        d = np.hypot(*((pos[ju] - pos[iu]) + (vel[ju] - vel[iu]) * t).T)
        dz = np.abs((alt[ju] - alt[iu]) + (vs[ju] - vs[iu]) * t)
        inside = (t > t_in) & (t < t_out)
        assert np.all(d[inside] < D + tol) and np.all(dz[inside] < DV + tol), f"t={t}: reported but not in zone"
        strictly_in_zone = (d < D - tol) & (dz < DV - tol)
        outside = (t < t_in) | (t > t_out)
        assert not np.any(strictly_in_zone & outside), f"t={t}: in zone but not reported"
    # and the closest approach is where the sampled horizontal distance is smallest
    for a, b, t_cpa, d_cpa in zip(c.i, c.j, c.t_cpa_s, c.d_cpa_m, strict=True):
        ts = np.linspace(0.0, 2.0 * max(TA, t_cpa), 6001)  # the CPA may lie beyond T_A
        d = np.hypot(*((pos[b] - pos[a])[:, None] + (vel[b] - vel[a])[:, None] * ts))
        assert d.min() >= d_cpa - 1e-9
        assert d_cpa == pytest.approx(np.hypot(*((pos[b] - pos[a]) + (vel[b] - vel[a]) * t_cpa)), abs=1e-9)
        assert abs(ts[d.argmin()] - t_cpa) <= ts[1] + 1e-9 or d.min() - d_cpa < 1e-6
