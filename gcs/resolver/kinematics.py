"""The step model of Section 2.1, vectorised over rows (candidate joint plans).

Each step a UAV takes one of ``K = 3 x len(speeds)`` manoeuvres: heading theta - yaw,
theta or theta + yaw, times one of the speeds; the new heading carries over (Eq. 6:
A_{k+1} = [x + v t cos theta', y + v t sin theta', theta', v]).  Manoeuvre index
``c = turn * S + s`` with ``turn`` 0 = -yaw (clockwise, right), 1 = straight,
2 = +yaw (counter-clockwise, left) and ``s`` the index into ``speeds_mps``.
Headings are in the seed convention (counter-clockwise from +x/east).

Speeds are per UAV: :attr:`Geometry.speed_mps` is an (n, K) table.  A UAV with a speed
limit (``UavState.max_speed_mps``) has every option above it replaced by its fastest
allowed one (:meth:`~gcs.resolver.model.UavState.speed_options`; the limit itself when no
configured speed is at or below it).  The replaced options are duplicates, so every
manoeuvre index stays valid for every UAV and no code path can pick a speed above a
limit.  Without limits every row is ``speeds_mps`` (the seed's shared set).

Capture: a UAV whose goal lies within the chosen speed's step length flies straight
onto it at that speed, arrives at ``t_end = distance / speed`` into the step and leaves
the airspace (it is inactive from then on, and no longer separated from anything).

Array shapes: ``R`` rows, ``n`` UAVs, ``q`` intruders, ``K`` manoeuvres.  Internally a
point or velocity is one complex number ``x + 1j * y`` (east + 1j * north): fewer,
larger numpy operations than (..., 2) arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from gcs.resolver.model import BoolArray, ComplexArray, FloatArray, IntArray, Intruder, Problem

SEPARATION_MARGIN_M = 1e-6  # against rounding: a plan must clear separation_m by 1 um to count as conflict-free


def to_complex(points: object) -> ComplexArray:
    """(..., 2) x/y values (arrays or sequences of pairs) as complex ``x + 1j * y``, shape (...)."""
    a = np.asarray(points, dtype=float)
    if a.size == 0:
        return np.zeros(0, dtype=complex)
    return a[..., 0] + 1j * a[..., 1]


def to_xy(z: ComplexArray) -> FloatArray:
    """The inverse of :func:`to_complex`: shape (..., 2)."""
    return np.stack([z.real, z.imag], axis=-1)


@dataclass(frozen=True, eq=False)
class Geometry:
    """A :class:`Problem` as arrays, with its manoeuvre table."""

    start_m: ComplexArray  # (n,)
    goal_m: ComplexArray  # (n,)
    heading0_rad: FloatArray  # (n,)
    weight: FloatArray  # (n,) priorities w_i
    intruder_start_m: ComplexArray  # (q,)
    intruder_velocity_mps: ComplexArray  # (q,)
    turn_rad: FloatArray  # (K,) heading change of each manoeuvre
    speed_mps: FloatArray  # (n, K) speed of each manoeuvre, per UAV (within its limit)
    top_speed_mps: FloatArray  # (n,) each UAV's fastest option
    uniform_speed_mps: FloatArray | None  # (K,) the row every UAV shares, or None when the rows differ
    steps: int
    step_s: float
    separation_m: float  # the problem's, plus SEPARATION_MARGIN_M: what every check must exceed
    pair_a: IntArray  # (n (n - 1) / 2,) the UAV pairs i < j, np.triu_indices order
    pair_b: IntArray
    # Intruders on a piecewise-linear path (those with legs): their straight pieces within each step; None
    # when all fly at constant velocity (then intruder_start_m + intruder_velocity_mps * t is exact for
    # all, and the separation code takes its constant-velocity path, unchanged).
    intruder_pieces: IntruderPieces | None = None

    @classmethod
    def from_problem(cls, problem: Problem) -> Geometry:
        p = problem.params
        speeds = np.asarray(p.speeds_mps, dtype=float)
        yaw = np.deg2rad(p.yaw_deg)
        turns = np.array([-yaw, 0.0, yaw])
        pair_a, pair_b = np.triu_indices(len(problem.uavs), 1)
        rows = [speeds if u.max_speed_mps is None
                else np.where(speeds <= u.max_speed_mps, speeds, max(u.speed_options(p.speeds_mps)))
                for u in problem.uavs]
        table = np.tile(np.array(rows, dtype=float).reshape(len(rows), speeds.size), 3)  # (n, K)
        return cls(
            start_m=to_complex([u.start_m for u in problem.uavs]),
            goal_m=to_complex([u.goal_m for u in problem.uavs]),
            heading0_rad=np.array([u.heading_rad for u in problem.uavs], dtype=float),
            weight=np.array([u.priority for u in problem.uavs], dtype=float),
            intruder_start_m=to_complex([x.start_m for x in problem.intruders]),
            intruder_velocity_mps=to_complex([x.velocity_mps for x in problem.intruders]),
            turn_rad=np.repeat(turns, len(speeds)),
            speed_mps=table,
            top_speed_mps=table.max(axis=1, initial=0.0),
            uniform_speed_mps=_uniform(table) if rows else np.tile(speeds, 3),
            steps=p.steps,
            step_s=p.step_s,
            separation_m=p.separation_m + SEPARATION_MARGIN_M,
            pair_a=pair_a,
            pair_b=pair_b,
            intruder_pieces=IntruderPieces.of(problem.intruders, p.steps, p.step_s)
            if any(x.legs for x in problem.intruders) else None,
        )

    def subset(self, uavs: IntArray) -> Geometry:
        """The same problem with only the UAVs ``uavs`` (and every intruder)."""
        pair_a, pair_b = np.triu_indices(uavs.size, 1)
        table = self.speed_mps[uavs]
        uniform = self.uniform_speed_mps if self.uniform_speed_mps is not None or not uavs.size else _uniform(table)
        return replace(self, start_m=self.start_m[uavs], goal_m=self.goal_m[uavs], heading0_rad=self.heading0_rad[uavs],
                       weight=self.weight[uavs], speed_mps=table, top_speed_mps=self.top_speed_mps[uavs],
                       uniform_speed_mps=uniform, pair_a=pair_a, pair_b=pair_b)

    @cached_property
    def intruder_segments(self) -> tuple[ComplexArray, ComplexArray, FloatArray, FloatArray | None]:
        """The intruders as straight segments, one row each: (m, steps) starts, velocities, ends and starts
        (s into the step; None when every segment starts with its step, no intruder having legs).  An
        intruder at constant velocity is one row; one with legs is one row per piece
        (:class:`IntruderPieces`).  Built once per geometry: every beam search starts from it."""
        k = np.arange(self.steps)[None, :]
        pos = self.intruder_start_m[:, None] + self.intruder_velocity_mps[:, None] * (k * self.step_s)
        vel = np.repeat(self.intruder_velocity_mps[:, None], self.steps, axis=1)
        t_end = np.full(pos.shape, self.step_s)
        pieces = self.intruder_pieces
        if pieces is None:
            return pos, vel, t_end, None
        cv = pieces.constant
        rows = pieces.pos_m.shape[1] * pieces.pos_m.shape[2]
        def flat(a: np.ndarray) -> np.ndarray:  # (steps, p, J) -> (p J, steps)
            return np.ascontiguousarray(a.reshape(self.steps, rows).T)
        return (np.concatenate([pos[cv], flat(pieces.pos_m)]), np.concatenate([vel[cv], flat(pieces.vel_mps)]),
                np.concatenate([t_end[cv], flat(pieces.t_to_s)]),
                np.concatenate([np.zeros((cv.size, self.steps)), flat(pieces.t_from_s)]))

    @property
    def n(self) -> int:
        return int(self.start_m.shape[0])

    @property
    def k(self) -> int:
        return int(self.turn_rad.shape[0])

    @property
    def speed_table_mps(self) -> FloatArray:
        """The speed of each manoeuvre, broadcastable to (n, K): the shared (K,) row when there is one."""
        return self.speed_mps if self.uniform_speed_mps is None else self.uniform_speed_mps

    def speeds(self, choice: IntArray) -> FloatArray:
        """The speed of manoeuvre ``choice`` (..., n) of each UAV, (..., n)."""
        if self.uniform_speed_mps is not None:  # no limit tells the UAVs apart: one (K,) lookup, as fast as ever
            return np.asarray(self.uniform_speed_mps[choice], dtype=float)
        return np.asarray(self.speed_mps[np.arange(self.n), choice], dtype=float)


@dataclass(frozen=True, eq=False)
class IntruderPieces:
    """The path, within each step, of each intruder with legs, as straight pieces: (steps, p, J) arrays.

    ``which`` (p,) are those intruders' indices in the problem; ``slot`` (q,) maps an intruder
    to its row here (-1 for one at constant velocity, which keeps its one segment per step:
    ``intruder_start_m + intruder_velocity_mps * t``).  Piece ``j`` of row ``x`` in step ``k``
    is flown from ``t_from_s`` to ``t_to_s`` (seconds after the step's start, within
    ``[0, step_s]``), from ``pos_m`` (its position at ``t_from_s``) at ``vel_mps``.  Where an
    intruder's velocity changes inside a step, that step's segment is split there (nothing is
    sampled).  ``J`` is the most pieces any of them has in any step; one with fewer repeats its
    last piece (the same minimum again).
    """

    which: IntArray
    slot: IntArray
    pos_m: ComplexArray
    vel_mps: ComplexArray
    t_from_s: FloatArray
    t_to_s: FloatArray

    @classmethod
    def of(cls, intruders: tuple[Intruder, ...], steps: int, step_s: float) -> IntruderPieces:
        which = np.array([i for i, x in enumerate(intruders) if x.legs], dtype=np.int64)
        slot = np.full(len(intruders), -1, dtype=np.int64)
        slot[which] = np.arange(which.size)
        rows: list[list[list[tuple[complex, complex, float, float]]]] = []
        for i in which:
            marks = intruders[i].breakpoints()
            per_step = []
            for k in range(steps):
                lo, hi = k * step_s, (k + 1) * step_s
                pieces = []
                for m, (t, (px, py), (vx, vy)) in enumerate(marks):
                    end = marks[m + 1][0] if m + 1 < len(marks) else np.inf
                    a, b = max(t, lo), min(end, hi)
                    if b > a:  # the breakpoints partition time: every step gets at least one piece
                        v = complex(vx, vy)
                        pieces.append((complex(px, py) + v * (a - t), v, a - lo, b - lo))
                per_step.append(pieces)
            rows.append(per_step)
        width = max((len(p) for r in rows for p in r), default=1)
        shape = (steps, which.size, width)
        pos_m, vel_mps = np.zeros(shape, dtype=complex), np.zeros(shape, dtype=complex)
        t_from, t_to = np.zeros(shape), np.zeros(shape)
        for q, per_step in enumerate(rows):
            for k, pieces in enumerate(per_step):
                padded = pieces + [pieces[-1]] * (width - len(pieces))
                for j, (p0, v0, a0, b0) in enumerate(padded):
                    pos_m[k, q, j], vel_mps[k, q, j], t_from[k, q, j], t_to[k, q, j] = p0, v0, a0, b0
        return cls(which, slot, pos_m, vel_mps, t_from, t_to)

    @property
    def constant(self) -> IntArray:
        """The intruders at constant velocity (indices in the problem)."""
        out: IntArray = np.flatnonzero(self.slot < 0)
        return out

    def at_step(self, k: int) -> tuple[ComplexArray, ComplexArray, FloatArray, FloatArray]:
        """Step ``k``'s pieces, flattened row-major: ``(p * J,)`` start, velocity, from, to."""
        return (self.pos_m[k].ravel(), self.vel_mps[k].ravel(), self.t_from_s[k].ravel(), self.t_to_s[k].ravel())


def _uniform(table: FloatArray) -> FloatArray | None:
    """The row of an (n >= 1, K) speed table when every UAV has the same one, else None."""
    return table[0] if bool((table == table[0]).all()) else None


@dataclass(frozen=True, eq=False)
class State:
    """Where each row's UAVs are at the start of a step."""

    pos_m: ComplexArray  # (R, n)
    heading_rad: FloatArray  # (R, n)
    active: BoolArray  # (R, n) not yet arrived

    @classmethod
    def initial(cls, geom: Geometry, rows: int) -> State:
        n = geom.n
        return cls(np.broadcast_to(geom.start_m, (rows, n)).copy(),
                   np.broadcast_to(geom.heading0_rad, (rows, n)).copy(),
                   np.ones((rows, n), dtype=bool))

    def take(self, rows: IntArray) -> State:
        return State(self.pos_m[rows], self.heading_rad[rows], self.active[rows])


@dataclass(frozen=True, eq=False)
class Move:
    """One step of every row: straight segments ``pos + vel * t`` for ``t`` in ``[0, t_end]``.

    ``t_end`` is ``step_s``, the arrival time for a capture leg, and 0 for a UAV that had
    already left (``start.active`` False).  ``end`` is the state after the step.
    """

    start: State
    vel_mps: ComplexArray  # (R, n)
    speed_mps: FloatArray  # (R, n) setpoint flown (0 once arrived)
    t_end_s: FloatArray  # (R, n)
    end: State


def advance(geom: Geometry, state: State, choice: IntArray) -> Move:
    """Fly one step with manoeuvre ``choice`` (R, n) per UAV (Eq. 6 plus capture)."""
    active = state.active
    speed = np.where(active, geom.speeds(choice), 0.0)
    to_goal = geom.goal_m - state.pos_m
    dist = np.abs(to_goal)
    capture = active & (dist <= speed * geom.step_s)
    heading = np.where(capture, np.angle(to_goal), state.heading_rad + np.where(active, geom.turn_rad[choice], 0.0))
    vel = speed * np.exp(1j * heading)
    t_end = np.where(capture, dist / np.where(capture, speed, 1.0), np.where(active, geom.step_s, 0.0))
    pos = np.where(capture, geom.goal_m, state.pos_m + vel * t_end)
    return Move(state, vel, speed, t_end, State(pos, heading, active & ~capture))


def candidate_positions(geom: Geometry, state: State) -> ComplexArray:
    """Where each of the K manoeuvres would take each UAV, (R, n, K) (capture included)."""
    reach = geom.speed_table_mps * geom.step_s  # (n, K), or (K,) when shared
    nxt = state.pos_m[..., None] + reach * np.exp(1j * (state.heading_rad[..., None] + geom.turn_rad))
    capture = np.abs(geom.goal_m - state.pos_m)[..., None] <= reach
    return np.where(capture, geom.goal_m[:, None], nxt)


def delays(geom: Geometry, state: State) -> FloatArray:
    """D_i (Eq. 8-9): distance from each UAV's final position to its goal, (R, n); 0 once arrived."""
    return np.where(state.active, np.abs(geom.goal_m - state.pos_m), 0.0)
