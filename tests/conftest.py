"""Shared test fixtures."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest


def pytest_sessionstart(session: pytest.Session) -> None:
    """Build the compiled code once, before any test: improved+'s beam search, detection's pair search and
    replay's block walk and the links' datagram walk (on a fresh clone numba compiles them, ~15 s, ~5 s, ~2 s and
    ~2 s, and caches them on disk), so
    that no test's deadline, and no daemon a test starts, pays for it."""
    from adapters import tlog_kernel, udp_batch
    from gcs import detect_kernel
    from gcs.resolver import beam_kernel

    beam_kernel.ready()
    detect_kernel.ready()
    tlog_kernel.ready()
    udp_batch.ready()


@pytest.fixture
def script_under_bin(tmp_path: Path) -> tuple[Path, Path]:
    """An executable at ``.../bin/vehicle`` that touches a marker file if anything runs it.

    ``mavutil.mavlink_connection`` runs a path that contains ``/bin/``; gcs must never.
    Returns ``(script, marker)``.
    """
    marker = tmp_path / "ran"
    script = tmp_path / "bin" / "vehicle"
    script.parent.mkdir()
    script.write_text(f"#!/bin/sh\ntouch {marker}\n")
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return script, marker
