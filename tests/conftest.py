"""Shared test fixtures."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest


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
