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


# ---------------------------------------------------------------- the columns against the per-pair reference

class Reference:
    """The lifecycle as it was written before its state moved into columns (issue 11): one object per pair,
    a sorted walk per cycle.  The columnar lifecycle must give exactly its events and confirmations."""

    def __init__(self, confirm: int, dt: float, dd: float) -> None:
        self.confirm, self.dt, self.dd = confirm, dt, dd
        self.active: dict[tuple[str, str], list[float]] = {}  # first_seen, cycles, confirmed, entry, d

    def update(self, t: float, detected: dict[tuple[str, str], Prediction], lost: set[str]) -> list[object]:
        events: list[object] = []
        confirmed: list[tuple[str, str]] = []
        for key in sorted(self.active):
            if key not in detected:
                del self.active[key]
                events.append(ConflictCleared(t, *key, "track_lost" if lost & set(key) else "resolved"))
        for key in sorted(detected):
            p = detected[key]
            c = self.active.get(key)
            if c is None:
                c = self.active[key] = [t, 1, self.confirm <= 1, t + p.t_in_s, p.d_cpa_m]
                events.append(ConflictEvent(t, *key, p.t_in_s, p.t_out_s, p.t_cpa_s, p.d_cpa_m, bool(c[2])))
                if c[2]:
                    confirmed.append(key)
                continue
            c[1] += 1
            inside_both = p.t_in_s == 0.0 and c[3] <= t
            moved = not inside_both and abs(t + p.t_in_s - c[3]) > self.dt
            changed = moved or (p.t_cpa_s > 0.0 and abs(p.d_cpa_m - c[4]) > self.dd)
            if not c[2] and c[1] >= self.confirm:
                c[2] = True
                confirmed.append(key)
            elif not changed:
                continue
            c[3], c[4] = t + p.t_in_s, p.d_cpa_m
            events.append(ConflictEvent(t, *key, p.t_in_s, p.t_out_s, p.t_cpa_s, p.d_cpa_m, bool(c[2])))
        events.append(("confirmed", confirmed))
        return events


@pytest.mark.parametrize("seed", range(8))
def test_the_columns_give_the_reference_events_cycle_by_cycle(seed: int) -> None:
    import numpy as np

    rng = np.random.default_rng(seed)
    ids = [f"t{k:02d}" for k in rng.permutation(14)] + ["sys:1", "sys:10", "sys:2"]  # serials not in name order
    pairs = [(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]]
    confirm = int(rng.integers(1, 4))
    lc, ref = ConflictLifecycle(confirm, 2.0, 10.0), Reference(confirm, 2.0, 10.0)
    t = 1000.0
    for _ in range(40):
        t += 1.0
        chosen = rng.random(len(pairs)) < rng.uniform(0.05, 0.4)
        lost = {x for x in ids if rng.random() < 0.05}  # dropped this cycle (as the monitor does: forgotten
        lc.forget(lost)  # first, not detected in it; they may come back later, as new tracks)
        detected = {}
        for (a, b), take in zip(pairs, chosen, strict=True):
            if take and a not in lost and b not in lost:
                t_in = float(rng.choice([0.0, rng.uniform(0, 60), round(rng.uniform(0, 60))]))
                detected[(a, b) if a < b else (b, a)] = Prediction(t_in, t_in + 20.0, float(rng.choice(
                    [0.0, rng.uniform(0, 80)])), float(rng.choice([5.0, rng.uniform(0, 100)])))
        up = lc.update(t, detected, lost)
        want = ref.update(t, detected, lost)
        assert list(up.events) == want[:-1]
        assert [c.key for c in up.newly_confirmed] == want[-1][1]
        assert set(lc.active) == set(detected)
        assert all(c.cycles == ref.active[k][1] and c.confirmed == ref.active[k][2]
                   and c.first_seen_s == ref.active[k][0] for k, c in lc.active.items())


def test_most_urgent_ranks_by_entry_then_cpa_and_a_table_is_its_cycles() -> None:
    lc = ConflictLifecycle(1, 2.0, 10.0)
    lc.update(0.0, {("a", "b"): pred(30.0), ("a", "c"): pred(5.0, 50.0), ("b", "c"): pred(5.0, 20.0),
                    ("c", "d"): pred(0.0)})
    first = lc.table
    assert [c.key for c in first.most_urgent(3)] == [("c", "d"), ("b", "c"), ("a", "c")]
    assert len(first) == 4 and first.confirmed_count == 4 and first.most_urgent(0) == []
    lc.update(1.0, {("a", "b"): pred(29.0)})
    assert len(first) == 4 and [c.key for c in first] == [("a", "b"), ("a", "c"), ("b", "c"), ("c", "d")]
    assert [c.key for c in lc.table] == [("a", "b")] and lc.table[0].cycles == 2
    with pytest.raises(ValueError, match="read-only"):
        first.t_in_s[0] = 1.0


@pytest.mark.parametrize("seed", range(6))
def test_around_the_fleet_gives_exactly_the_clusters_that_hold_a_fleet_vehicle(seed: int) -> None:
    import random

    from gcs.resolution import clusters

    rng = random.Random(seed)
    names = [f"icao:{k:06X}" for k in range(60)] + [f"sys:{k}" for k in range(1, 6)]
    lc = ConflictLifecycle(2, 5.0, 50.0)
    pairs = set()
    for _ in range(rng.randrange(20, 120)):
        a, b = rng.sample(names, 2)
        pairs.add((min(a, b), max(a, b)))
    first = {k: pred(30.0) for k in sorted(pairs) if rng.random() < 0.7}  # seen twice: confirmed; the rest once
    lc.update(0.0, first)
    lc.update(1.0, {k: pred(30.0) for k in sorted(pairs)})
    table = lc.table
    fleet = [f"sys:{k}" for k in range(1, 6) if rng.random() < 0.6]
    near = table.around(lc.known_serials(fleet))
    want_groups = [g for g in clusters(table) if set(g) & set(fleet)]
    assert clusters(near) == want_groups
    inside = {x for g in want_groups for x in g} | set(fleet)
    want_pairs = sorted(c.key for c in table if c.a in inside or c.b in inside)
    assert sorted(c.key for c in near) == want_pairs  # and every pair of a track in them, confirmed or not
    assert [c.key for c in near] == sorted(c.key for c in near)
    outside = [c for c in table if c.a not in inside and c.b not in inside]
    assert len(near) + len(outside) == len(table)


def test_around_nothing_or_no_known_track_is_empty() -> None:
    lc = ConflictLifecycle(1, 5.0, 50.0)
    lc.update(0.0, {("icao:000001", "icao:000002"): pred(10.0)})
    assert len(lc.table.around([])) == 0
    assert len(lc.table.around(lc.known_serials(["sys:1"]))) == 0
    near = lc.table.around(lc.known_serials(["icao:000002"]))
    assert [c.key for c in near] == [("icao:000001", "icao:000002")]


def test_component_roots_agree_with_a_plain_union_find() -> None:
    import random

    import numpy as np

    from gcs.detect_kernel import component_roots

    rng = random.Random(3)
    for _ in range(30):
        n = rng.randrange(1, 80)
        edges = [(rng.randrange(n), rng.randrange(n)) for _ in range(rng.randrange(0, 2 * n))]
        parent = list(range(n))

        def find(x: int, parent: list[int] = parent) -> int:
            while parent[x] != x:
                x = parent[x]
            return x

        for a, b in edges:
            ra, rb = find(a), find(b)
            parent[max(ra, rb)] = min(ra, rb)
        a = np.array([e[0] for e in edges], dtype=np.int64)
        b = np.array([e[1] for e in edges], dtype=np.int64)
        assert component_roots(n, a, b).tolist() == [find(x) for x in range(n)]


def test_events_built_slot_by_slot_are_the_constructors() -> None:
    """The lifecycle builds its events through the slots (gcs.lifecycle._SET_EVENT): field order and equality."""
    import dataclasses

    lc = ConflictLifecycle(1, 5.0, 50.0)
    up = lc.update(10.0, {("a", "b"): pred(20.0, 30.0, 40.0)})
    gone = lc.update(11.0, {}, lost_tracks=["b"])
    for ev in (*up.events, *gone.events):
        cls = type(ev)
        assert cls.__slots__ == tuple(f.name for f in dataclasses.fields(cls))
        rebuilt = cls(*(getattr(ev, f.name) for f in dataclasses.fields(cls)))
        assert rebuilt == ev and hash(rebuilt) == hash(ev) and repr(rebuilt) == repr(ev)
    assert up.events == (ConflictEvent(10.0, "a", "b", 20.0, 40.0, 30.0, 30.0, True),)
    assert gone.events == (ConflictCleared(11.0, "a", "b", "track_lost"),)
