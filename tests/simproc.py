"""What several test modules share: the bundled simulator as its own process, and a link's inbox."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_router(port: int, *args: str, timeout_s: float = 15.0) -> subprocess.Popen[bytes]:
    """``gcs router ARGS`` (default ``--listen tcp/127.0.0.1:PORT``) as a real separate process,
    once it accepts connections on ``port``."""
    argv = list(args) or ["--listen", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "router", *argv], cwd=ROOT,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise AssertionError("gcs router exited at start")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return proc
        except OSError:
            if time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                raise AssertionError(f"gcs router not accepting on port {port}") from None
            time.sleep(0.1)


@contextmanager
def router_process(port: int, *args: str) -> Iterator[subprocess.Popen[bytes]]:
    """:func:`start_router`, stopped with SIGTERM on the way out (it must exit 0)."""
    proc = start_router(port, *args)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            assert proc.wait(10) == 0, "gcs router did not stop cleanly on SIGTERM"
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
