"""Bounds on a segment's path rates from its joint spline (the chain rule).

A joint path ``q(s)`` run with the time law ``s(t)`` has

    dq/dt    = q' s_d
    d2q/dt2  = q' s_dd + q'' s_d^2
    d3q/dt3  = q' s_ddd + 3 q'' s_d s_dd + q''' s_d^3

so limits on ``s_d, s_dd, s_ddd`` (:class:`PathRateLimits`) follow from the joint limits
and the maxima of ``|q'|, |q''|, |q'''|`` (:class:`PathDerivativeBounds`), exact for a
cubic spline (:func:`interval_maxima`, :func:`derivative_bounds`).
:func:`path_rate_limits` splits the joint limits between the chain rule's terms;
:func:`rest_to_rest_duration` is the closed-form duration it compares candidates by.
Used by :mod:`cvfd.planning.timescale`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from cvfd.errors import PlanningError

#: Largest path rates ever planned (1/s, 1/s^2, 1/s^3). A segment whose joints barely
#: move would otherwise get near-infinite rates from the chain rule, which ruckig's
#: floating-point arithmetic does not like; with these caps such a segment lasts a few
#: milliseconds, which is immaterial.
PATH_RATE_CAP = (1.0e3, 1.0e6, 1.0e9)
#: Numerical zero for derivative maxima along ``s`` (rad per unit of s).
_DERIVATIVE_EPS = 1e-12


@dataclass(frozen=True)
class PathRateLimits:
    """Limits of the time law ``s(t)``: ``|s_d| <= velocity`` (1/s), ``|s_dd| <=
    acceleration`` (1/s^2), ``|s_ddd| <= jerk`` (1/s^3)."""

    velocity: float
    acceleration: float
    jerk: float

    def compressed(self, k: float) -> "PathRateLimits":
        """The limits of the time law ``s(k t)``: ``k < 1`` is slower, ``k > 1`` faster.

        A rest-to-rest time-optimal profile under ``(k v, k^2 a, k^3 j)`` is exactly the
        original one run ``k`` times faster, and every joint velocity, acceleration and
        jerk scales by ``k``, ``k^2``, ``k^3``.
        """
        return PathRateLimits(self.velocity * k, self.acceleration * k**2, self.jerk * k**3)

    def capped(self) -> "PathRateLimits":
        v, a, j = PATH_RATE_CAP
        return PathRateLimits(min(self.velocity, v), min(self.acceleration, a), min(self.jerk, j))


@dataclass(frozen=True)
class PathDerivativeBounds:
    """Exact maxima over a segment of ``|q'|`` (rad), ``|q''|`` (rad), ``|q'''|`` (rad)
    per joint, shape (n,) each; ``'`` is the derivative along ``s``."""

    d1: np.ndarray
    d2: np.ndarray
    d3: np.ndarray


def interval_maxima(spline: CubicSpline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact maxima of ``|q'|``, ``|q''|``, ``|q'''|`` of a cubic spline on each of its
    M - 1 intervals, per joint: three (M - 1, n) arrays (rad per unit of ``s``, ^2, ^3).

    On an interval ``q = c0 h^3 + c1 h^2 + c2 h + c3`` (``h`` from its knot): ``q'''``
    is constant, ``q''`` linear (extremes at the ends), ``q'`` a parabola (extremes at
    the ends or at its vertex ``h = -c1 / (3 c0)``).
    """
    c0, c1, c2 = spline.c[0], spline.c[1], spline.c[2]  # (M-1, n) each
    h = np.diff(spline.x)[:, None]
    d1_ends = np.maximum(np.abs(c2), np.abs(3.0 * c0 * h**2 + 2.0 * c1 * h + c2))
    with np.errstate(divide="ignore", invalid="ignore"):
        h_vertex = -c1 / (3.0 * c0)
        inside = (c0 != 0.0) & (h_vertex > 0.0) & (h_vertex < h)
        d1_vertex = np.where(inside, np.abs(c2 - c1**2 / (3.0 * c0)), 0.0)
    d1 = np.maximum(d1_ends, d1_vertex)
    d2 = np.maximum(np.abs(2.0 * c1), np.abs(6.0 * c0 * h + 2.0 * c1))
    d3 = np.abs(6.0 * c0)
    return d1, d2, d3


def derivative_bounds(spline: CubicSpline) -> PathDerivativeBounds:
    """Exact maxima of ``|q'|``, ``|q''|``, ``|q'''|`` of a cubic spline, per joint
    (the largest of :func:`interval_maxima`)."""
    d1, d2, d3 = interval_maxima(spline)
    return PathDerivativeBounds(d1.max(axis=0), d2.max(axis=0), d3.max(axis=0))


def rest_to_rest_duration(v: np.ndarray | float, a: np.ndarray | float, j: np.ndarray | float) -> np.ndarray:
    """Duration (s) of the time-optimal jerk-limited 1-DoF motion over a distance of 1
    from rest to rest, under velocity ``v``, acceleration ``a``, jerk ``j`` (arrays or
    scalars, broadcast together; all > 0). The classical 7-phase profile in closed form
    (what ruckig computes, without its discretisation), used to compare candidates fast."""
    v, a, j = np.broadcast_arrays(np.asarray(v, float), np.asarray(a, float), np.asarray(j, float))

    def time_to_speed(w: np.ndarray) -> np.ndarray:
        # From rest to speed w: with a constant-acceleration phase if w >= a^2 / j.
        return np.where(w * j >= a * a, w / a + a / j, 2.0 * np.sqrt(w / j))

    t_v = time_to_speed(v)
    cruises = v * t_v <= 1.0  # speeding up and slowing down cover v * t_v
    t_cruise = t_v + 1.0 / v
    # Peak speed w < v where the motion never cruises: w * time_to_speed(w) = 1.
    w_acc = 0.5 * a * (-a / j + np.sqrt((a / j) ** 2 + 4.0 / a))
    w = np.where(w_acc * j >= a * a, w_acc, (0.5 * np.sqrt(j)) ** (2.0 / 3.0))
    return np.where(cruises, t_cruise, 2.0 * time_to_speed(w))


def bang_coast_bang_duration(d: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Duration (s) of the time-optimal rest-to-rest motion over distances ``d`` (rad)
    under velocity ``v`` and acceleration ``a`` alone, no jerk limit (arrays broadcast
    together; v, a > 0): a lower bound of any motion that covers ``d``."""
    return np.where(d > v * v / a, d / v + v / a, 2.0 * np.sqrt(d / a))


def path_rate_limits(
    bounds: PathDerivativeBounds, dq_max: np.ndarray, ddq_max: np.ndarray, dddq_max: np.ndarray, grid: int
) -> PathRateLimits:
    """Largest path rates ``(V, A, J)`` that keep every joint within its limits.

    With ``d1, d2, d3`` the maxima of ``|q'|, |q''|, |q'''|`` over the segment, the
    chain rule bounds every joint ``i`` everywhere by::

        d1_i V                          <= dq_max_i
        d1_i A + d2_i V^2               <= ddq_max_i
        d1_i J + 3 d2_i V A + d3_i V^3  <= dddq_max_i

    (conservative: the maxima need not coincide). Velocity eats into the acceleration
    budget and both into the jerk budget, so the split matters; the candidates are a
    ``grid`` x ``grid`` set of ``V`` (fractions of its largest feasible value) and
    ``A`` (fractions of the largest one left by that ``V``), ``J`` the largest one left
    by both, and the one with the shortest rest-to-rest duration wins. Joints that do
    not move (``d1 = 0``) bound nothing. :func:`path_rate_limits_many` does the same
    for many sets of maxima at once.
    """
    v, a, j = path_rate_limits_many(bounds.d1[None], bounds.d2[None], bounds.d3[None], dq_max, ddq_max, dddq_max, grid)
    return PathRateLimits(float(v[0]), float(a[0]), float(j[0]))


def path_rate_limits_many(
    d1: np.ndarray,
    d2: np.ndarray,
    d3: np.ndarray,
    dq_max: np.ndarray,
    ddq_max: np.ndarray,
    dddq_max: np.ndarray,
    grid: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`path_rate_limits` of B sets of maxima ``d1, d2, d3`` (B, n) (e.g. one per
    spline interval, :func:`interval_maxima`): ``(V, A, J)``, (B,) each, capped at
    :data:`PATH_RATE_CAP`.

    Raises
    ------
    PlanningError
        No candidate satisfies the limits for some set (the path is too curved).
    """
    moving = d1 > _DERIVATIVE_EPS  # (B, n)
    inf = np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        v_top = np.minimum.reduce(
            [
                np.where(moving, dq_max / d1, inf).min(axis=1),
                np.where(moving, np.sqrt(ddq_max / d2), inf).min(axis=1),  # beyond it q'' V^2 alone breaks the limit
                np.where(moving, np.cbrt(dddq_max / d3), inf).min(axis=1),  # beyond it q''' V^3 alone breaks it
                np.full(len(d1), PATH_RATE_CAP[0]),
            ]
        )  # (B,)
        fractions = np.r_[np.arange(1, grid + 1) / (grid + 1), 1.0]  # 0 would leave no budget
        V = v_top[:, None, None, None] * fractions[None, :, None, None]  # (B, G+1, 1, 1); V = v_top: if A, J > 0
        m, e1, e2, e3 = (x[:, None, None, :] for x in (moving, d1, d2, d3))  # (B, 1, 1, n)
        A_top = np.where(m, (ddq_max - e2 * V**2) / e1, inf).min(axis=-1, keepdims=True)  # (B, G+1, 1, 1)
        A = np.minimum(A_top, PATH_RATE_CAP[1]) * fractions[None, None, :, None]  # (B, G+1, G+1, 1)
        J = np.where(m, (dddq_max - 3.0 * e2 * V * A - e3 * V**3) / e1, inf).min(axis=-1)  # (B, G+1, G+1)
    J = np.minimum(J, PATH_RATE_CAP[2])
    V, A = np.broadcast_to(V[..., 0], J.shape), A[..., 0]
    feasible = (A > 0.0) & (J > 0.0)
    if not np.all(np.any(feasible, axis=(1, 2))):
        raise PlanningError("time scaling: no path rates satisfy the joint limits (path too curved?)")
    T = np.full(J.shape, np.inf)
    T[feasible] = rest_to_rest_duration(V[feasible], A[feasible], J[feasible])
    best = np.argmin(T.reshape(len(T), -1), axis=1)
    still = ~np.any(moving, axis=1)  # nothing moves: the caps
    V_best, A_best, J_best = (
        np.where(still, cap, X.reshape(len(X), -1)[np.arange(len(X)), best]) for X, cap in zip((V, A, J), PATH_RATE_CAP)
    )
    return V_best, A_best, J_best
