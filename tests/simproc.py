"""What several test modules share: the bundled simulator as its own process, and a link's inbox."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from adapters.links import LinkPacket

ROOT = Path(__file__).resolve().parent.parent


@contextmanager
def sim_process(scenario: Path | str, *args: str) -> Iterator[tuple[subprocess.Popen[str], dict[str, str], str]]:
    """``python -m sitl_fixtures.sim SCENARIO ARGS`` as a real separate process, once it says READY:
    yields the process, the READY line's ``key=value`` fields and the line itself.  Stopped with
    SIGTERM (killed if it does not go) on the way out."""
    proc = subprocess.Popen([sys.executable, "-m", "sitl_fixtures.sim", str(scenario), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        if not line.startswith("READY "):
            proc.kill()
            raise AssertionError(f"simulator did not start: {line!r} {proc.communicate()[1]}")
        yield proc, dict(tok.split("=", 1) for tok in line.split()[1:]), line
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


class Inbox:
    """A link's sink: keeps every packet delivered."""

    def __init__(self) -> None:
        self.packets: list[LinkPacket] = []
        self._lock = threading.Lock()

    def put(self, packet: LinkPacket) -> None:
        with self._lock:
            self.packets.append(packet)
