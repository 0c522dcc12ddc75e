"""Brute-force reference for the resolver tests: positions sampled finely in time.

Independent of gcs.resolver's own geometry: it reads only a plan's path points and
speeds (and the problem's intruders), and interpolates.
"""

from __future__ import annotations

import numpy as np

from gcs.resolver import Plan, Problem


def uav_positions(problem: Problem, plan: Plan, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(len(t), n, 2) positions and (len(t), n) presence (False once a UAV has arrived)."""
    step_s = problem.params.step_s
    steps = problem.params.steps
    k = np.minimum((t_s // step_s).astype(int), steps - 1)
    tau = t_s - k * step_s
    pos, present = [], []
    for u in plan.uavs:
        p0, p1, v = u.path_m[k], u.path_m[k + 1], u.speed_mps[k]
        length = np.hypot(*(p1 - p0).T)
        seg_t = np.where(v > 0, length / np.where(v > 0, v, 1.0), 0.0)
        frac = np.where(seg_t > 0, np.minimum(tau / np.where(seg_t > 0, seg_t, 1.0), 1.0), 0.0)
        pos.append(p0 + (p1 - p0) * frac[:, None])
        gone = (v == 0) | ((u.arrived_step is not None) & (k == u.arrived_step) & (tau > seg_t))
        present.append(~gone)
    return np.stack(pos, axis=1), np.stack(present, axis=1)


def intruder_positions(start_m: object, velocity_mps: object, legs: object, t_s: np.ndarray) -> np.ndarray:
    """(len(t), 2) positions of an intruder that flies ``velocity_mps`` from ``start_m`` at t = 0 and
    each leg's ``(t_s, velocity)`` from its time on: integrated here, leg by leg."""
    times = [0.0] + [float(lt) for lt, _ in legs]  # type: ignore[attr-defined]
    vels = [np.asarray(velocity_mps, dtype=float)] + [np.asarray(v, dtype=float) for _, v in legs]  # type: ignore[attr-defined]
    out = np.zeros((t_s.size, 2))
    here = np.asarray(start_m, dtype=float)
    for i, (t0, v) in enumerate(zip(times, vels, strict=True)):
        t1 = times[i + 1] if i + 1 < len(times) else np.inf
        inside = (t_s >= t0) & (t_s < t1)
        out[inside] = here + np.outer(t_s[inside] - t0, v)
        if np.isfinite(t1):
            here = here + v * (t1 - t0)
    return out


def sampled_min_separation(problem: Problem, plan: Plan, dt_s: float = 0.25) -> float:
    """Minimum distance over all UAV-UAV and UAV-intruder pairs, sampled every ``dt_s``."""
    horizon = problem.params.steps * problem.params.step_s
    t = np.arange(0.0, horizon + dt_s / 2, dt_s)
    t = np.minimum(t, horizon - 1e-9)
    pos, present = uav_positions(problem, plan, t)
    best = np.inf
    n = pos.shape[1]
    for i in range(n):
        for j in range(i + 1, n):
            d = np.hypot(*(pos[:, i] - pos[:, j]).T)
            both = present[:, i] & present[:, j]
            if both.any():
                best = min(best, float(d[both].min()))
        for x in problem.intruders:
            xp = intruder_positions(x.start_m, x.velocity_mps, x.legs, t)
            d = np.hypot(*(pos[:, i] - xp).T)
            if present[:, i].any():
                best = min(best, float(d[present[:, i]].min()))
    return best
