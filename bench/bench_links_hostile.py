"""A live link against a hostile peer: what gcs sends under a forged-HEARTBEAT flood and under spoofed senders.

    python bench/bench_links_hostile.py [--seconds S] [--senders N]

A real ``adapters.links.MavlinkLink`` on ``udpin:127.0.0.1:0``, before issue 7 (``adapters/links.py`` at
commit ``2b958a1``, loaded from git into a temporary module, with the vehicle rule of that commit) and
now; the other side is real UDP sockets on loopback that record every datagram gcs sends them (the
sniffer of ``tests/test_links_hostile.py``), with a real vehicle (heartbeat and a position every 0.2 s):

* forged: one socket loops over forged HEARTBEATs (every sysid with components 1, 2, 0 and 200,
  broadcast and gcs's own ids, types and components that are not autopilots) for ``--seconds``;
* spoofed: ``--senders`` sockets each send one valid packet that is not a heartbeat; then 3 s quiet.

Printed: datagrams gcs sent (and per second), targeted messages and their distinct targets, those
to a broadcast or own id; peers kept and datagrams per second afterwards.  One process: the flood's
thread shares the interpreter with the link, so the vehicle's positions are not a fair figure here.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from test_links_hostile import FORGED, Flood, Inbox, Wire, heartbeat, position, targeted, text  # noqa: E402

import adapters.links as new_links  # noqa: E402
from gcs.clock import ManualClock  # noqa: E402
from gcs.counters import Counters  # noqa: E402


def load_old(tmp: Path) -> ModuleType:
    path = tmp / "old_links.py"
    path.write_bytes(subprocess.run(["git", "show", "2b958a1:adapters/links.py"], cwd=ROOT, check=True,
                                    capture_output=True).stdout)
    spec = importlib.util.spec_from_file_location("old_links", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["old_links"] = module
    spec.loader.exec_module(module)
    # the vehicle rule of that commit (any component but a gimbal)
    module.is_vehicle_heartbeat = lambda t, a, c: a != 8 and t not in (6, 18, 26, 27) and c != 154  # type: ignore[attr-defined]
    return module


def run(mod: Any, scenario: str, seconds: float, senders: int) -> dict[str, int]:
    inbox = Inbox()
    link = mod.MavlinkLink("udpin:127.0.0.1:0", inbox.put, ManualClock(0.0), Counters())
    with link, Wire() as wire:
        dest = link.local_address
        veh = wire.add()
        wire.send(veh, heartbeat(1, 1), dest)
        time.sleep(0.5)
        t0, n0 = time.monotonic(), wire.count()
        if scenario == "forged":
            with Flood(wire, dest, FORGED) as flood:
                i = 0
                while time.monotonic() - t0 < seconds:
                    wire.send(veh, heartbeat(1, 1) + position(1, i), dest)
                    i += 1
                    time.sleep(0.2)
            sent = wire.count() - n0
            tg = targeted(wire.heard())
            bad = [h for h in tg if h.target is not None and (h.target[0] in (0, 255, 245) or h.target[1] == 0)]
            return {"forged_heartbeats": flood.passes * len(FORGED), "datagrams": sent, "per_s": round(sent / seconds),
                    "targeted": len(tg), "targets": len({h.target for h in tg}), "to_broadcast_or_own": len(bad)}
        for n in range(senders):
            wire.send(wire.add(), text(100 + n % 100, 1), dest)
            if n % 500 == 0:
                wire.send(veh, position(1, n), dest)
        time.sleep(1.0)
        n1 = wire.count()
        time.sleep(3.0)
        n2 = wire.count()
        peers = len(link.peers) if hasattr(link, "peers") else len(link._transport._peers)
        return {"datagrams_during": n1 - n0, "per_s_after": round((n2 - n1) / 3.0), "peers": peers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--senders", type=int, default=5000)
    args = ap.parse_args()
    logging.disable(logging.CRITICAL)
    with tempfile.TemporaryDirectory() as tmp:
        old = load_old(Path(tmp))
        for scenario in ("forged", "spoofed"):
            for name, mod in (("before", old), ("now", new_links)):
                print(scenario, name, run(mod, scenario, args.seconds, args.senders), flush=True)


if __name__ == "__main__":
    main()
