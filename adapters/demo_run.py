"""``gcs demo``: the closed loop with no setup.

It starts the bundled simulator as its own process (``python -m sitl_fixtures.sim``, on
loopback, ``--time-scale``) with the seed's Table 1 geometry scaled to copters (1:30 in
distance, half speed, AUTO missions: unresolved, the four meet in the middle), runs the
daemon against it with the closed loop on, prints alerts, plans, commands and releases as
they happen, and stops once all four have arrived and been handed back (or after
``--timeout-s`` of wall time).  It then draws a PNG like the seed's Fig. 7 and 8: the
flown tracks (the simulator's own truth) with the planned legs, and the pairwise distance
over time with the separation line.

The simulator is started as a process, not imported: ``adapters`` never imports
``sitl_fixtures``.  The scenario and the daemon's configuration are this package's data
(``adapters/demo/``).
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from adapters.output import Consumer
from gcs.config import Config, load_config
from gcs.counters import Counters
from gcs.view import CycleView

_log = logging.getLogger("gcs.demo")

DEMO_DIR = Path(__file__).resolve().parent / "demo"
SCENARIO = DEMO_DIR / "seed_table1_copters.toml"
CONFIG = DEMO_DIR / "seed_table1_copters.gcs.toml"
ARRIVED_M = 5.0  # within this of its goal, slow, and handed back: arrived


@dataclass
class Simulator:
    """The bundled simulator as a child process."""

    scenario: Path
    time_scale: float
    truth_path: Path
    extra: Sequence[str] = ()
    proc: subprocess.Popen[str] | None = None
    ready: dict[str, str] = field(default_factory=dict)

    def start(self) -> Simulator:
        cmd = [sys.executable, "-m", "sitl_fixtures.sim", str(self.scenario), "--tcp", "0",
               "--time-scale", str(self.time_scale), "--truth-out", str(self.truth_path), *self.extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("READY"):
            self.stop()
            raise RuntimeError(f"the simulator did not start ({' '.join(cmd)}): {line.strip()!r}")
        self.ready = dict(tok.split("=", 1) for tok in line.split()[1:])
        return self

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.ready['tcp']}"

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> Simulator:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


class ArrivalWatch(Consumer):
    """A consumer that sets ``stop`` once every fleet vehicle is at its goal and handed back.

    It also keeps the plans (for the figure)."""

    def __init__(self, config: Config, stop: threading.Event) -> None:
        self.fleet = [f"sys:{s}" for s in config.fleet.sysids]
        self.stop_event = stop
        self.plans: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.arrived: set[str] = set()
        self.goals: dict[str, tuple[float, float]] = {}

    def on_cycle(self, view: CycleView) -> None:
        for ev in view.events:
            d = ev.to_dict()
            self.events.append(d)
            if d["event"] == "plan":
                self.plans.append(d)
        goals, commanded = view.goals_m, view.commanded
        snap = view.snapshot
        for t in self.fleet:
            goal = goals.get(t)
            if goal is not None:
                self.goals[t] = goal
            goal = self.goals.get(t)
            if goal is None or t not in snap.ids or t in commanded:
                continue
            k = snap.index(t)
            near = math.hypot(snap.pos_m[k, 0] - goal[0], snap.pos_m[k, 1] - goal[1]) <= ARRIVED_M
            slow = math.hypot(*snap.vel_mps[k]) < 0.5
            if near and slow:
                self.arrived.add(t)
        if self.fleet and all(t in self.arrived for t in self.fleet):
            self.stop_event.set()


def read_truth(path: Path) -> dict[str, list[tuple[float, float, float]]]:
    """The simulator's truth file: id -> [(t_s, east_m, north_m), ...]."""
    tracks: dict[str, list[tuple[float, float, float]]] = {}
    with path.open() as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # the last line may be cut off if the simulator was killed
            if rec.get("kind") == "state":
                tracks.setdefault(rec["id"], []).append((rec["t_s"], rec["e"], rec["n"]))
    return tracks


def plot(truth: dict[str, list[tuple[float, float, float]]], plans: list[dict[str, Any]], separation_m: float,
         out: Path, fleet: Sequence[str]) -> float:
    """Draw the figure; returns the minimum pairwise distance of the fleet in the truth (sampled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 6))
    ids = [t for t in fleet if t in truth]
    for t in ids:
        a = np.array(truth[t])
        ax.plot(a[:, 1], a[:, 2], lw=2, label=f"{t} flown")
        ax.plot(a[0, 1], a[0, 2], "o", color="k", ms=4)
    for p in plans:
        for u in p["uavs"]:
            path = np.array(u["path_m"])
            ax.plot(path[:, 0], path[:, 1], ":", lw=1, color="grey")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("flown tracks (simulator truth), planned legs dotted")
    ax.legend(fontsize=8)
    dmin = math.inf
    for i, a_id in enumerate(ids):
        for b_id in ids[i + 1:]:
            a, b = np.array(truth[a_id]), np.array(truth[b_id])
            n = min(len(a), len(b))
            d = np.hypot(a[:n, 1] - b[:n, 1], a[:n, 2] - b[:n, 2])
            dmin = min(dmin, float(d.min()))
            bx.plot(a[:n, 0], d, lw=1, label=f"{a_id}~{b_id}")
    bx.axhline(separation_m, color="r", ls="--", label=f"separation {separation_m:g} m")
    bx.set_xlabel("sim time (s)")
    bx.set_ylabel("pairwise distance (m)")
    bx.set_ylim(bottom=0)
    bx.set_title(f"pairwise distance (min {dmin:.1f} m)")
    bx.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return dmin


def demo_config(overrides: Sequence[str] = ()) -> Config:
    """The bundled closed-loop demo's configuration, with ``--set`` overrides."""
    return load_config(CONFIG.read_text(), {}, overrides, source=f"bundled demo config {CONFIG}")


def run_demo(consumers: Sequence[Any], counters: Counters, stop: threading.Event, config: Config | None = None, *,
             time_scale: float = 4.0, plot_path: str | None = "gcs-demo.png", timeout_s: float = 110.0) -> int:
    """The closed-loop demo (``gcs demo``); exit status 0 when all four arrived."""
    from adapters import runner

    if config is None:
        config = demo_config()
    watch = ArrivalWatch(config, stop)
    with tempfile.TemporaryDirectory(prefix="gcs-demo-") as tmp:
        truth_path = Path(tmp) / "truth.jsonl"
        with Simulator(SCENARIO, time_scale, truth_path) as sim:
            _log.info("simulator serving %s at %gx real time", sim.url, time_scale)
            timer = threading.Timer(timeout_s, stop.set)
            timer.daemon = True
            timer.start()
            t0 = time.monotonic()
            try:
                runner.run_live([sim.url], config, counters, [*consumers, watch], stop=stop, time_scale=time_scale)
            finally:
                timer.cancel()
            wall = time.monotonic() - t0
        arrived = len(watch.arrived)
        _log.info("demo: %d of %d arrived and handed back in %.1f s of wall time", arrived, len(watch.fleet), wall)
        if plot_path:
            try:
                dmin = plot(read_truth(truth_path), watch.plans, config.detection.horizontal_separation_m,
                            Path(plot_path), watch.fleet)
            except ImportError:
                _log.error("the figure needs matplotlib (pip install 'gcs[plot]')")
            else:
                _log.info("demo: figure written to %s (minimum pairwise distance %.1f m, separation %g m)",
                          plot_path, dmin, config.detection.horizontal_separation_m)
    return 0 if arrived == len(watch.fleet) else 1
