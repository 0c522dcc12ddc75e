"""Detection figures: cycle time of ``detect`` against the number of tracks, beside the
all-pairs numpy reference ``detect_all_pairs`` in the same run.

    python bench/bench_detection.py [--sizes N ...] [--repeat R] [--all-pairs-max N] [--write]

Tracks are spread uniformly over a 100 km square, altitudes uniform in 0-1500 m,
horizontal speeds uniform in 0-30 m/s in uniform directions, climb rates uniform in
+-5 m/s; the protection zone, look-ahead and speed bounds are the defaults of
``gcs.config.DetectionConfig()``.  One more row puts 1 % of the tracks at 100-250 m/s
(airliners among drones: the "fast" path of the screen).  Each size is timed
``--repeat`` times (the reference at most 3 times), median wall and CPU time; the two
conflict sets are compared (same pairs, intervals within 1e-9 s / m).  ``--write``
replaces the ``## Detection`` section of docs/benchmarks.md (command, machine, date).
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from benchdoc import DOC, emit, load, machine

from gcs.config import DetectionConfig
from gcs.detection import Conflicts, DetectionParams, detect, detect_all_pairs

SECTION = "## Detection"
SIZES = (100, 300, 1000, 3000, 5000, 10_000, 30_000, 100_000)
SIDE_M = 100_000.0

Tracks = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def tracks(n: int, fast_share: float = 0.0, seed: int = 1) -> Tracks:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-SIDE_M / 2, SIDE_M / 2, (n, 2))
    heading = rng.uniform(0.0, 2 * np.pi, n)  # counter-clockwise from east
    speed = rng.uniform(0.0, 30.0, n)
    fast = rng.random(n) < fast_share
    speed[fast] = rng.uniform(100.0, 250.0, int(fast.sum()))
    vel = np.column_stack((speed * np.cos(heading), speed * np.sin(heading)))
    return pos, vel, rng.uniform(0.0, 1500.0, n), rng.uniform(-5.0, 5.0, n)


@dataclass(frozen=True)
class Timing:
    wall_s: float  # median
    cpu_s: float  # median
    result: Conflicts


def timed(run: Callable[[], Conflicts], repeat: int) -> Timing:
    walls, cpus = [], []
    result = run()  # warm-up (first-touch allocations), not counted
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        result = run()
        cpus.append(time.process_time() - c)
        walls.append(time.perf_counter() - w)
    return Timing(statistics.median(walls), statistics.median(cpus), result)


def same(a: Conflicts, b: Conflicts) -> bool:
    if not (np.array_equal(a.i, b.i) and np.array_equal(a.j, b.j)):
        return False
    return all(np.allclose(getattr(a, k), getattr(b, k), rtol=0.0, atol=1e-9)
               for k in ("t_in_s", "t_out_s", "t_cpa_s", "d_cpa_m"))


def ms(t: float) -> str:
    return f"{t * 1e3:,.1f}" if t < 1 else f"{t * 1e3:,.0f}"


@dataclass(frozen=True)
class Row:
    line: str
    ours: Timing
    ref: Timing | None


def row(label: str, snapshot: Tracks, params: DetectionParams, repeat: int, all_pairs: bool) -> Row:
    ours = timed(lambda: detect(*snapshot, params), repeat)
    ref = None
    cells = [label, f"{ours.result.candidates:,}", f"{len(ours.result):,}", ms(ours.wall_s), ms(ours.cpu_s)]
    if all_pairs:
        ref = timed(lambda: detect_all_pairs(*snapshot, params), min(repeat, 3))
        cells += [ms(ref.wall_s), ms(ref.cpu_s), f"{ref.cpu_s / ours.cpu_s:,.0f}x",
                  "yes" if same(ours.result, ref.result) else "**NO**"]
    else:
        cells += ["-", "-", "-", "-"]
    line = "| " + " | ".join(cells) + " |"
    print(line, file=sys.stderr, flush=True)
    return Row(line, ours, ref)


def verdict(rows: dict[int, Row]) -> str:
    """The two targets, as measured in this run."""
    out = []
    if 10_000 in rows:
        t = rows[10_000].ours
        out.append(f"10,000 tracks: {ms(t.wall_s)} ms wall, {ms(t.cpu_s)} ms CPU a cycle (target <= 50 ms: "
                   f"{'met' if t.wall_s <= 0.05 else 'MISSED'})")
    ref = rows[5000].ref if 5000 in rows else None
    if ref is not None:
        ours, up = rows[5000].ours, ref.cpu_s / rows[5000].ours.cpu_s
        ok = up >= 20 and same(ours.result, ref.result)
        out.append(f"5,000 tracks: {up:,.0f}x faster than all-pairs in CPU time, {ref.wall_s / ours.wall_s:,.0f}x "
                   f"in wall time, same conflict set: {same(ours.result, ref.result)} (target >= 20x: "
                   f"{'met' if ok else 'MISSED'})")
    return "; ".join(out) + "." if out else ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--all-pairs-max", type=int, default=10_000, help="largest N for the reference")
    parser.add_argument("--write", action="store_true", help=f"update the '{SECTION}' section of {DOC}")
    args = parser.parse_args()
    cfg = DetectionConfig()
    params = DetectionParams.from_config(cfg)
    load_before = load()
    table = ["| tracks | candidates | conflicts | `detect` ms (wall) | `detect` ms (CPU) "
             "| all-pairs ms (wall) | all-pairs ms (CPU) | speed-up (CPU) | same set |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | :---: |"]
    rows = {n: row(f"{n:,}", tracks(n), params, args.repeat, n <= args.all_pairs_max) for n in args.sizes}
    n_fast = 10_000
    fast = row(f"{n_fast:,}, 1 % at 100-250 m/s", tracks(n_fast, fast_share=0.01), params, args.repeat,
               n_fast <= args.all_pairs_max)
    table += [r.line for r in rows.values()] + [fast.line]
    load_after = load()
    command = "python bench/bench_detection.py" + ("" if args.sizes == list(SIZES) else
                                                   " --sizes " + " ".join(map(str, args.sizes)))
    command += "" if args.repeat == 7 else f" --repeat {args.repeat}"
    command += "" if args.all_pairs_max == 10_000 else f" --all-pairs-max {args.all_pairs_max}"
    text = "\n".join([
        SECTION, "",
        f"`{command}`, {datetime.date.today().isoformat()}, {machine('numpy')}. "
        f"Load average {load_before} before, {load_after} after (shared machine: CPU time is the steadier "
        "figure).", "",
        f"Tracks uniform over a {SIDE_M / 1e3:.0f} km square, altitude 0-1500 m, 0-30 m/s horizontally, "
        f"+-5 m/s vertically; defaults D_hor {cfg.horizontal_separation_m:g} m, D_ver "
        f"{cfg.vertical_separation_m:g} m, T_A {cfg.lookahead_s:g} s, v_mh {cfg.max_horizontal_speed_mps:g} m/s, "
        f"v_mv {cfg.max_vertical_speed_mps:g} m/s (R_TA = {params.screen_radius_m:g} m, layer "
        f"{params.layer_height_m:g} m). Median of {args.repeat} cycles after a warm-up (the all-pairs "
        f"reference: median of {min(args.repeat, 3)}); speed-up on CPU time. \"candidates\" are the pairs that "
        "pass the screen; \"same set\": same pairs, intervals within 1e-9.", "",
        *table, "",
        verdict(rows), "",
        "Targets: 10,000 tracks <= 50 ms a cycle; at 5,000 tracks >= 20x faster than all-pairs with the same "
        "conflict set. For scale, BlueSky's all-pairs state-based detector takes about 1 s a call at 5,000 "
        "aircraft in C++, 9 s in numpy. The all-pairs reference is chunked numpy over all N(N-1)/2 pairs "
        "through the same `pair_intervals` math; `detect` screens them through a grid hash first "
        "(docs/detection.md).", "",
    ])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
