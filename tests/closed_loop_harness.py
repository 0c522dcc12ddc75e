"""Closed-loop runs for tests: the simulator and gcs as real processes on loopback, judged by the truth.

The simulator (``python -m sitl_fixtures.sim``) writes its own truth (``--truth-out``); the
referee (:mod:`sitl_fixtures.referee`, which shares no code with gcs) judges it.  gcs runs as
``gcs run`` (``python -m adapters.cli run``) with ``--json``; its events are read back.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sitl_fixtures import referee
from tests.simproc import sim_process

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "adapters" / "demo"
TABLE1 = DEMO / "seed_table1_copters.toml"
TABLE1_CONFIG = DEMO / "seed_table1_copters.gcs.toml"
SCENARIOS = ROOT / "sitl_fixtures" / "scenarios"
TIME_SCALE = 4.0
# Telemetry requests every vehicle gets (it streams nothing without them): not flight commands.
TELEMETRY_COMMANDS = {511, 512, 520}  # SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES
TELEMETRY_MESSAGES = {"PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "REQUEST_DATA_STREAM", "MISSION_REQUEST_LIST",
                      "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "HEARTBEAT"}


def with_keys(text: str, sysid: int, keys: str) -> str:
    """The scenario ``text`` with TOML ``keys`` added to vehicle ``sysid``'s table."""
    out, n = re.subn(rf"(\[\[vehicle\]\]\nsysid = {sysid}\n)", rf"\g<1>{keys}\n", text)
    assert n == 1, f"no vehicle {sysid} in the scenario"
    return out


@dataclass
class Run:
    events: list[dict[str, Any]]
    stderr: str
    truth: referee.RunTruth
    returncode: int

    def of(self, kind: str, **match: Any) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == kind and all(e.get(k) == v for k, v in match.items())]

    def flight_commands(self) -> list[dict[str, Any]]:
        """Every command-type message the simulator received that is not a telemetry request."""
        return [e for e in self.truth.of_kind("received") if e.get("msg") not in TELEMETRY_MESSAGES
                and not (e.get("msg") == "COMMAND_LONG" and e.get("command") in TELEMETRY_COMMANDS)]


@contextmanager
def simulator(scenario: Path, truth: Path, *transport: str, time_scale: float = TIME_SCALE,
              extra: Sequence[str] = ()) -> Iterator[dict[str, str]]:
    with sim_process(scenario, *transport, "--time-scale", str(time_scale), "--truth-out", str(truth),
                     "--duration-s", "400", *extra) as (_, ready, _):
        yield ready


def gcs_run(urls: Sequence[str], config: Path, *args: str, sim_s: float = 135.0,
            time_scale: float = TIME_SCALE) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "adapters.cli", "run", "--json", "--config", str(config),
           "--time-scale", str(time_scale), "--duration-s", str(sim_s), *args]
    for url in urls:
        cmd += ["--connect", url]
    env = {**os.environ, "GCS_LOG_LEVEL": "INFO"}
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def finish(proc: subprocess.Popen[str], timeout_s: float = 120.0) -> tuple[list[dict[str, Any]], str, int]:
    """gcs's JSON events, stderr and exit code; it is killed if it has not exited (the test then fails)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return [json.loads(line) for line in out.splitlines() if line.strip()], err, proc.returncode


def judged(tmp: Path, truth_path: Path, events: list[dict[str, Any]], err: str, code: int) -> Run:
    """The run, its truth read back; gcs's events and stderr are kept beside it for a post-mortem."""
    (tmp / "gcs.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    (tmp / "gcs.stderr").write_text(err)
    return Run(events, err, referee.load_truth(truth_path), code)


def closed_loop(tmp: Path, scenario_text: str, config: Path = TABLE1_CONFIG, *, args: Sequence[str] = (),
                transport: str = "tcp", sim_s: float = 135.0, sigterm_after_s: float | None = None,
                sim_extra: Sequence[str] = ()) -> Run:
    """Fly ``scenario_text`` with gcs in the loop; the truth is read once both have stopped."""
    scenario = tmp / "scenario.toml"
    scenario.write_text(scenario_text)
    truth_path = tmp / "truth.jsonl"
    sim_transport = ["--tcp-base", "0"] if transport == "tcp-base" else ["--tcp", "0"]
    with simulator(scenario, truth_path, *sim_transport, extra=sim_extra) as ready:
        if transport == "tcp-base":
            urls = [f"tcp:127.0.0.1:{p}" for p in ready["tcp-base"].split(",")]
        else:
            urls = [f"tcp:127.0.0.1:{ready['tcp']}"]
        proc = gcs_run(urls, config, *args, sim_s=sim_s)
        if sigterm_after_s is not None:
            time.sleep(sigterm_after_s)
            proc.send_signal(signal.SIGTERM)
        events, err, code = finish(proc)
        time.sleep(1.0)  # let the simulator log the last hand-backs before it stops
    return judged(tmp, truth_path, events, err, code)
