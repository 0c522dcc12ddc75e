"""``gcs resolve`` through real subprocesses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TABLE1 = ROOT / "sitl_fixtures" / "scenarios" / "seed_table1_resolve.toml"

LOST = """
[resolver]
iterations = 5

[[uav]]
id = "A"
start_m = [0.0, 0.0]
goal_m = [18000.0, 0.0]
speed_mps = 10.0

[[uav]]
id = "B"
start_m = [0.0, 500.0]
goal_m = [18000.0, 500.0]
speed_mps = 10.0
"""


def _run(*args: str, module: str = "adapters.resolve_cli") -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", module, *(["resolve"] if module == "adapters.cli" else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_json_plan_on_table1() -> None:
    out = _run(str(TABLE1), "--json", "--seed", "3")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert set(doc) >= {"algorithm", "seed", "feasible", "total_delay_m", "objective", "min_separation_m",
                        "runtime_s", "iterations_run", "best_history", "uavs"}
    assert doc["algorithm"] == "improved+" and doc["seed"] == 3 and doc["feasible"] is True
    assert doc["min_separation_m"] > 1000.0
    assert doc["total_delay_m"] < 1000.0
    assert len(doc["best_history"]) == doc["iterations_run"]
    assert [u["id"] for u in doc["uavs"]] == ["U1", "U2", "U3", "U4"]
    for u in doc["uavs"]:
        assert len(u["path_m"]) == 21 and len(u["speed_mps"]) == len(u["heading_deg"]) == 20
        assert set(u) >= {"id", "delay_m", "path_m", "speed_mps", "heading_deg"}
    assert doc["uavs"][0]["path_m"][0] == [0.0, 9000.0]


def test_same_seed_same_json_through_the_gcs_command() -> None:
    a, b = (_run(str(TABLE1), "--json", "--algorithm", "basic", "--seed", "5", module="adapters.cli")
            for _ in range(2))
    assert a.returncode == b.returncode == 0, a.stderr
    da, db = json.loads(a.stdout), json.loads(b.stdout)
    da.pop("runtime_s")
    db.pop("runtime_s")
    assert da == db and da["algorithm"] == "basic"


def test_human_table_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "plan.png"
    out = _run(str(TABLE1), "--algorithm", "improved", "--plot", str(png))
    assert out.returncode == 0, out.stderr
    assert "improved, seed 0: conflict-free" in out.stdout
    assert all(f"U{i}" in out.stdout for i in range(1, 5))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_infeasible_prints_best_effort_and_exits_1(tmp_path: Path) -> None:
    scenario = tmp_path / "lost.toml"
    scenario.write_text(LOST)
    out = _run(str(scenario), "--json")
    assert out.returncode == 1
    doc = json.loads(out.stdout)
    assert doc["feasible"] is False and doc["min_separation_m"] <= 500.0
    assert len(doc["uavs"]) == 2
    assert "no conflict-free plan" in out.stderr


@pytest.mark.parametrize(("text", "message"), [
    (LOST.replace("speed_mps = 10.0\n", "speed_mps = 10.0\nwind = 3\n", 1), "uav 'A'.wind: unknown key"),
    (LOST.replace('goal_m = [18000.0, 500.0]', 'goal_m = [0.0, 500.0]'), "uav 'B'.goal_m: equals start_m"),
])
def test_bad_scenario_exits_2(tmp_path: Path, text: str, message: str) -> None:
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text)
    out = _run(str(scenario), "--json")
    assert out.returncode == 2 and out.stdout == ""
    assert message in out.stderr


def test_missing_file_and_bad_deadline() -> None:
    out = _run("/nonexistent/scenario.toml")
    assert out.returncode == 2 and "cannot read" in out.stderr
    out = _run(str(TABLE1), "--deadline-s", "-1")
    assert out.returncode == 2 and "--deadline-s" in out.stderr


def test_deadline_flag_still_returns_a_plan() -> None:
    out = _run(str(TABLE1), "--json", "--deadline-s", "0.000001", "--algorithm", "basic")
    assert out.returncode in (0, 1)
    doc = json.loads(out.stdout)
    assert doc["iterations_run"] == 1  # the budget is gone after the first iteration
