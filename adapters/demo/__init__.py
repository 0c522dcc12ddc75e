"""The demo's bundled data (package data of ``adapters``, so the demo needs no simulator package).

``seed4``: Table 1 of the seed paper, four UAVs of the fleet converging on the centre of an
18 km square, 1800 s at 2 Hz, recorded by ``python -m sitl_fixtures.make_logs`` (which writes
these files here).  ``gcs demo --replay`` replays :data:`SEED4_TLOG` with :data:`SEED4_CONFIG`.

* :data:`SEED4_TLOG`    the tlog
* :data:`SEED4_CONFIG`  its gcs configuration (D_hor 1000 m, look-ahead 300 s, fleet 1-4)
* :data:`SEED4_TRUTH`   its ground truth (``sitl_fixtures.truth``), for ``sitl_fixtures.score``
* :data:`SEED4_EVENTS`  the golden replay events (``tests/test_replay.py``)
"""

from __future__ import annotations

from pathlib import Path

DEMO_DIR = Path(__file__).resolve().parent
SEED4_TLOG = DEMO_DIR / "seed4.tlog"
SEED4_CONFIG = DEMO_DIR / "seed4.gcs.toml"
SEED4_TRUTH = DEMO_DIR / "seed4.truth.json"
SEED4_EVENTS = DEMO_DIR / "seed4.events.jsonl"
