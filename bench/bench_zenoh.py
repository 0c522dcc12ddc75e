"""Zenoh: end-to-end alert latency, and sustained publishing of 1,000 tracks at 5 Hz.

    python bench/bench_zenoh.py [--trials N] [--tracks N] [--seconds S] [--repeat R] [--write]

**Latency.**  ``gcs router`` and a ``gcs run --connect udpin:127.0.0.1:P --json`` daemon with
``[zenoh] enabled`` each in its own process; this process subscribes to ``gcs/lat/events``.  Every
``--every-s`` it sends, over real UDP, one GLOBAL_POSITION_INT of each of two new vehicles 2 km apart
head-on (a conflict as soon as both are tracked), and notes the wall time right after the second
left.  For each trial: the daemon's ``conflict`` event (its ``time`` is the cycle time T, UNIX s on
the daemon's wall clock, the same clock as this process), and the wall time that event arrived here
over Zenoh.  Reported: *beyond the cycle* = arrival - T (the live loop runs the cycle at T + 20 ms,
``LIVE_GRACE_S``, so this holds that grace, the detection cycle itself, the publisher's queue, the
router and both sessions), and the same minus the grace; *wait for the cycle* = T - send (0 to
``cycle_s``: when the message fell in the cycle); *total* = arrival - send.

**Sustained.**  A tlog of ``--tracks`` ADS-B targets reporting at 5 Hz (staggered) over ``--seconds``,
replayed at real time (x1) through the pipeline (:class:`adapters.runner.Pipeline`, the loop of
``gcs replay --speed 1``) with ``detection.cycle_s`` = 0.2, without and with a
:class:`~adapters.zenoh_pub.ZenohPublisher` publishing through ``gcs router`` (its own process) to a
subscriber in another process (this script, ``--subscriber``) that counts what arrives.  Cycle time:
the wall and thread CPU time of each loop step that ran a cycle (detection and every consumer's
``on_cycle``: what the publisher adds to the cycle).  Drops: state samples the publisher dropped
(``zenoh_state_dropped``), and track samples published but not received by the subscriber.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from benchdoc import emit, load, machine  # noqa: E402

from adapters.decode import Translator  # noqa: E402
from adapters.mav import mavlink  # noqa: E402
from adapters.output import Consumer  # noqa: E402
from adapters.recording import TlogWriter  # noqa: E402
from adapters.runner import Pipeline  # noqa: E402
from adapters.tlog import TlogReader  # noqa: E402
from adapters.zenoh_session import open_session  # noqa: E402
from gcs.config import ZenohConfig, load_config  # noqa: E402
from gcs.counters import Counters  # noqa: E402
from gcs.geodesy import LocalFrame  # noqa: E402
from gcs.view import CycleView  # noqa: E402

SECTION = "## Zenoh"
LAT0, LON0, ALT0 = 30.0, 120.0, 10.0
LIVE_GRACE_MS = 20.0  # adapters.runner.LIVE_GRACE_S
WARMUP = 5  # latency trials left out (the daemon's first cycles)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def router(port: int) -> Iterator[subprocess.Popen[bytes]]:
    proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                            cwd=ROOT, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 15
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("gcs router did not start") from None
                time.sleep(0.1)
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q)) if values else math.nan


# -- latency ------------------------------------------------------------------------------------

LATENCY_CONFIG = """[station]
lat_deg = 30.0
lon_deg = 120.0
alt_m = 10.0

[detection]
horizontal_separation_m = 1000.0
vertical_separation_m = 100.0
lookahead_s = 120.0
max_horizontal_speed_mps = 80.0
cycle_s = {cycle_s}
confirm_cycles = 3
track_timeout_s = 2.0
"""


class Arrivals:
    """The bench's Zenoh subscriber: each conflict entry (pair, cycle time T, arrival wall time)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.conflicts: list[tuple[str, str, float, float]] = []
        self.health = 0

    def events(self, sample: Any) -> None:
        now = time.time()
        d = json.loads(sample.payload.to_string())
        if d.get("event") == "conflict" and not d["confirmed"]:
            with self.lock:
                self.conflicts.append((d["a"], d["b"], d["time"], now))

    def on_health(self, sample: Any) -> None:
        with self.lock:
            self.health += 1


def latency(trials: int, cycle_s: float, every_s: float, tmp: Path) -> dict[str, Any]:
    zport, uport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    cfg = tmp / "latency.gcs.toml"
    cfg.write_text(LATENCY_CONFIG.format(cycle_s=cycle_s))
    frame = LocalFrame(LAT0, LON0, ALT0)
    arrivals = Arrivals()
    sent: list[tuple[str, str, float]] = []
    with router(zport), open(tmp / "latency.jsonl", "w") as out:
        session = open_session(ZenohConfig(connect=(endpoint,)))
        daemon = None
        try:
            subs = [session.declare_subscriber("gcs/lat/events", arrivals.events),
                    session.declare_subscriber("gcs/lat/health", arrivals.on_health)]
            daemon = subprocess.Popen(
                [sys.executable, "-m", "adapters.cli", "run", "--connect", f"udpin:127.0.0.1:{uport}", "--config",
                 str(cfg), "--json", "--set", "zenoh.enabled=true", "--set", f'zenoh.connect=["{endpoint}"]',
                 "--set", "zenoh.station=lat"], cwd=ROOT, stdout=out, stderr=subprocess.DEVNULL)
            deadline = time.monotonic() + 30
            while not any(r.ok is not None for r in session.get("gcs/lat/snapshot", timeout=1.0)):
                if time.monotonic() > deadline or daemon.poll() is not None:  # its publisher reaches us
                    raise RuntimeError("the daemon's snapshot queryable did not answer")
                time.sleep(0.1)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            mavs = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in range(1, 256)}
            start = time.monotonic()
            for k in range(trials):
                a = (2 * k) % 250 + 1
                north_m = 5000.0 * (k % 20) - 50000.0
                packets = []
                for sysid, east_m, ve in ((a, -1000.0, 50.0), (a + 1, 1000.0, -50.0)):
                    lat, lon = frame.geodetic_at_altitude(east_m, north_m, 500.0)
                    msg = mavs[sysid].global_position_int_encode(k, round(float(lat) * 1e7), round(float(lon) * 1e7),
                                                                 500_000, 490_000, 0, round(ve * 100), 0, 0xFFFF)
                    packets.append(bytes(msg.pack(mavs[sysid])))
                for p in packets:
                    sock.sendto(p, ("127.0.0.1", uport))
                sent.append((f"sys:{a}", f"sys:{a + 1}", time.time()))
                delay = start + (k + 1) * every_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            sock.close()
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                with arrivals.lock:
                    if len(arrivals.conflicts) >= trials:
                        break
                time.sleep(0.1)
            time.sleep(3 * cycle_s)
            for sub in subs:
                sub.undeclare()
        finally:
            if daemon is not None:
                daemon.send_signal(signal.SIGTERM)
                try:
                    daemon.wait(20)
                except subprocess.TimeoutExpired:
                    daemon.kill()
                    daemon.wait()
            session.close()
    # Each trial: the first entry of its pair at a cycle not before it was sent.
    by_pair: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for a, b, t_cycle, t_recv in arrivals.conflicts:  # a pair's ids come sorted as text ("sys:10" < "sys:9")
        by_pair.setdefault((min(a, b), max(a, b)), []).append((t_cycle, t_recv))
    beyond, wait, total = [], [], []
    missing = 0
    for k, (a, b, t_send) in enumerate(sent):
        pair = (min(a, b), max(a, b))
        cands = [c for c in by_pair.get(pair, []) if c[0] >= t_send - 0.05]
        if not cands:
            missing += k >= WARMUP
            continue
        t_cycle, t_recv = min(cands)
        by_pair[pair].remove((t_cycle, t_recv))
        if k < WARMUP:
            continue
        beyond.append((t_recv - t_cycle) * 1e3)
        wait.append((t_cycle - t_send) * 1e3)
        total.append((t_recv - t_send) * 1e3)
    return {"trials": trials - WARMUP, "matched": len(beyond), "missing": missing, "cycle_s": cycle_s, "every_s": every_s,
            "beyond_ms": beyond, "wait_ms": wait, "total_ms": total}


# -- sustained publishing ------------------------------------------------------------------------

ADSB_FLAGS = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_HEADING
              | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN
              | mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID)
T0 = 1_700_000_000.0


def traffic_log(path: Path, tracks: int, seconds: float, rate_hz: float = 5.0, seed: int = 1) -> int:
    """``tracks`` ADS-B targets uniform over a 40 km square at 150-3000 m, 20-70 m/s, constant velocity,
    each reporting at ``rate_hz`` (phases staggered), for ``seconds``; the records written."""
    rng = np.random.default_rng(seed)
    frame = LocalFrame(LAT0, LON0, ALT0)
    e0, n0 = rng.uniform(-20000, 20000, tracks), rng.uniform(-20000, 20000, tracks)
    alt = rng.uniform(150, 3000, tracks)
    speed, course = rng.uniform(20, 70, tracks), rng.uniform(0, 360, tracks)
    ve, vn = speed * np.sin(np.radians(course)), speed * np.cos(np.radians(course))
    phase = rng.uniform(0, 1 / rate_hz, tracks)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    writer = TlogWriter(path).start()
    n = 0
    try:
        for step in range(int(seconds * rate_hz)):
            t = step / rate_hz + phase
            lat, lon = frame.geodetic_at_altitude(e0 + ve * t, n0 + vn * t, alt)
            for k in np.argsort(t, kind="stable"):
                msg = mav.adsb_vehicle_encode(0x100000 + int(k), round(float(lat[k]) * 1e7), round(float(lon[k]) * 1e7),
                                              mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC, round(float(alt[k]) * 1000),
                                              round(float(course[k]) * 100) % 36000, round(float(speed[k]) * 100), 0,
                                              f"T{k:05d}".encode(), 0, 1, ADSB_FLAGS, 0)
                writer.write(T0 + float(t[k]), bytes(msg.pack(mav)))
                n += 1
    finally:
        writer.stop()
    return n


SUSTAINED_CONFIG = """[station]
lat_deg = 30.0
lon_deg = 120.0
alt_m = 10.0

[detection]
cycle_s = 0.2
"""


class TrackCount(Consumer):
    def __init__(self) -> None:
        self.samples = 0

    def on_cycle(self, view: CycleView) -> None:
        self.samples += len(view.snapshot.ids)


def subscriber_main(endpoint: str, station: str) -> int:
    """``--subscriber``: count track and health samples until SIGTERM, then print the counts as JSON."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    counts = {"tracks": 0, "health": 0}
    keys: set[str] = set()
    lock = threading.Lock()

    def on_track(sample: Any) -> None:
        with lock:
            counts["tracks"] += 1
            keys.add(str(sample.key_expr))

    def on_health(sample: Any) -> None:
        with lock:
            counts["health"] += 1

    session = open_session(ZenohConfig(connect=(endpoint,)))
    try:
        subs = [session.declare_subscriber(f"gcs/{station}/tracks/**", on_track),
                session.declare_subscriber(f"gcs/{station}/health", on_health)]
        print("READY", flush=True)
        stop.wait()
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()
    with lock:
        print(json.dumps({**counts, "keys": len(keys)}), flush=True)
    return 0


def paced(path: Path, config: Any, counters: Counters, consumers: list[Any]) -> dict[str, Any]:
    """``gcs replay --speed 1``'s loop (one segment), timing each step that ran a cycle."""
    wall_ms, cpu_ms = [], []
    wall0 = log0 = None
    with TlogReader(path, counters, want_ids=Translator.WANTED_IDS) as reader, \
            Pipeline(config, counters, consumers) as pipe:
        for rec in reader:
            now = rec.time_s
            if wall0 is None:
                wall0, log0 = time.monotonic(), now
            delay = wall0 + (now - log0) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            cycles = pipe.monitor.cycles
            t0, c0 = time.perf_counter(), time.thread_time()
            pipe.step(now, rec)
            if pipe.monitor.cycles > cycles:
                wall_ms.append((time.perf_counter() - t0) * 1e3)
                cpu_ms.append((time.thread_time() - c0) * 1e3)
        pipe.finish()
    late = wall0 is not None and time.monotonic() - wall0
    return {"wall_ms": wall_ms[5:], "cpu_ms": cpu_ms[5:], "run_s": late}


def sustained(log: Path, with_zenoh: bool, tmp: Path) -> dict[str, Any]:
    config = load_config(SUSTAINED_CONFIG)
    counters = Counters()
    count = TrackCount()
    if not with_zenoh:
        return {**paced(log, config, counters, [count]), "samples": count.samples}
    import dataclasses

    from adapters.zenoh_pub import ZenohPublisher

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zcfg = ZenohConfig(enabled=True, station="sus", connect=(endpoint,))
    config = dataclasses.replace(config, zenoh=zcfg)
    with router(port):
        sub = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--subscriber", endpoint, "sus"],
                               cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            assert sub.stdout is not None and sub.stdout.readline().strip() == "READY"
            time.sleep(0.5)
            pub = ZenohPublisher(zcfg, counters)
            pub.start()
            try:
                if not pub.connected.wait(15):
                    raise RuntimeError("the publisher did not connect")
                time.sleep(0.5)
                fwd = Forward(pub)
                res = paced(log, config, counters, [count, fwd])
                deadline = time.monotonic() + 10
                while pub.pending and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(1.0)  # the last puts on their way before the session closes
            finally:
                pub.stop()
            time.sleep(1.0)
            sub.send_signal(signal.SIGTERM)
            got = json.loads(sub.communicate(timeout=20)[0].strip().splitlines()[-1])
        finally:
            if sub.poll() is None:
                sub.kill()
                sub.wait()
    return {**res, "samples": count.samples, "received": got, "dropped": counters["zenoh_state_dropped"],
            "failed": counters["zenoh_publish_failed"], "no_router": counters["zenoh_no_router"],
            "published": pub.published, "max_alert_depth": pub.max_alert_depth, "on_cycle_ms": fwd.on_cycle_ms[5:]}


class Forward(Consumer):
    """Hands views to a publisher started and stopped by the bench (so it is connected before the run),
    timing its ``on_cycle`` (wall ms)."""

    def __init__(self, pub: Any) -> None:
        self.pub = pub
        self.on_cycle_ms: list[float] = []

    def on_cycle(self, view: CycleView) -> None:
        t0 = time.perf_counter()
        self.pub.on_cycle(view)
        self.on_cycle_ms.append((time.perf_counter() - t0) * 1e3)


# -- report ----------------------------------------------------------------------------------------

def fmt(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:.1f}"


def report(lat: dict[str, Any], runs: list[tuple[bool, dict[str, Any]]], args: argparse.Namespace,
           load0: str, load1: str, records: int) -> str:
    b, w, tot = lat["beyond_ms"], lat["wait_ms"], lat["total_ms"]
    bg = [x - LIVE_GRACE_MS for x in b]
    lines = [SECTION, "",
             f"`python bench/bench_zenoh.py --trials {args.trials} --tracks {args.tracks} --seconds {args.seconds:g} "
             f"--repeat {args.repeat}`, {datetime.date.today().isoformat()}, "
             f"{machine('numpy', 'pymavlink', 'eclipse-zenoh')} (2-core shared Xeon). "
             f"Load average {load0} before, {load1} after.", "",
             "**End-to-end alert latency**: a MAVLink message in (real UDP, to a `gcs run --connect udpin:...` "
             "daemon process with `[zenoh] enabled`) to its `conflict` event received on Zenoh in another process "
             f"(the bench), through `gcs router` (a third process). {lat['matched']} of {lat['trials']} trials matched "
             f"(missing {lat['missing']}), `cycle_s` = {lat['cycle_s']:g}, a new head-on pair every "
             f"{lat['every_s']:g} s. T = the event's `time` (the cycle time, the daemon's wall clock).", "",
             "| measure | p50 ms | p99 ms | max ms |", "| --- | ---: | ---: | ---: |",
             f"| beyond the cycle: arrival - T | {fmt(pct(b, 50))} | {fmt(pct(b, 99))} | {fmt(max(b, default=math.nan))} |",
             f"| beyond the cycle's start: arrival - (T + 20 ms live grace) | {fmt(pct(bg, 50))} | {fmt(pct(bg, 99))} "
             f"| {fmt(max(bg, default=math.nan))} |",
             f"| wait for the cycle: T - send | {fmt(pct(w, 50))} | {fmt(pct(w, 99))} | {fmt(max(w, default=math.nan))} |",
             f"| total: arrival - send | {fmt(pct(tot, 50))} | {fmt(pct(tot, 99))} | {fmt(max(tot, default=math.nan))} |",
             "",
             f"Target: p99 under 20 ms beyond the detection cycle: p99 {fmt(pct(b, 99))} ms from the cycle time, of "
             f"which the live loop's fixed 20 ms grace (`LIVE_GRACE_S`: a cycle at T runs at T + 20 ms so that a "
             f"packet stamped just before T is in it); {fmt(pct(bg, 99))} ms from when the cycle runs "
             f"({'met' if pct(bg, 99) < 20 else 'not met'}). The cycle part is separable: the wait (T - send) is "
             "uniform over the cycle, whatever Zenoh does.", "",
             f"**Sustained publishing**: {args.tracks:,} ADS-B tracks at 5 Hz ({records:,} records, {args.seconds:g} s), "
             "replayed at real time (the loop of `gcs replay --speed 1`) with `detection.cycle_s` = 0.2, without and "
             "with a `ZenohPublisher` through `gcs router` (own process) to a subscriber in another process. "
             "Cycle: wall and thread CPU time of each loop step that ran a cycle (detection plus every consumer's "
             "`on_cycle`), first 5 cycles left out.", "",
             "| Zenoh | cycles | cycle p50 ms (wall) | p99 ms (wall) | mean ms (CPU) | p99 ms (CPU) "
             "| of which the publisher's `on_cycle`, p50 ms | cycle minus that, p50 ms | track samples "
             "| dropped (queue) | received by the subscriber | lost | health received |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for z, r in runs:
        wall, cpu = r["wall_ms"], r["cpu_ms"]
        if z:
            rec = r["received"]
            extra = (f"{r['dropped']} | {rec['tracks']:,} | {r['samples'] - rec['tracks']:,} | {rec['health']:,}")
            own = fmt(pct(r["on_cycle_ms"], 50))
            rest = fmt(pct([w - o for w, o in zip(wall, r["on_cycle_ms"], strict=False)], 50))
        else:
            extra, own, rest = "- | - | - | -", "-", fmt(pct(wall, 50))
        lines.append(f"| {'with' if z else 'without'} | {len(wall) + 5} | {fmt(pct(wall, 50))} | {fmt(pct(wall, 99))} | "
                     f"{fmt(float(np.mean(cpu)) if cpu else math.nan)} | {fmt(pct(cpu, 99))} | {own} | {rest} | {r['samples']:,} | {extra} |")
    with_z = [r for z, r in runs if z]
    without = [r for z, r in runs if not z]
    if with_z and without:
        d = float(np.mean([pct(r["wall_ms"], 50) for r in with_z]) - np.mean([pct(r["wall_ms"], 50) for r in without]))
        lost = sum(r["samples"] - r["received"]["tracks"] for r in with_z)
        dropped = sum(r["dropped"] for r in with_z)
        d99 = float(np.mean([pct(r["wall_ms"], 99) for r in with_z]) - np.mean([pct(r["wall_ms"], 99)
                                                                                for r in without]))
        rest_d = float(np.mean([pct([w - o for w, o in zip(r["wall_ms"], r["on_cycle_ms"], strict=False)], 50)
                                for r in with_z]) - np.mean([pct(r["wall_ms"], 50) for r in without]))
        p50s = [pct(r["wall_ms"], 50) for r in without]
        noise = max(p50s) - min(p50s)
        lines += ["", f"Targets: no drops ({dropped} dropped from the queue, {lost} not received: "
                      f"{'met' if dropped == 0 and lost == 0 else 'not met'}); the cycle time unchanged within noise: "
                      f"median cycle {d:+.1f} ms and p99 {d99:+.1f} ms with Zenoh, against {noise:.1f} ms between the "
                      f"runs without ({'met' if abs(d) <= max(noise, 0.5) else 'not met'}); the cycle without the "
                      f"publisher's own `on_cycle` {rest_d:+.1f} ms (the column before the samples). On the cycle's thread "
                      "the publisher queues the cycle's tracks as one batch (it scans the snapshot's sources for another "
                      "station's tracks, which it never publishes); its worker thread names, builds (WGS84, own-frame "
                      "velocity, callsign, JSON text) and puts each sample, sharing the interpreter and, here, the two "
                      "cores with the router and the subscriber process (5,000 samples/s each). Earlier the same run "
                      "gave the publisher's `on_cycle` 3.5 ms (a `TrackInfo` read per track, commit 9648803), then "
                      "1.0 ms (a tuple queued per track, commit e73dd51)."]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--every-s", type=float, default=0.23)
    ap.add_argument("--cycle-s", type=float, default=1.0)
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=1, help="sustained runs, each without then with Zenoh")
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--subscriber", nargs=2, metavar=("ENDPOINT", "STATION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.subscriber:
        return subscriber_main(*args.subscriber)
    load0 = load()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        lat = latency(args.trials, args.cycle_s, args.every_s, tmp)
        print(f"latency: {lat['matched']} matched, beyond p50 {pct(lat['beyond_ms'], 50):.1f} "
              f"p99 {pct(lat['beyond_ms'], 99):.1f} ms", file=sys.stderr)
        log = tmp / "traffic.tlog"
        records = traffic_log(log, args.tracks, args.seconds)
        runs: list[tuple[bool, dict[str, Any]]] = []
        for _ in range(args.repeat):
            for z in (False, True):
                runs.append((z, sustained(log, z, tmp)))
                r = runs[-1][1]
                print(f"sustained zenoh={z}: cycle p50 {pct(r['wall_ms'], 50):.1f} ms, "
                      f"{ {k: v for k, v in r.items() if not k.endswith('_ms')} }", file=sys.stderr)
    emit(SECTION, report(lat, runs, args, load0, load(), records), args.write)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
