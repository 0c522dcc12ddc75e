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
            xp = np.asarray(x.start_m) + np.outer(t, x.velocity_mps)
            d = np.hypot(*(pos[:, i] - xp).T)
            if present[:, i].any():
                best = min(best, float(d[present[:, i]].min()))
    return best
