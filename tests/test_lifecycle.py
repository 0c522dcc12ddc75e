"""The conflict lifecycle: new, confirmed, updated, cleared."""

from __future__ import annotations

import pytest

from gcs.events import ConflictCleared, ConflictEvent
from gcs.lifecycle import ConflictLifecycle, Prediction

KEY = ("sys:1", "sys:2")


def pred(t_in: float, d_cpa: float = 10.0, t_out: float | None = None) -> Prediction:
    return Prediction(t_in, t_in + 20.0 if t_out is None else t_out, t_in + 10.0, d_cpa)


def test_new_then_confirmed_after_n_consecutive_cycles() -> None:
    lc = ConflictLifecycle(3, 2.0, 10.0)
    ev0 = lc.update(100.0, {KEY: pred(30.0)})
    assert [type(e) for e in ev0.events] == [ConflictEvent]
    assert ev0.events[0].confirmed is False and not ev0.newly_confirmed
    ev1 = lc.update(101.0, {KEY: pred(29.0)})
    assert ev1.events == () and not ev1.newly_confirmed  # same absolute entry time: nothing to say
    ev2 = lc.update(102.0, {KEY: pred(28.0)})
    assert len(ev2.events) == 1 and ev2.events[0].confirmed is True
    assert [c.key for c in ev2.newly_confirmed] == [KEY]
    assert lc.update(103.0, {KEY: pred(27.0)}).newly_confirmed == ()  # confirmed only once


def test_gap_restarts_confirmation() -> None:
    lc = ConflictLifecycle(2, 2.0, 10.0)
    lc.update(0.0, {KEY: pred(30.0)})
    cleared = lc.update(1.0, {})
    assert cleared.events == (ConflictCleared(1.0, *KEY, "resolved"),)
    again = lc.update(2.0, {KEY: pred(28.0)})
    assert again.events[0].confirmed is False  # counts from scratch
    assert lc.update(3.0, {KEY: pred(27.0)}).newly_confirmed


def test_confirm_cycles_one_confirms_at_once() -> None:
    lc = ConflictLifecycle(1, 2.0, 10.0)
    up = lc.update(0.0, {KEY: pred(5.0)})
    assert up.events[0].confirmed is True and len(up.newly_confirmed) == 1


def test_material_change_is_reported_small_change_is_not() -> None:
    lc = ConflictLifecycle(1, 2.0, 10.0)
    lc.update(0.0, {KEY: pred(30.0, 10.0)})
    assert lc.update(1.0, {KEY: pred(30.5, 15.0)}).events == ()  # entry moved 1.5 s, CPA 5 m
    up = lc.update(2.0, {KEY: pred(33.0, 15.0)})  # entry moved 5 s from the reported 30
    assert len(up.events) == 1 and up.events[0].t_in_s == 33.0
    up = lc.update(3.0, {KEY: pred(32.0, 40.0)})  # CPA moved 25 m
    assert len(up.events) == 1 and up.events[0].d_cpa_m == 40.0


def test_inside_the_zone_does_not_repeat_every_cycle() -> None:
    lc = ConflictLifecycle(1, 2.0, 10.0)
    lc.update(0.0, {KEY: pred(0.0)})
    for t in range(1, 20):
        assert lc.update(float(t), {KEY: pred(0.0)}).events == ()


def test_diverging_inside_the_zone_does_not_repeat() -> None:
    lc = ConflictLifecycle(1, 2.0, 10.0)
    lc.update(0.0, {KEY: Prediction(0.0, 30.0, 0.0, 100.0)})
    for t in range(1, 20):  # past CPA: d_cpa is the current, growing distance
        assert lc.update(float(t), {KEY: Prediction(0.0, 30.0 - t, 0.0, 100.0 + 15.0 * t)}).events == ()


def test_lost_track_clears_with_reason() -> None:
    lc = ConflictLifecycle(1, 2.0, 10.0)
    lc.update(0.0, {KEY: pred(5.0), ("sys:3", "sys:4"): pred(9.0)})
    up = lc.update(1.0, {("sys:3", "sys:4"): pred(8.0)}, lost_tracks=["sys:2"])
    assert up.events == (ConflictCleared(1.0, *KEY, "track_lost"),)
    assert set(lc.active) == {("sys:3", "sys:4")}


def test_rejects_bad_confirm_cycles() -> None:
    with pytest.raises(ValueError, match="confirm_cycles"):
        ConflictLifecycle(0, 1.0, 1.0)
