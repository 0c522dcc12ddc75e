"""Exact continuous-time separation (Eq. 10), by closest approach of straight segments.

Within one step every UAV flies a straight segment at constant velocity (a capture leg
ends early, at its arrival), and every intruder flies on at constant velocity, so the
relative motion of any pair is linear on ``[0, T]`` with ``T`` the earlier of the two
segment ends (after a UAV has arrived it has left the airspace and is no longer
separated).  The minimum distance over that interval is found in closed form: the
time of closest approach clamped to ``[0, T]``.  Nothing is sampled.

An intruder with a piecewise-linear path (``Intruder.legs``: e.g. another station's
vehicle flying its published plan) may change velocity inside a step: that step's
segment is then split where it does (:class:`~gcs.resolver.kinematics.IntruderPieces`),
each piece is one linear relative motion, and the step's minimum is the least of the
pieces' closest approaches (:func:`piece_min_distances`).  Still nothing is sampled.
When no intruder has legs, the constant-velocity code runs as it always did.

Pairs checked: every UAV-UAV pair and every UAV-intruder pair (intruders among
themselves are not ours to separate).  Points and velocities are complex
``x + 1j * y`` (see :mod:`gcs.resolver.kinematics`).
"""

from __future__ import annotations

import numpy as np

from gcs.resolver.kinematics import Geometry, IntruderPieces, Move, to_complex
from gcs.resolver.model import BoolArray, ComplexArray, FloatArray, IntArray, Plan, Problem
from gcs.resolver.work import charge


def segment_min_distance(rel_pos_m: ComplexArray, rel_vel_mps: ComplexArray, t_end_s: FloatArray) -> FloatArray:
    """``min |rel_pos + rel_vel t|`` over ``t`` in ``[0, t_end]``, elementwise (``t_end`` >= 0).

    Each element is one separation evaluation, the unit of the resolver's work clock
    (:mod:`gcs.resolver.work`).
    """
    vv = rel_vel_mps.real ** 2 + rel_vel_mps.imag ** 2
    pv = rel_pos_m.real * rel_vel_mps.real + rel_pos_m.imag * rel_vel_mps.imag
    moving = vv > 0.0
    t = np.where(moving, np.clip(-pv / np.where(moving, vv, 1.0), 0.0, t_end_s), 0.0)
    d: FloatArray = np.abs(rel_pos_m + rel_vel_mps * t)
    charge(d.size)
    return d


def piece_min_distances(pos_m: ComplexArray, vel_mps: ComplexArray, t_end_s: FloatArray,
                        piece_pos_m: ComplexArray, piece_vel_mps: ComplexArray, piece_from_s: FloatArray,
                        piece_to_s: FloatArray) -> FloatArray:
    """The least distance between segments ``pos + vel t`` (``t`` in ``[0, t_end]``) and an obstacle's
    pieces, the last axis (J): piece ``j`` is at ``piece_pos`` at ``piece_from`` and flies
    ``piece_vel`` until ``piece_to``.  Everything broadcasts; the result drops the last axis.

    Each piece's overlap with ``[0, t_end]`` is one linear relative motion, measured exactly by
    :func:`segment_min_distance`; a piece that starts after the segment has ended does not count.
    """
    dur = np.minimum(t_end_s, piece_to_s) - piece_from_s
    d = segment_min_distance(pos_m + vel_mps * piece_from_s - piece_pos_m, vel_mps - piece_vel_mps,
                             np.maximum(dur, 0.0))
    out: FloatArray = np.where(dur >= 0.0, d, np.inf).min(axis=-1, initial=np.inf)
    return out


def pair_min_distances(geom: Geometry, pos_m: ComplexArray, vel_mps: ComplexArray, t_end_s: FloatArray,
                       present: BoolArray, step: int, columns: IntArray | None = None) -> FloatArray:
    """Minimum distance of every pair during step ``step``, (R, P); ``inf`` for a pair not both present.

    ``pos_m``, ``vel_mps``, ``t_end_s`` and ``present`` (R, n) describe the UAVs' segments.
    Columns: the UAV pairs ``i < j`` in ``np.triu_indices`` order, then UAV ``i`` against
    intruder ``j``, ``i`` major.  With ``columns`` (from :func:`pair_columns`) only those, (R, C).
    """
    ia, ib = geom.pair_a, geom.pair_b
    q = geom.intruder_start_m.shape[0]
    if columns is not None:
        uu, ux = columns[columns < ia.size], columns[columns >= ia.size] - ia.size
        ia, ib = ia[uu], ib[uu]
    d = segment_min_distance(pos_m[:, ia] - pos_m[:, ib], vel_mps[:, ia] - vel_mps[:, ib],
                             np.minimum(t_end_s[:, ia], t_end_s[:, ib]))
    d = np.where(present[:, ia] & present[:, ib], d, np.inf)
    if q == 0:
        return d
    pieces = geom.intruder_pieces
    if pieces is not None:  # some intruders on a piecewise-linear path: their pieces within this step
        return np.concatenate([d, _mixed_intruder_distances(geom, pieces, pos_m, vel_mps, t_end_s, present, step,
                                                            None if columns is None else ux)], axis=1)
    intr_pos = geom.intruder_start_m + geom.intruder_velocity_mps * (step * geom.step_s)  # (q,)
    if columns is None:
        d_x = segment_min_distance(pos_m[:, :, None] - intr_pos, vel_mps[:, :, None] - geom.intruder_velocity_mps,
                                   t_end_s[:, :, None])
        d_x = np.where(present[:, :, None], d_x, np.inf).reshape(pos_m.shape[0], -1)
    else:
        i, j = ux // q, ux % q
        d_x = segment_min_distance(pos_m[:, i] - intr_pos[j], vel_mps[:, i] - geom.intruder_velocity_mps[j],
                                   t_end_s[:, i])
        d_x = np.where(present[:, i], d_x, np.inf)
    return np.concatenate([d, d_x], axis=1)


def _mixed_intruder_distances(geom: Geometry, pieces: IntruderPieces, pos_m: ComplexArray, vel_mps: ComplexArray,
                              t_end_s: FloatArray, present: BoolArray, step: int, ux: IntArray | None) -> FloatArray:
    """The UAV-intruder columns of :func:`pair_min_distances` (all, or those ``ux``) when some intruders have
    legs: those at constant velocity by one segment each, those with legs by their pieces."""
    q, rows = geom.intruder_start_m.shape[0], pos_m.shape[0]
    cv_pos = geom.intruder_start_m + geom.intruder_velocity_mps * (step * geom.step_s)  # (q,), right for the cv ones
    p_pos, p_vel = pieces.pos_m[step], pieces.vel_mps[step]  # (p, J)
    p_from, p_to = pieces.t_from_s[step], pieces.t_to_s[step]
    if ux is None:
        out = np.empty((rows, geom.n, q))
        cv = pieces.constant
        if cv.size:
            out[:, :, cv] = segment_min_distance(pos_m[:, :, None] - cv_pos[cv], vel_mps[:, :, None]
                                                 - geom.intruder_velocity_mps[cv], t_end_s[:, :, None])
        out[:, :, pieces.which] = piece_min_distances(pos_m[:, :, None, None], vel_mps[:, :, None, None],
                                                      t_end_s[:, :, None, None], p_pos, p_vel, p_from, p_to)
        full: FloatArray = np.where(present[:, :, None], out, np.inf).reshape(rows, -1)
        return full
    i, j = ux // q, ux % q
    slot = pieces.slot[j]
    path, flat = slot >= 0, slot < 0
    cols = np.empty((rows, ux.size))
    if flat.any():
        ic, jc = i[flat], j[flat]
        cols[:, flat] = segment_min_distance(pos_m[:, ic] - cv_pos[jc], vel_mps[:, ic] - geom.intruder_velocity_mps[jc],
                                             t_end_s[:, ic])
    if path.any():
        ip, sp = i[path], slot[path]
        cols[:, path] = piece_min_distances(pos_m[:, ip, None], vel_mps[:, ip, None], t_end_s[:, ip, None],
                                            p_pos[sp], p_vel[sp], p_from[sp], p_to[sp])
    some: FloatArray = np.where(present[:, i], cols, np.inf)
    return some


def pair_columns(geom: Geometry, uavs: IntArray) -> IntArray:
    """The columns of :func:`pair_min_distances` of the pairs that involve any of ``uavs``, in order."""
    ia, ib = geom.pair_a, geom.pair_b
    q = geom.intruder_start_m.shape[0]
    mine = np.zeros(geom.n, dtype=bool)
    mine[uavs] = True
    cols: IntArray = np.concatenate([np.flatnonzero(mine[ia] | mine[ib]),
                                     ia.size + np.flatnonzero(np.repeat(mine, q))])
    return cols


def move_min_distances(geom: Geometry, move: Move, step: int) -> FloatArray:
    """:func:`pair_min_distances` of one :class:`Move` of the colony."""
    return pair_min_distances(geom, move.start.pos_m, move.vel_mps, move.t_end_s, move.start.active, step)


def plan_step_min_distances(problem: Problem, plan: Plan) -> FloatArray:
    """Per-step pair minima of a finished :class:`Plan`, (steps, P), from its path and speeds alone.

    An independent re-derivation of the segments (for checking a plan, e.g. before it is
    flown): a step with speed 0 is after arrival; a step's segment lasts
    ``|p_{k+1} - p_k| / speed`` (``step_s``, or less for the capture leg).
    """
    geom = Geometry.from_problem(problem)
    path = to_complex(np.stack([u.path_m for u in plan.uavs], axis=1))  # (steps + 1, n)
    speed = np.stack([u.speed_mps for u in plan.uavs], axis=1)  # (steps, n)
    seg = np.diff(path, axis=0)
    present = speed > 0.0
    t_end = np.where(present, np.abs(seg) / np.where(present, speed, 1.0), 0.0)
    vel = np.where(t_end > 0.0, seg / np.where(t_end > 0.0, t_end, 1.0), 0.0)
    rows = [pair_min_distances(geom, path[k:k + 1], vel[k:k + 1], t_end[k:k + 1], present[k:k + 1], k)[0]
            for k in range(geom.steps)]
    return np.array(rows).reshape(geom.steps, -1)


def plan_min_separation(problem: Problem, plan: Plan) -> float:
    """The continuous minimum separation of a plan over all pairs and the whole horizon."""
    d = plan_step_min_distances(problem, plan)
    return float(d.min()) if d.size else float("inf")


def flying_on_min_separation(problem: Problem) -> float:
    """The minimum separation if nobody manoeuvres (Fig. 5): every UAV flies on at its current
    heading and speed for the whole horizon, goals ignored; intruders as always."""
    geom = Geometry.from_problem(problem)
    vel = np.array([u.speed_mps for u in problem.uavs]) * np.exp(1j * geom.heading0_rad)
    present = np.ones((1, geom.n), dtype=bool)
    if geom.intruder_pieces is not None:  # step by step: an intruder's pieces are per step
        rows = [pair_min_distances(geom, (geom.start_m + vel * (k * geom.step_s))[None], vel[None],
                                   np.full((1, geom.n), geom.step_s), present, k) for k in range(geom.steps)]
        d = np.concatenate(rows, axis=1)
        return float(d.min()) if d.size else float("inf")
    horizon = np.full((1, geom.n), problem.params.horizon_s)
    d = pair_min_distances(geom, geom.start_m[None], vel[None], horizon, present, 0)
    return float(d.min()) if d.size else float("inf")
