"""Screenshots of the browser view for the README and docs/view.md (``python docs/img/view_shots.py``).

Runs the real thing on loopback and photographs it in Debian's headless Chromium:

* ``gcs demo --http`` (the closed loop against the bundled simulator): the copters
  converging, the conflicts confirmed, the plan flown, the vehicles handed back;
* the same demo with one copter that ignores its commands: the alarm banner;
* ``gcs replay seed4.tlog --http`` (the seed's Table 1 at full scale): the time slider;
* ``gcs view`` of that replay over Zenoh (a router in its own process).

Each state is a frame of the run's history (the time slider), chosen from the run's own
``--json`` events, so the pictures show what the run decided, not a moment that happened
to be caught.  Needs ``/usr/bin/chromium`` and the ``playwright`` package (``.[test]``).
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(__file__).resolve().parent
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def gcs(*args: str, out: Path) -> subprocess.Popen[str]:
    """``gcs ARGS``, its stdout to ``out`` and its stderr to ``out`` + ``.err`` (a pipe never read would fill)."""
    with out.open("w") as stdout, Path(f"{out}.err").open("w") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "adapters.cli", *args], cwd=ROOT, text=True,
                                stdout=stdout, stderr=stderr)
    proc.args_out = out  # type: ignore[attr-defined]
    return proc


def wait_stderr(proc: subprocess.Popen[str], text: str, timeout_s: float) -> str:
    err = Path(f"{proc.args_out}.err")  # type: ignore[attr-defined]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen = err.read_text()
        if text in seen:
            return seen
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    raise RuntimeError(f"no {text!r}:\n{err.read_text()[-3000:]}")


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


def events(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def shoot(page: Any, port: int, t: float, name: str) -> None:
    """Show the history frame nearest ``t`` and save the page as ``name``."""
    times = get_json(f"http://127.0.0.1:{port}/api/history")["times"]
    first = get_json(f"http://127.0.0.1:{port}/api/history")["first"]
    k = min(range(len(times)), key=lambda j: abs(times[j] - t))
    page.eval_on_selector("#slider", "(el, v) => { el.value = String(v); el.dispatchEvent(new Event('input')); }",
                          first + k)
    page.wait_for_function("t => Number(document.body.dataset.time) === t", arg=times[k])
    page.wait_for_timeout(300)
    page.screenshot(path=str(OUT / name))
    print("wrote", OUT / name)


def open_view(ctx: Any, port: int) -> Any:
    deadline = time.monotonic() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    page = ctx.new_page()
    page.goto(f"http://127.0.0.1:{port}/")
    page.wait_for_function("() => window.gcsView && window.gcsView.history.length > 1")
    return page


def demo(ctx: Any, tmp: Path) -> None:
    port = free_port()
    out = tmp / "demo.jsonl"
    proc = gcs("demo", "--json", "--http", f"127.0.0.1:{port}", "--http-wait-s", "0", "--plot", "", out=out)
    try:
        wait_stderr(proc, "the view stays up", 180)
        ev = events(out)
        conflict = next(e for e in ev if e["event"] == "conflict" and e["confirmed"])
        plan = next(e for e in ev if e["event"] == "plan")
        release = max(e["time"] for e in ev if e["event"] == "release")
        page = open_view(ctx, port)
        shoot(page, port, conflict["time"] - 8, "view_demo_converging.png")
        shoot(page, port, plan["time"], "view_demo_conflict.png")
        shoot(page, port, plan["start"] + 2.5 * plan["step_s"], "view_demo_plan.png")
        shoot(page, port, release + 3, "view_demo_released.png")
        page.close()
    finally:
        stop(proc)


def alarm(ctx: Any, tmp: Path) -> None:
    scenario = tmp / "ignoring.toml"
    text = (ROOT / "adapters" / "demo" / "seed_table1_copters.toml").read_text()
    scenario.write_text(re.sub(r"(\[\[vehicle\]\]\nsysid = 4\n)", r"\g<1>ignore_commands = true\n", text))
    sim = subprocess.Popen([sys.executable, "-m", "sitl_fixtures.sim", str(scenario), "--tcp", "0", "--time-scale",
                            "4", "--duration-s", "400"], cwd=ROOT, text=True, stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL)
    assert sim.stdout is not None
    ready = dict(tok.split("=", 1) for tok in sim.stdout.readline().split()[1:])
    port = free_port()
    out = tmp / "alarm.jsonl"
    proc = gcs("run", "--connect", f"tcp:127.0.0.1:{ready['tcp']}", "--config",
               str(ROOT / "adapters" / "demo" / "seed_table1_copters.gcs.toml"), "--time-scale", "4",
               "--duration-s", "90", "--json", "--http", f"127.0.0.1:{port}", out=out)
    try:
        page = open_view(ctx, port)
        deadline = time.monotonic() + 60
        while not any(e["event"] == "alarm" for e in events(out)):
            if time.monotonic() > deadline:
                raise RuntimeError("no alarm in 60 s")
            time.sleep(0.5)
        t = next(e["time"] for e in events(out) if e["event"] == "alarm")
        time.sleep(1.5)
        shoot(page, port, t + 1, "view_alarm.png")
        page.close()
    finally:
        stop(proc)
        stop(sim)


def replay_and_remote(ctx: Any, tmp: Path) -> None:
    rport, lport, vport = free_port(), free_port(), free_port()
    router = subprocess.Popen([sys.executable, "-m", "adapters.cli", "router", "--listen", f"tcp/127.0.0.1:{rport}"],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(2.0)
    view = gcs("view", "--connect", f"tcp/127.0.0.1:{rport}", "--station", "north", "--http", f"127.0.0.1:{vport}",
               out=tmp / "view.out")
    replay = None
    try:
        wait_stderr(view, "view of station north", 30)
        time.sleep(1.0)
        conf = tmp / "north.toml"
        conf.write_text((ROOT / "adapters" / "demo" / "seed4.gcs.toml").read_text()
                        + f'\n[zenoh]\nenabled = true\nstation = "north"\nconnect = ["tcp/127.0.0.1:{rport}"]\n'
                        "state_queue = 200000\n")
        out = tmp / "seed4.jsonl"
        replay = gcs("replay", str(ROOT / "adapters" / "demo" / "seed4.tlog"), "--config", str(conf), "--json",
                     "--http", f"127.0.0.1:{lport}", out=out)
        wait_stderr(replay, "the view stays up", 120)
        time.sleep(3.0)
        plan = [e for e in events(out) if e["event"] == "plan"][-1]
        page = open_view(ctx, lport)
        page.click("#fit")
        shoot(page, lport, plan["time"] + 120, "view_replay_seed4.png")
        page.close()
        remote = open_view(ctx, vport)
        remote.click("#fit")
        shoot(remote, vport, plan["time"] + 120, "view_remote_seed4.png")
        remote.close()
    finally:
        if replay is not None:
            stop(replay)
        stop(view)
        router.send_signal(signal.SIGTERM)
        router.wait(20)


def main() -> int:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="gcs-shots-") as tmp, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(Path(tmp) / "profile"), executable_path="/usr/bin/chromium",
                                                    headless=True, args=ARGS, viewport={"width": 1400, "height": 900})
        try:
            for part in sys.argv[1:] or ["demo", "alarm", "replay"]:
                {"demo": demo, "alarm": alarm, "replay": replay_and_remote}[part](ctx, Path(tmp))
        finally:
            ctx.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
