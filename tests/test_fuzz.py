"""A small seeded run of the fuzz harness (``bench/fuzz.py``): tlogs and live links under hostile input.

The bench runs it over 10^6 packets (docs/fuzz.md); here each kind gets one or a few inputs of at
most 3,000 records, with the events of its first input compared against the clean file's.  For
every kind: nothing crashes or hangs, no valid record is lost (for a destructive kind: none beside
the damaged ones), no valid packet turns up where it does not belong, the replay's events equal the
clean file's, and (live) nothing is sent to a broadcast id or a system not heard as an autopilot.
Then the harness itself: the same seed gives the same inputs, and its judge sees a lost record.
"""

from __future__ import annotations

import importlib.util
import random
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gcs_bench_fuzz", BENCH / "fuzz.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


fuzz = _load()
SEED = 1
PACKETS = 40_000


@pytest.fixture(scope="module")
def rows() -> dict[str, Any]:
    # Inputs of at most 3,000 records; a hang is a tlog read over 5 s + 20 s/MiB (the bench's budget
    # is 5 s + 2 s/MiB): the bench (docs/fuzz.md) judges speed, this test correctness, on any machine.
    rows = fuzz.run(PACKETS, SEED, events_per_kind=1, max_inputs=20, max_records=3000, hang_s_per_mib=20.0)
    return {r.kind.name: r for r in rows}


# Kinds that fail today, each with the bug it shows (strict: once it is fixed, remove it from here).
_CUT_SIGNATURE = ("a signed packet whose signature block is cut takes its missing bytes from the next packet, "
                  "which is lost (adapters/framing.py)")
KNOWN_BUGS: dict[str, str] = {}  # (the cut signature: fixed in adapters/framing.py)


@pytest.mark.slow
@pytest.mark.parametrize("name", [pytest.param(name, marks=pytest.mark.xfail(reason=KNOWN_BUGS[name], strict=True))
                                  if name in KNOWN_BUGS else name for name in fuzz.KINDS])
def test_kind_costs_no_valid_record(rows: dict[str, Any], name: str) -> None:
    row = rows[name]
    assert row.inputs > 0 and row.packets > 0
    detail = "; ".join(row.failures[:3])
    assert row.crashes == 0, detail
    assert row.hangs == 0, detail
    assert row.lost == 0, detail
    assert row.extra == 0, detail  # no valid packet where it does not belong (a far-stamped record kept)
    assert row.events_differ == 0, detail
    assert row.strangers == 0, detail  # live: nothing sent to a broadcast id or a system not heard as an autopilot


def test_same_seed_same_inputs() -> None:
    fuzz.ensure_bases()
    for kind in fuzz.KINDS.values():
        a, b = fuzz.mutate(kind, 5, 3), fuzz.mutate(kind, 5, 3)
        assert (a.data, a.units, a.clean) == (b.data, b.units, b.clean), kind.name
        c = fuzz.mutate(kind, 6, 3)
        assert (a.data, a.units) != (c.data, c.units), kind.name
        if kind.preserving and kind.target == "tlog" and kind.name != "concat":
            assert a.data != b"".join(a.clean), kind.name  # it did mutate


def test_the_judge_sees_a_lost_record(tmp_path: Path) -> None:
    """A file missing one clean record, and one with a record of its own, are caught."""
    base = fuzz.ensure_bases()[0]
    clean = list(base.records[:50])
    m = fuzz.Mutated("t", 0, base.name, base.config_text, 50, clean, data=b"".join(clean[:20] + clean[21:]))
    out = fuzz.judge_tlog(m, tmp_path / "x.tlog")
    assert (out.lost, out.extra) == (1, 0)
    m.valid = {r[8:] for r in clean}
    m.data = b"".join([*clean[:20], fuzz.restamp(clean[20], fuzz.ts_of(clean[20]) + 1), *clean[20:]])
    out = fuzz.judge_tlog(m, tmp_path / "x.tlog")
    assert (out.lost, out.extra, out.phantoms) == (0, 1, 0)


def _signed_pair() -> tuple[bytes, bytes]:
    """Records 20 and 21 of seed4, their packets signed, the first one's signature cut by 5 bytes."""
    rng = random.Random(1)
    first, second = fuzz.ensure_bases()[0].records[20:22]
    return first[:8] + fuzz.sign(first[8:], rng)[:-5], second[:8] + fuzz.sign(second[8:], rng)


def test_a_cut_signature_costs_one_record(tmp_path: Path) -> None:
    cut, after = _signed_pair()
    records = fuzz.ensure_bases()[0].records
    path = tmp_path / "cut.tlog"
    path.write_bytes(b"".join(records[:20]) + cut + after + b"".join(records[22:40]))
    got, _ = fuzz.read_records(path)
    assert got[:20] == list(records[:20]) and got[-18:] == list(records[22:40])
    assert after in got  # the record after the damaged one is read


def test_a_cut_signature_costs_one_packet() -> None:
    from adapters.framing import MavlinkFramer

    cut, after = _signed_pair()
    framer = MavlinkFramer(lambda kind, problem: None)
    got = [bytes(m.get_msgbuf()) for m in framer.feed(cut[8:] + after[8:], datagram=True)]
    assert after[8:] in got  # the packet after the damaged one is delivered
