"""The independent referee (sitl_fixtures.referee) against closed forms, dense sampling and a real run."""

from __future__ import annotations

import json
import math
import random
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_fixtures import referee
from sitl_fixtures.referee import closest_approach, load_truth, min_separation

Sample = tuple[float, float, float, float]  # t, e, n, alt


def write(path: Path, tracks: dict[str, list[Sample]], events: Sequence[dict[str, Any]] = (),
          vehicles: list[str] | None = None) -> Path:
    lines = [{"kind": "header", "scenario": "t", "tick_s": 0.05,
              "vehicles": [{"id": i} for i in (vehicles if vehicles is not None else list(tracks))], "traffic": []}]
    for tid, samples in tracks.items():
        lines += [{"kind": "state", "t_s": t, "id": tid, "e": e, "n": n, "alt": z, "ve": 0, "vn": 0, "vu": 0,
                   "mode": "AUTO"} for t, e, n, z in samples]
    lines += list(events)
    path.write_text("".join(json.dumps(doc) + "\n" for doc in lines))
    return path


def test_crossing_tracks_closest_between_samples(tmp_path: Path) -> None:
    # A: (10 t, 0); B: (60, 10 t - 50), t in [0, 10]: closest at t = 5.5, (5, 5) apart: sqrt(50),
    # while every sample (A at 0, 3, 10; B at 0, 7, 10) is farther.
    a = [(t, 10.0 * t, 0.0, 100.0) for t in (0.0, 3.0, 10.0)]
    b = [(t, 60.0, 10.0 * t - 50.0, 100.0) for t in (0.0, 7.0, 10.0)]
    truth = load_truth(write(tmp_path / "x.jsonl", {"A": a, "B": b}))
    c = closest_approach(truth, "B", "A")
    assert c is not None and (c.a, c.b) == ("A", "B")
    assert c.distance_m == pytest.approx(math.sqrt(50.0), abs=1e-9) and c.t_s == pytest.approx(5.5, abs=1e-9)
    times, dists = referee.pair_distances(truth, "A", "B")
    assert list(times) == [0.0, 3.0, 7.0, 10.0] and min(dists) > c.distance_m + 1.0


def test_a_turn_and_a_window_and_no_common_time(tmp_path: Path) -> None:
    # A flies east then turns north at t = 10 (at (100, 0)); B sits still at (110, 30).
    a = [(0.0, 0.0, 0.0, 50.0), (10.0, 100.0, 0.0, 50.0), (20.0, 100.0, 100.0, 50.0)]
    b = [(0.0, 110.0, 30.0, 50.0), (20.0, 110.0, 30.0, 50.0)]
    c_ = [(30.0, 0.0, 0.0, 50.0), (40.0, 0.0, 0.0, 50.0)]
    truth = load_truth(write(tmp_path / "t.jsonl", {"A": a, "B": b, "C": c_}))
    c = closest_approach(truth, "A", "B")
    assert c is not None and c.distance_m == pytest.approx(10.0) and c.t_s == pytest.approx(13.0)
    early = closest_approach(truth, "A", "B", t1_s=5.0)
    assert early is not None and early.t_s == 5.0 and early.distance_m == pytest.approx(math.hypot(60.0, 30.0))
    assert closest_approach(truth, "A", "C") is None
    worst = min_separation(truth)
    assert worst is not None and (worst.a, worst.b) == ("A", "B")
    assert min_separation(truth, ids=["A", "C"]) is None


def test_vertical_window_counts_only_while_the_altitudes_are_close(tmp_path: Path) -> None:
    # Same horizontal crossing as above, B 100 m up until it descends through A's altitude for t in [6, 8].
    a = [(t, 10.0 * t, 0.0, 100.0) for t in (0.0, 10.0)]
    b = [(0.0, 60.0, -50.0, 200.0), (6.0, 60.0, 10.0, 200.0), (8.0, 60.0, 30.0, 100.0), (10.0, 60.0, 50.0, 100.0)]
    truth = load_truth(write(tmp_path / "v.jsonl", {"A": a, "B": b}))
    flat = closest_approach(truth, "A", "B")
    assert flat is not None and flat.t_s == pytest.approx(5.5)
    near = closest_approach(truth, "A", "B", max_vertical_m=30.0)  # |dz| < 30 from t = 7.4 on
    assert near is not None and near.t_s == pytest.approx(7.4) and near.distance_m == pytest.approx(
        math.hypot(60.0 - 74.0, 24.0))
    assert closest_approach(truth, "A", "B", t1_s=7.0, max_vertical_m=30.0) is None


@settings(max_examples=60, deadline=None)
@given(st.integers(min_value=0, max_value=10_000))
def test_matches_dense_sampling_of_random_piecewise_tracks(seed: int) -> None:
    rng = random.Random(seed)

    def track() -> list[Sample]:
        times = sorted({0.0, 20.0, *(float(rng.randint(1, 19)) for _ in range(rng.randint(0, 6)))})
        return [(t, rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(0, 60)) for t in times]

    a, b = track(), track()
    with tempfile.TemporaryDirectory() as tmp:
        truth = load_truth(write(Path(tmp) / "r.jsonl", {"A": a, "B": b}))
    c = closest_approach(truth, "A", "B")
    assert c is not None
    ta, tb = truth.tracks["A"], truth.tracks["B"]
    ts = np.linspace(0.0, 20.0, 400_001)  # relative speeds below 300 m/s: 1.5 cm between samples
    ea, na, _ = ta.at(ts)
    eb, nb, _ = tb.at(ts)
    dense = float(np.min(np.hypot(eb - ea, nb - na)))
    assert c.distance_m <= dense + 1e-9  # exact is never above the sampled minimum ...
    assert dense - c.distance_m < 0.02  # ... and the sampled one gets close to it
    e1, n1, _ = ta.at(np.array([c.t_s]))
    e2, n2, _ = tb.at(np.array([c.t_s]))
    assert math.hypot(float(e2[0] - e1[0]), float(n2[0] - n1[0])) == pytest.approx(c.distance_m, abs=1e-9)


def test_events_arrivals_modes_commands_and_a_torn_last_line(tmp_path: Path) -> None:
    events = [
        {"kind": "mode", "t_s": 0.0, "id": "sys:1", "mode": "AUTO", "by": "scenario"},
        {"kind": "received", "t_s": 3.0, "msg": "COMMAND_LONG", "src_system": 245, "src_component": 190,
         "target_system": 1, "target_component": 1, "command": 176, "accepted": True},
        {"kind": "mode", "t_s": 3.0, "id": "sys:1", "mode": "GUIDED", "by": "command"},
        {"kind": "received", "t_s": 4.0, "msg": "SET_POSITION_TARGET_GLOBAL_INT", "src_system": 245,
         "src_component": 190, "target_system": 9, "target_component": 1, "command": None, "accepted": False},
        {"kind": "mode", "t_s": 9.0, "id": "sys:1", "mode": "AUTO", "by": "command"},
        {"kind": "waypoint", "t_s": 20.0, "id": "sys:1", "seq": 2},
        {"kind": "mission_complete", "t_s": 20.0, "id": "sys:1"},
    ]
    path = write(tmp_path / "e.jsonl", {"sys:1": [(0.0, 0, 0, 0), (20.0, 1, 1, 0)], "sys:2": [(0.0, 5, 5, 0)]},
                 events, vehicles=["sys:1", "sys:2"])
    with path.open("a") as f:
        f.write('{"kind": "state", "t_s": 20.05, "id": "sys')  # killed mid-line
    truth = load_truth(path)
    assert truth.bad_lines == 1 and truth.vehicles == ["sys:1", "sys:2"]
    assert referee.arrivals(truth) == {"sys:1": 20.0}
    assert referee.final_modes(truth) == {"sys:1": "AUTO"}
    assert [e["target_system"] for e in referee.received(truth)] == [1, 9]
    assert referee.received(truth, command=176)[0]["accepted"] is True
    assert [e["t_s"] for e in referee.received(truth, target_system=9)] == [4.0]
    doc = referee.summary(truth)
    assert doc["min_separation"]["distance_m"] == pytest.approx(math.hypot(5, 5), abs=1e-3)
    assert referee.main([str(path), "--json"]) == 0
    assert referee.main([str(tmp_path / "missing.jsonl")]) == 2
