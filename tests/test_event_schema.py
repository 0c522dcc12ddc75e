"""The JSON Schema of every gcs payload (``docs/schema/events.schema.json``) against what gcs emits.

Every event of the seed4 replay and of a real closed-loop run, hand-built instances of every event class (the closed-loop ones:
command, ack, release, alarm; the closed-loop plan form) validate; mutated ones do not, so the schema
can fail; and every event class has a branch in the schema, so the two cannot drift apart.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

import gcs.events
from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.zenoh_session import SCHEMA_VERSION
from gcs.config import load_config
from gcs.resolution import PlanEvent
from gcs.resolver import Plan
from gcs.resolver.model import UavPlan
from tests.test_replay import run_replay

SCHEMA_PATH = Path(__file__).resolve().parents[1] / "docs" / "schema" / "events.schema.json"
SCHEMA: dict[str, Any] = json.loads(SCHEMA_PATH.read_text())
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)
T = 1_700_000_000.5


def _plan(plan_id: str = "") -> PlanEvent:
    u = UavPlan("sys:1", 12.5, np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]]), np.array([15.0, 0.0]),
                np.array([0.0, 0.0]), 1)
    plan = Plan("improved+", 7, True, 12.5, 12.5, 1050.0, 3, (20.0, 12.5), (u,), "converged")
    return PlanEvent(T, ("sys:1",), ("icao:ABC123",), (("icao:ABC123", "sys:1"),), 90.0, plan,
                     plan_id=plan_id, reason="conflict" if plan_id else "", start_s=T + 1.0 if plan_id else None)


#: Hand-built instances of every event class, with their optional and nullable fields both ways.
HAND: dict[type, list[Any]] = {
    gcs.events.TrackEvent: [gcs.events.TrackEvent("track_new", T, "sys:1"),
                            gcs.events.TrackEvent("track_lost", T, "icao:ABC123")],
    gcs.events.ConflictEvent: [gcs.events.ConflictEvent(T, "sys:1", "sys:2", 10.0, 50.0, 30.0, 120.0, True)],
    gcs.events.ConflictCleared: [gcs.events.ConflictCleared(T, "sys:1", "sys:2"),
                                 gcs.events.ConflictCleared(T, "sys:1", "sys:2", "track_lost")],
    gcs.events.CommandEvent: [
        gcs.events.CommandEvent(T, "sys:1", "takeover", "sys:1@1700000000.5", mode="GUIDED", restore_mode="AUTO"),
        gcs.events.CommandEvent(T, "sys:1", "setpoint", "sys:1@1700000000.5", step=0, course_deg=90.0,
                                speed_mps=15.0, at_s=T + 1.0),
        gcs.events.CommandEvent(T, "sys:1", "hold", "sys:1@1700000000.5")],
    gcs.events.AckEvent: [gcs.events.AckEvent(T, "sys:1", "MAV_CMD_DO_SET_MODE", "ACCEPTED")],
    gcs.events.ReleaseEvent: [gcs.events.ReleaseEvent(T, "sys:1", "sys:1@1700000000.5", "AUTO", "plan_done")],
    gcs.events.AlarmEvent: [gcs.events.AlarmEvent(T, "sys:1", "pilot_took_over", "mode changed to LOITER"),
                            gcs.events.AlarmEvent(T, None, "infeasible", "no conflict-free plan")],
    gcs.events.SummaryEvent: [gcs.events.SummaryEvent(T, 10, 5, 3, 2, 1, (("bad_crc", 2), ("unknown_msg", 1))),
                              gcs.events.SummaryEvent(None, 0, 0, 0, 0, 0)],
    PlanEvent: [_plan(), _plan("sys:1@1700000000.5"),
                dataclasses.replace(_plan(), intruders=("icao:ABC123", "sys:1@B"), intents=("sys:1@B",))],
}


def errors(d: dict[str, Any]) -> list[str]:
    return [e.message for e in VALIDATOR.iter_errors(d)]


def event_classes() -> list[type]:
    """Every event class: the dataclasses of gcs.events with a JSON form, and the plan event."""
    found = [c for _, c in inspect.getmembers(gcs.events, inspect.isclass)
             if c.__module__ == gcs.events.__name__ and dataclasses.is_dataclass(c) and hasattr(c, "to_dict")]
    return [*found, PlanEvent]


def branch_kinds() -> set[str]:
    kinds: set[str] = set()
    for ref in SCHEMA["oneOf"]:
        branch = SCHEMA["$defs"][ref["$ref"].rsplit("/", 1)[1]]
        ev = branch["properties"]["event"]
        kinds |= {ev["const"]} if "const" in ev else set(ev["enum"])
    return kinds


def test_schema_is_draft_2020_12_version_1() -> None:
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    assert SCHEMA["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert SCHEMA["$id"].endswith(f"/{SCHEMA_VERSION}")
    assert SCHEMA["version"] == SCHEMA_VERSION
    assert set(SCHEMA["properties"]["event"]["enum"]) == branch_kinds()


def test_every_event_class_has_a_branch_and_a_hand_built_instance() -> None:
    classes = event_classes()
    assert len(classes) >= 9
    assert set(classes) == set(HAND), "an event class without hand-built instances here"
    kinds = {inst.to_dict()["event"] for c in classes for inst in HAND[c]}
    assert kinds <= branch_kinds(), f"event kinds without a schema branch: {kinds - branch_kinds()}"
    assert branch_kinds() - kinds == {"health", "track"}  # the payloads that are not event classes (Zenoh only)


@pytest.mark.parametrize("inst", [i for v in HAND.values() for i in v], ids=lambda i: type(i).__name__)
def test_hand_built_events_validate(inst: Any) -> None:
    d = json.loads(json.dumps(inst.to_dict()))
    assert errors(d) == []


def test_health_sample_validates() -> None:
    station = {"name": "A", "origin": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 10.0}, "sector_deg": [],
               "horizontal_separation_m": 30.0, "vertical_separation_m": 20.0, "lookahead_s": 40.0,
               "plan_separation_m": 45.0}
    vehicle = {"id": "sys:1", "sysid": 1, "autopilot": "ardupilot", "mode": "GUIDED", "link": "tcp:127.0.0.1:5760",
               "in_fleet": True, "commanded": True}
    health = {"event": "health", "time": T, "cycle_s": None, "tracks": 4, "conflicts": 1,
              "counters": {"bad_crc": 1}, "links": {}, "dropped": 0, "station": station, "vehicles": [vehicle]}
    assert errors(health) == []
    assert errors({**health, "cycle_s": 1.0}) == []
    assert errors({**health, "station": {**station, "origin": None}, "vehicles": []}) == []
    assert errors({**health, "tracks": "4"})
    assert errors({**health, "vehicles": [{**vehicle, "id": "icao:ABCDEF"}]})  # only MAVLink systems
    assert errors({k: v for k, v in health.items() if k != "station"})


@pytest.fixture(scope="module")
def seed4_events() -> list[dict[str, Any]]:
    events, _ = run_replay(SEED4_TLOG, load_config(SEED4_CONFIG.read_text()))
    return events


def test_every_event_of_the_seed4_replay_validates(seed4_events: list[dict[str, Any]]) -> None:
    assert {"track_new", "conflict", "conflict_cleared", "plan", "summary"} <= {e["event"] for e in seed4_events}
    for e in seed4_events:
        assert errors(e) == [], e["event"]


@pytest.mark.slow
def test_every_event_of_a_closed_loop_run_validates(tmp_path: Path) -> None:
    """A real closed-loop run (simulator and gcs as processes): its commands, acks, releases validate."""
    from tests.closed_loop_harness import TABLE1, closed_loop

    run = closed_loop(tmp_path, TABLE1.read_text())
    assert run.returncode == 0, run.stderr[-3000:]
    assert {"plan", "command", "ack", "release", "summary"} <= {e["event"] for e in run.events}
    assert any("plan_id" in e for e in run.of("plan"))
    for e in run.events:
        assert errors(e) == [], e


def branch_of(d: dict[str, Any]) -> dict[str, Any]:
    """The schema branch of an event object (by its ``event``)."""
    for ref in SCHEMA["oneOf"]:
        branch = SCHEMA["$defs"][ref["$ref"].rsplit("/", 1)[1]]
        ev = branch["properties"]["event"]
        if d["event"] == ev.get("const") or d["event"] in ev.get("enum", ()):
            return branch
    raise KeyError(d["event"])


def _mutations(d: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """A missing required field, a wrong type, an unknown field, an unknown kind."""
    out: list[tuple[str, dict[str, Any]]] = []
    for key in d:
        if key == "event":
            continue
        missing = copy.deepcopy(d)
        del missing[key]
        if key in branch_of(d)["required"]:
            out.append((f"missing {key}", missing))
        wrong = copy.deepcopy(d)
        wrong[key] = {"not": "this"}
        out.append((f"wrong type {key}", wrong))
    out.append(("extra field", {**d, "extra_field_m": 1.0}))
    out.append(("unknown kind", {**d, "event": "bogus"}))
    return out


@pytest.mark.parametrize("inst", [i for v in HAND.values() for i in v], ids=lambda i: type(i).__name__)
def test_mutated_events_do_not_validate(inst: Any) -> None:
    d = json.loads(json.dumps(inst.to_dict()))
    muts = _mutations(d)
    assert any(m.startswith("missing") for m, _ in muts)
    for what, bad in muts:
        assert errors(bad), f"{d['event']}: {what} validated"


def test_mutated_replay_events_do_not_validate(seed4_events: list[dict[str, Any]]) -> None:
    conflict = next(e for e in seed4_events if e["event"] == "conflict")
    plan = next(e for e in seed4_events if e["event"] == "plan")
    assert errors({**conflict, "d_cpa_m": "512"})
    assert errors({**conflict, "confirmed": 1})
    assert errors({k: v for k, v in conflict.items() if k != "t_cpa_s"})
    bad_plan = copy.deepcopy(plan)
    bad_plan["uavs"][0]["path_m"][0] = [1.0]
    assert errors(bad_plan)
    bad_plan = copy.deepcopy(plan)
    del bad_plan["uavs"][0]["course_deg"]
    assert errors(bad_plan)


# -- Zenoh payloads: track samples, health and the snapshot reply, from a replay through a real router

SNAPSHOT_VALIDATOR = jsonschema.Draft202012Validator({"$defs": SCHEMA["$defs"], "$ref": "#/$defs/snapshot"})


@pytest.fixture(scope="module")
def zenoh_samples() -> dict[str, Any]:
    """Every sample of a seed4 replay published through ``gcs router`` (its own process), and the
    snapshot replies queried mid-run and at the end."""
    import io

    from adapters.output import JsonLinesSink
    from adapters.runner import replay
    from adapters.zenoh_pub import ZenohPublisher
    from adapters.zenoh_session import open_session
    from gcs.counters import Counters
    from tests import simproc
    from tests.test_zenoh import Collector, SnapshotProbe, seed4_config

    port = simproc.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with simproc.router_process(port):
        config = seed4_config("schema", endpoint)
        coll = Collector()
        session = open_session(config.zenoh)
        try:
            sub = session.declare_subscriber("gcs/schema/**", coll)
            try:
                import time

                time.sleep(0.3)
                out = io.StringIO()
                counters = Counters()
                pub = ZenohPublisher(config.zenoh, counters)
                probe = SnapshotProbe(pub, session, out, "schema")
                replay(SEED4_TLOG, config, counters, [JsonLinesSink(out), pub, probe])
                time.sleep(0.5)
            finally:
                sub.undeclare()
        finally:
            session.close()
    samples = [json.loads(p) for kind, _, p, _ in coll.samples if kind == "SampleKind.PUT"]
    return {"samples": samples, "snapshots": [snap for snap, _, _, _ in probe.got.values()]}


def test_real_zenoh_samples_validate(zenoh_samples: dict[str, Any]) -> None:
    samples = zenoh_samples["samples"]
    kinds = {d["event"] for d in samples}
    assert {"track", "health", "conflict", "plan", "summary"} <= kinds
    for d in samples:
        assert errors(d) == [], d
    snaps = zenoh_samples["snapshots"]
    assert len(snaps) == 2 and any(s["conflicts"] for s in snaps) and all(s["tracks"] for s in snaps)
    for snap in snaps:
        assert list(SNAPSHOT_VALIDATOR.iter_errors(snap)) == []
        assert errors(snap), "a snapshot is not an event"


def test_mutated_zenoh_samples_do_not_validate(zenoh_samples: dict[str, Any]) -> None:
    track = next(d for d in zenoh_samples["samples"] if d["event"] == "track")
    health = next(d for d in zenoh_samples["samples"] if d["event"] == "health" and d["cycle_s"] is not None)
    for d in (track, health):
        muts = _mutations(d)
        assert sum(m.startswith("missing") for m, _ in muts) == len(d) - 1  # every field is required
        for what, bad in muts:
            assert errors(bad), f"{d['event']}: {what} validated"
    assert errors({**track, "lat_deg": 91.0}) and errors({**track, "source": "radar"})
    assert errors({**track, "callsign": 7}) and errors({**track, "event": "track_new"})
    live = {"udpin:0.0.0.0:14550": {"url": "udpin:0.0.0.0:14550", "connected": True, "packets_in": 3,
                                    "packets_out": 2, "vehicles": [1]}}
    assert errors({**health, "links": live}) == []
    assert errors({**health, "links": {"x": {**live["udpin:0.0.0.0:14550"], "connected": "yes"}}})
    snap = zenoh_samples["snapshots"][0]
    bad_snaps = [{k: v for k, v in snap.items() if k != key} for key in snap]
    bad_snaps += [{**snap, key: {"not": "this"}} for key in snap]
    bad_snaps += [{**snap, "extra_field": 1}, {**snap, "schema": 2},
                  {**snap, "tracks": [{**snap["tracks"][0], "lat_deg": "30"}]},
                  {**snap, "conflicts": [{**snap["tracks"][0]}]}]
    for bad in bad_snaps:
        assert list(SNAPSHOT_VALIDATOR.iter_errors(bad)), bad


def test_the_fast_json_lines_are_json_dumps_of_the_dicts() -> None:
    """ConflictEvent, ConflictCleared and TrackEvent build their lines directly (gcs.events.json_line):
    the same text as json.dumps of to_dict, for odd names and odd numbers too."""
    import random

    from gcs.events import ConflictCleared, ConflictEvent, TrackEvent, json_line

    rng = random.Random(7)
    names = ["icao:ABCDEF", "sys:1", "sys:3@station \"B\"", "sys:2@Zürich", "tab\there", "back\\slash", "", "é"]
    numbers = [0.0, -0.0, 1e-4, 0.0005, 0.0015, 2.5, 1e21, -123456.789123, float("inf"), float("-inf"),
               float("nan"), 1_760_000_000.1234, np.float64(3.14159)]
    seen = 0
    for _ in range(400):
        a, b = rng.choice(names), rng.choice(names)
        x = [rng.choice(numbers) if rng.random() < 0.5 else rng.uniform(-1e4, 1e4) for _ in range(5)]
        for ev in (ConflictEvent(x[0], a, b, x[1], x[2], x[3], x[4], rng.random() < 0.5),
                   ConflictCleared(x[0], a, b, rng.choice(("resolved", "track_lost"))),
                   TrackEvent(rng.choice(("track_new", "track_lost")), x[0], a)):
            assert json_line(ev) == json.dumps(ev.to_dict(), separators=(", ", ": ")), ev
            seen += 1
    assert seen == 1200
    summary = gcs.events.SummaryEvent(1.0, 2, 3, 4, 5, 6, (("x", 1),))
    assert json_line(summary) == json.dumps(summary.to_dict(), separators=(", ", ": "))


def test_a_json_number_is_json_dumps_of_the_number_rounded_to_the_thousandth() -> None:
    """``_num`` formats with ".3f" below 1e11: the same text as json.dumps(round(x, 3)) over every scale,
    at the halfway points, and round the switch to the long way."""
    import random

    from gcs.events import _num, _r

    rng = random.Random(11)
    values = [rng.choice((-1.0, 1.0)) * rng.random() * 2.0 ** rng.randint(-30, 50) for _ in range(100_000)]
    values += [k / 1000 + 0.0005 for k in range(-30_000, 30_000)]  # halfway, as decimals (not as doubles)
    values += [1_797_960_811 + k / 8000 for k in range(20_000)]  # UNIX times to the microsecond or so
    values += [1e11, -1e11, np.nextafter(1e11, 0.0), 99_999_999_999.9995, 5e10 + 0.0625, 0.0, -0.0, -0.0004,
               0.0004, 5, True, np.float64(2.675), float("nan"), float("inf"), -float("inf"), 1e300]
    wrong = [x for x in values if _num(x) != json.dumps(_r(x))]
    assert wrong == []


def test_the_collector_is_paused_while_events_are_made_and_restored_after() -> None:
    import gc

    from gcs.events import collector_paused

    assert gc.isenabled()
    with collector_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(ValueError), collector_paused():
        raise ValueError("a bug while making events")
    assert gc.isenabled()  # restored on the way out of a failure too
    gc.disable()
    try:
        with collector_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # a caller's own pause is left as it was
    finally:
        gc.enable()
