"""The core with other stations' tracks (``[zenoh] share_tracks``): whose conflicts a station reports."""

from __future__ import annotations

from gcs.config import Config, StationConfig
from gcs.counters import Counters
from gcs.model import PositionReport, Source
from gcs.monitor import Monitor

T0 = 1_760_000_000.0
STATION = StationConfig(lat_deg=47.0, lon_deg=8.0, alt_m=400.0)


def _conflict_pairs(tracks: dict[str, tuple[float, Source]]) -> set[tuple[str, str]]:
    """Tracks on one meridian-ish line, each at its own latitude offset, all flying north at the same
    speed except the first, which flies south into them: every pair with the first is a conflict."""
    m = Monitor(Config(station=STATION), Counters())
    pairs: set[tuple[str, str]] = set()
    for k in range(5):
        t = T0 + k
        for n, (tid, (dlat, src)) in enumerate(tracks.items()):
            vn = -30.0 if n == 0 else 30.0
            lat = 47.0 + dlat + vn * k / 111_195.0
            m.ingest(PositionReport(tid, t, lat, 8.0 + n * 1e-5, 900.0, vn, 0.0, 0.0, src))
        pairs |= {(e.a, e.b) for e in m.cycle(t + 0.5).events if type(e).__name__ == "ConflictEvent"}
    return pairs


def test_two_other_stations_vehicles_are_not_our_conflict_but_ours_against_theirs_is() -> None:
    pairs = _conflict_pairs({"sys:1@A": (0.01, Source.SHARED), "sys:2@A": (0.0, Source.SHARED),
                             "sys:1@B": (-0.001, Source.SHARED), "sys:1": (-0.002, Source.GLOBAL_POSITION),
                             "icao:ABC123": (-0.003, Source.SHARED)})
    assert ("sys:1", "sys:1@A") in pairs  # ours against theirs
    assert ("icao:ABC123", "sys:1@A") in pairs  # an ADS-B target against theirs: reported by whoever sees it
    assert not any("@" in a and "@" in b for a, b in pairs)  # A's pair, and A's against B's, are theirs
    # Without the suppression the same geometry gives those pairs: the test can fail.
    assert _conflict_pairs({"sys:1": (0.01, Source.GLOBAL_POSITION), "sys:2": (0.0, Source.GLOBAL_POSITION)})
