"""A segment's time law with path-rate limits that vary along the path.

:mod:`cvfd.planning.timescale` bounds a segment's path rates ``s_d, s_dd, s_ddd`` with
the worst ``|q'|, |q''|, |q'''|`` over the whole segment: where the joints move much
faster per unit of ``s`` in one part of a curved screw than elsewhere, that part sets
the pace of all of it. Here each interval of the joint spline gets its own limits,
from its own derivative maxima (:func:`~cvfd.planning.path_rates.path_rate_limits` on
:func:`~cvfd.planning.path_rates.interval_maxima`); neighbouring intervals that allow
about the same pace are merged into at most :data:`MAX_PIECES` pieces, each with the
smallest of its intervals' limits, component by component (:func:`piecewise_rates`).
The limits are monotone in each rate, so that keeps every joint within its limits on
every interval of the piece. The time law then runs piece by piece, each a 1-DoF ruckig
profile between boundary speeds that a forward and a backward pass allow, with zero
path acceleration at every boundary (:func:`plan_phases`).

It is an option: the caller keeps whichever of this law and the single one is faster,
and the 1 kHz verification checks both alike.

Units: ``s`` is the spline's parameter on [0, 1] (1), time in seconds, rates in 1/s,
1/s^2, 1/s^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError
from ruckig import Trajectory as RuckigTrajectory
from scipy.interpolate import CubicSpline

from cvfd.errors import PlanningError
from cvfd.planning.path_rates import (
    PATH_RATE_CAP,
    PathRateLimits,
    interval_maxima,
    path_rate_limits_many,
    rest_to_rest_duration,
)

#: ruckig results that mean "a trajectory was calculated".
RUCKIG_OK = (Result.Working, Result.Finished)
#: At most this many pieces per segment: every boundary is a point of zero path
#: acceleration, which costs time, and a ruckig call.
MAX_PIECES = 8
#: Intervals whose rest-to-rest paces lie within this factor of each other may share a
#: piece (coarser, by squaring it, until at most MAX_PIECES remain).
MERGE_FACTOR = 1.1
#: A piece is only worth its boundaries if it is this much faster than the single law.
GAIN_FACTOR = 1.05
#: A boundary speed may use at most this share of the distance that allows it (keeps
#: ruckig's profiles away from the overshoot they would need at exactly the limit).
DISTANCE_SHARE = 0.98
#: Bisection steps for a boundary speed (relative resolution 2^-40).
_BISECTIONS = 40
#: A piece whose law runs backwards or leaves its range by more than this (1) is refused.
_MONOTONE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class PiecewiseRates:
    """Limits of a time law ``s(t)`` that depend on where it is: while ``s`` is in piece
    ``k`` = ``[boundaries[k], boundaries[k + 1]]``, ``|s_d| <= velocity[k]``,
    ``|s_dd| <= acceleration[k]``, ``|s_ddd| <= jerk[k]``.

    Attributes
    ----------
    boundaries : ndarray (K + 1,)
        Increasing, from 0 to 1.
    velocity, acceleration, jerk : ndarray (K,)
        1/s, 1/s^2, 1/s^3.
    """

    boundaries: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    def compressed(self, k: float) -> "PiecewiseRates":
        """The limits of the law ``s(k t)`` (as :meth:`PathRateLimits.compressed`; the
        boundary speeds scale by ``k`` too, so the law is the same one ``k`` times faster)."""
        return PiecewiseRates(self.boundaries, self.velocity * k, self.acceleration * k**2, self.jerk * k**3)

    def capped(self) -> "PiecewiseRates":
        v, a, j = PATH_RATE_CAP
        return PiecewiseRates(self.boundaries, np.minimum(self.velocity, v), np.minimum(self.acceleration, a),
                              np.minimum(self.jerk, j))


def interval_rates(spline: CubicSpline, dq_max: np.ndarray, ddq_max: np.ndarray, dddq_max: np.ndarray,
                   grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`~cvfd.planning.path_rates.path_rate_limits` of each of the spline's M - 1
    intervals, from that interval's derivative maxima alone: ``(V, A, J)``, (M - 1,) each."""
    return path_rate_limits_many(*interval_maxima(spline), dq_max, ddq_max, dddq_max, grid)


def merge_pieces(knots: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, pace_floor_s: float,
                 max_pieces: int = MAX_PIECES) -> PiecewiseRates:
    """Pieces of neighbouring intervals (rates ``v, a, j`` (M - 1,), one per interval
    between ``knots`` (M,)) whose rest-to-rest durations over a unit distance lie on the
    same rung of a geometric ladder of :data:`MERGE_FACTOR` below ``pace_floor_s`` (the
    single law's); each piece takes its intervals' smallest velocity, acceleration and
    jerk."""
    pace = np.minimum(rest_to_rest_duration(v, a, j), pace_floor_s)
    factor = MERGE_FACTOR
    while True:
        rung = np.floor(np.log(pace_floor_s / pace) / np.log(factor) + 1e-12)
        starts = np.r_[0, np.flatnonzero(np.diff(rung)) + 1]
        if len(starts) <= max_pieces:
            break
        factor *= factor
    return PiecewiseRates(np.r_[knots[starts], knots[-1]], np.minimum.reduceat(v, starts),
                          np.minimum.reduceat(a, starts), np.minimum.reduceat(j, starts))


def piecewise_rates(spline: CubicSpline, single: PathRateLimits, dq_max: np.ndarray, ddq_max: np.ndarray,
                    dddq_max: np.ndarray, grid: int) -> PiecewiseRates | None:
    """:class:`PiecewiseRates` for ``spline`` (knots on [0, 1]); None where no part of
    it could go :data:`GAIN_FACTOR` faster than the ``single`` law (nothing to gain)."""
    if len(spline.x) < 3:
        return None
    v, a, j = interval_rates(spline, dq_max, ddq_max, dddq_max, grid)
    floor = float(rest_to_rest_duration(single.velocity, single.acceleration, single.jerk))
    if not np.any(rest_to_rest_duration(v, a, j) * GAIN_FACTOR < floor):
        return None
    merged = merge_pieces(np.asarray(spline.x, dtype=float), v, a, j, floor)
    return merged if len(merged.velocity) >= 2 else None


def _speed_change_distance(w0: float, w1: float, a: float, j: float) -> float:
    """Distance covered by the fastest jerk-limited change of speed ``w0 -> w1`` with zero
    acceleration at both ends: it takes ``|dw| / a + a / j`` (or ``2 sqrt(|dw| / j)``
    without a constant-acceleration phase), at the mean of the two speeds (the profile
    is symmetric)."""
    dw = abs(w1 - w0)
    t = dw / a + a / j if dw * j >= a * a else 2.0 * np.sqrt(dw / j)
    return 0.5 * (w0 + w1) * t


def _reachable_speed(w: float, distance: float, ceiling: float, a: float, j: float) -> float:
    """Largest speed in [w, ceiling] reachable from ``w`` within ``distance``."""
    budget = DISTANCE_SHARE * distance
    if _speed_change_distance(w, ceiling, a, j) <= budget:
        return ceiling
    lo, hi = w, ceiling
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _speed_change_distance(w, mid, a, j) <= budget else (lo, mid)
    return lo


def boundary_speeds(rates: PiecewiseRates) -> np.ndarray:
    """Speeds (1/s) at the pieces' boundaries, (K + 1,), 0 at both ends: each at most
    both neighbouring pieces' velocity limits, reachable from the one before it (forward
    pass) and able to come down to the one after it (backward pass) within the piece
    between, under that piece's acceleration and jerk."""
    b, v, a, j = rates.boundaries, rates.velocity, rates.acceleration, rates.jerk
    w = np.r_[0.0, np.minimum(v[:-1], v[1:]), 0.0]
    lengths = np.diff(b)
    for k in range(1, len(w)):
        w[k] = min(w[k], _reachable_speed(w[k - 1], lengths[k - 1], max(w[k], w[k - 1]), a[k - 1], j[k - 1]))
    for k in range(len(w) - 2, -1, -1):
        w[k] = min(w[k], _reachable_speed(w[k + 1], lengths[k], max(w[k], w[k + 1]), a[k], j[k]))
    return w


def ruckig_phases(trajectory: RuckigTrajectory) -> tuple[list, list, list, list, list]:
    """Constant-jerk phases of ruckig's 1-DoF profile (its brake phases first, if any):
    lists of durations (s), jerks, and ``s_dd, s_d, s`` at each phase's start."""
    profile = trajectory.profiles[0][0]
    durations, j, a, v, p = [], [], [], [], []
    brake = profile.brake
    if brake.duration > 0.0:  # never at a start with zero acceleration; kept for a general profile
        nb = int(np.count_nonzero(np.asarray(brake.t) > 0.0))
        durations += list(brake.t)[:nb]
        j += list(brake.j)[:nb]
        a += list(brake.a)[:nb]
        v += list(brake.v)[:nb]
        p += list(brake.p)[:nb]
    durations += list(profile.t)
    j += list(profile.j)
    a += list(profile.a)[:-1]
    v += list(profile.v)[:-1]
    p += list(profile.p)[:-1]
    return durations, j, a, v, p


def _runs_forward(durations, j, a, v, p, s_from: float, s_to: float) -> bool:
    """Whether the phases never move ``s`` backwards nor outside ``[s_from, s_to]``
    (checked at 9 points of each phase, its ends included)."""
    h = np.asarray(durations)[:, None] * np.linspace(0.0, 1.0, 9)[None, :]  # (P, 9)
    jk, ak, vk, pk = (np.asarray(x)[:, None] for x in (j, a, v, p))
    sd = vk + h * (ak + h * jk / 2.0)
    s = pk + h * (vk + h * (ak / 2.0 + h * jk / 6.0))
    return bool(sd.min() >= -_MONOTONE_TOLERANCE and s.min() >= s_from - _MONOTONE_TOLERANCE
                and s.max() <= s_to + _MONOTONE_TOLERANCE)


def plan_phases(rates: PiecewiseRates) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The time law under ``rates``, piece after piece (ruckig, 1 DoF, from rest at
    ``s = 0`` to rest at ``s = 1``): ``(phase_start (P,), s0, sd0, sdd0, jerk, duration)``
    in the layout of :class:`~cvfd.planning.timescale.TimeLaw`.

    Raises
    ------
    PlanningError
        ruckig failed on a piece, or a piece's profile would run ``s`` backwards.
    """
    w = boundary_speeds(rates)
    otg, inp, out = Ruckig(1), InputParameter(1), RuckigTrajectory(1)
    inp.current_acceleration, inp.target_acceleration = [0.0], [0.0]
    starts, s0, sd0, sdd0, jerk = [], [], [], [], []
    clock = 0.0
    for k in range(len(rates.velocity)):
        s_from, s_to = float(rates.boundaries[k]), float(rates.boundaries[k + 1])
        inp.current_position, inp.target_position = [s_from], [s_to]
        inp.current_velocity, inp.target_velocity = [float(w[k])], [float(w[k + 1])]
        inp.max_velocity = [float(max(rates.velocity[k], w[k], w[k + 1]))]
        inp.max_acceleration, inp.max_jerk = [float(rates.acceleration[k])], [float(rates.jerk[k])]
        try:
            result = otg.calculate(inp, out)
        except RuckigError as e:
            raise PlanningError(f"time scaling: ruckig failed on piece {k} of a piecewise law: {e}") from e
        if result not in RUCKIG_OK:
            raise PlanningError(f"time scaling: ruckig failed ({result}) on piece {k} of a piecewise law")
        durations, j, a, v, p = ruckig_phases(out)
        if not _runs_forward(durations, j, a, v, p, s_from, s_to):
            raise PlanningError(f"time scaling: piece {k} of a piecewise law would run the path backwards")
        starts += list(clock + np.r_[0.0, np.cumsum(durations)[:-1]])
        s0 += p
        sd0 += v
        sdd0 += a
        jerk += j
        clock += float(out.duration)
    return np.array(starts), np.array(s0), np.array(sd0), np.array(sdd0), np.array(jerk), clock
