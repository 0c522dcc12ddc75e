"""``gcs router``: a Zenoh router in this process until SIGINT or SIGTERM (``docs/zenoh.md``).

zenoh-python in router mode, for tests and demos; a site may run ``zenohd`` instead.  The
configuration is ``--config`` (Zenoh JSON5: TLS, ACL, ...) first, then ``--listen``;
multicast scouting is off unless the file turns it on.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from adapters.zenoh_session import open_session
from gcs.config import ZenohConfig

_log = logging.getLogger("gcs.router")

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def run_router(listen: Sequence[str], config_file: str = "", stop: threading.Event | None = None) -> int:
    """Run the router until ``stop`` is set (by default: until SIGINT or SIGTERM).

    ``listen`` empty: the endpoints of ``config_file`` (Zenoh's default if it names none).
    """
    if stop is None:
        stop = threading.Event()

        def handler(signum: int, frame: Any) -> None:
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handler)
    cfg = ZenohConfig(mode="client", config_file=config_file)
    session = open_session(cfg, mode="router", listen=list(listen) if listen else None)
    try:
        _log.info("Zenoh router %s listening on %s", session.zid(), ", ".join(listen) or "(config file)")
        sys.stderr.flush()
        while not stop.wait(0.5):
            pass
        _log.info("router stopping")
    finally:
        session.close()
    return 0
