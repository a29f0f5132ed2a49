"""A segment's time law from the time-optimal one (TOPP-RA), smoothed to a jerk limit.

:mod:`cvfd.planning.timescale` plans ``s(t)`` with path-rate limits that are constant
over a segment. On a curved screw, where the joints' motion per unit of ``s`` changes all along the
segment, that leaves time on the table: 1.2-1.35x the time-optimal duration. Here the
path speed varies continuously instead:

1. TOPP-RA (the ``toppra`` package, reachability analysis) gives the time-optimal
   rest-to-rest law under the joint velocity and acceleration limits on a grid of
   parameters spaced evenly along the joints' arc length (:func:`even_grid`), with
   constant path acceleration between gridpoints (:func:`optimal_speeds`). It knows no
   jerk limit; its path acceleration jumps at gridpoints, by up to twice its limit where
   it switches from full acceleration to full braking.
2. A moving average of width ``w`` over time (a box filter, :func:`smoothed_law`) turns
   each jump ``da`` of the acceleration into a ramp of slope ``da / w``: the law then has
   piecewise constant jerk, exactly the layout of
   :class:`~cvfd.planning.time_law.TimeLaw`, starts and ends at rest, and lasts ``w``
   longer. ``w`` is chosen so that the largest jump, through the largest ``|q'|``,
   meets the joints' jerk limits (:func:`smoothing_window`). A moving average keeps
   ``s`` in [0, 1], ``s_d >= 0``, and ``|s_d|, |s_dd|`` within their range over the
   window; the joint limits, which also depend on where on the path the law is, may be
   exceeded slightly; the caller measures the law's 1 kHz commands, caps the path speed
   where they exceed a limit and plans again (:func:`cvfd.planning.timescale.topp_laws`),
   and compresses what it keeps to its margin as for any other law.

The law is a candidate: the caller keeps the fastest of it and the path-rate laws.

Units: ``s`` is the spline's parameter (its knots span [0, 1]); time in seconds;
``s_d`` in 1/s, ``s_dd`` 1/s^2, ``s_ddd`` 1/s^3; joint limits rad/s, rad/s^2, rad/s^3.
"""

from __future__ import annotations

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
from scipy.interpolate import CubicSpline
from toppra.algorithm import ParameterizationReturnCode
from toppra.exceptions import ToppraError

from cvfd.errors import PlanningError
from cvfd.planning.time_law import TimeLaw

#: toppra's LP solver: pure Cython, no external dependency.
_SOLVER = "seidel"
#: :func:`even_grid` measures the arc length on this many times its points.
_DENSE_FACTOR = 16
#: Share of ``s`` in :func:`even_grid`'s length: keeps its grid increasing where the
#: joints stand still.
_GRID_BLEND = 1e-3
#: Below this squared path speed (normalised units) a gridpoint counts as at rest.
_REST_SPEED_SQ = 1e-14
#: A speed cap of this (1/s) caps nothing (and no grid point is added for it).
NO_CAP = 1e9
#: Breakpoints of the smoothed law closer than this (s) are one.
_TIME_EPS = 1e-12


def even_grid(spline: CubicSpline, dq_max: np.ndarray, gridpoints: int, knots: bool = False) -> np.ndarray:
    """``gridpoints`` parameters from 0 to 1 spaced evenly along the joints' arc length
    in units of their velocity limits ``dq_max`` (n,): a grid uniform in ``s`` would step
    over a part of the curve where the joints move much per unit of ``s`` and leave the
    limits unchecked there. With ``knots``, the spline's knots and the midpoints between
    them too (a curve rounded close to a corner bends within a few of them)."""
    u = np.linspace(0.0, 1.0, _DENSE_FACTOR * gridpoints)
    steps = np.linalg.norm(np.diff(spline(u), axis=0) / dq_max, axis=1)
    length = np.r_[0.0, np.cumsum(steps)] + _GRID_BLEND * u * max(float(steps.sum()), 1.0)
    s = np.interp(np.linspace(0.0, length[-1], gridpoints), length, u)
    if knots:
        x = spline.x
        s = np.unique(np.r_[s, x, 0.5 * (x[1:] + x[:-1])])
        s = s[np.r_[True, np.diff(s) > 1e-9]]
    s[0], s[-1] = 0.0, 1.0
    return s


def optimal_speeds(
    spline: CubicSpline,
    dq_max: np.ndarray,
    ddq_max: np.ndarray,
    gridpoints: int,
    knots: bool = False,
    speed_cap: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Time-optimal rest-to-rest path speeds along ``spline`` (knots spanning [0, 1]):
    ``(s, s_d)``, (gridpoints,) each, ``s`` from 0 to 1 (:func:`even_grid`), ``s_d`` in
    1/s, under ``|dq| <= dq_max`` and ``|ddq| <= ddq_max`` (n,) at every gridpoint
    (``knots``: the grid includes the spline's knots, :func:`even_grid`). ``speed_cap``:
    ``(s, cap)`` (C,) each, a further bound ``s_d <= cap`` (1/s) interpolated between
    its points (where a measurement found the limits exceeded between gridpoints;
    :data:`NO_CAP` caps nothing).

    toppra works with the squared path speed and absolute tolerances, so it is solved in
    units where the largest joint travel is 1 and time is of the order of the motion's
    (an upper bound of the slowest joint's rest-to-rest time alone is 1), then
    converted back.

    Raises
    ------
    PlanningError
        toppra found no parameterisation, or failed numerically.
    """
    s = even_grid(spline, dq_max, gridpoints, knots)
    if speed_cap is not None:  # the cap holds where the grid has points: put some there
        s = np.unique(np.r_[s, speed_cap[0][speed_cap[1] < NO_CAP]])
        s = s[np.r_[True, np.diff(s) > 1e-9]]
        s[-1] = 1.0
    q = spline(s)
    travel = np.abs(np.diff(q, axis=0)).sum(axis=0)  # (n,) rad
    d_scale = float(travel.max())
    t_scale = float(np.max(2.0 * np.sqrt(travel / ddq_max) + travel / dq_max))  # an upper bound suffices
    curve = toppra.SplineInterpolator(spline.x, (spline(spline.x) - q[0]) / d_scale, bc_type="not-a-knot")
    constraints = [
        toppra.constraint.JointVelocityConstraint(dq_max * t_scale / d_scale),
        toppra.constraint.JointAccelerationConstraint(ddq_max * t_scale**2 / d_scale),
    ]
    if speed_cap is not None:
        constraints.append(_PathSpeedCap(spline.c.shape[-1], speed_cap[0], speed_cap[1] * t_scale))
    try:
        instance = toppra.algorithm.TOPPRA(constraints, curve, gridpoints=s, solver_wrapper=_SOLVER)
        instance.compute_parameterization(0.0, 0.0)
    except (ToppraError, ValueError, ArithmeticError, AssertionError) as e:
        raise PlanningError(f"time scaling: toppra failed: {e}") from e
    data = instance.problem_data
    if data.return_code != ParameterizationReturnCode.Ok or data.sd_vec is None:
        raise PlanningError(f"time scaling: toppra found no parameterisation ({data.return_code})")
    sd = np.asarray(data.sd_vec, dtype=float)
    if not np.all(np.isfinite(sd)) or np.all(sd[1:-1] ** 2 <= _REST_SPEED_SQ):
        raise PlanningError("time scaling: toppra returned no motion")
    return np.asarray(data.gridpoints, dtype=float), np.maximum(sd, 0.0) / t_scale


class _PathSpeedCap(toppra.constraint.JointVelocityConstraintVarying):
    """``s_d <= cap(s)`` (normalised units) as toppra's bound on ``x = s_d**2`` at each
    gridpoint, computed for all gridpoints at once (toppra's own varying velocity
    constraint calls a function per gridpoint)."""

    def __init__(self, dof: int, cap_s: np.ndarray, cap: np.ndarray):
        super().__init__(lambda _: np.tile([-np.inf, np.inf], (dof, 1)))
        self._cap_s, self._cap = cap_s, cap

    def compute_constraint_params(self, path, gridpoints):
        x_max = np.interp(gridpoints, self._cap_s, self._cap) ** 2
        return None, None, None, None, None, None, np.stack([np.zeros(len(gridpoints)), x_max], axis=1)


def _stages(s: np.ndarray, sd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The law through gridpoint speeds ``sd`` (N,) at ``s`` (N,) with constant path
    acceleration between gridpoints: per stage (N - 1,), its start time, ``s``, ``s_d``
    at its start and its acceleration; plus the end time as the last start (N,)."""
    ds = np.diff(s)
    dt = 2.0 * ds / (sd[:-1] + sd[1:])
    acc = (sd[1:] ** 2 - sd[:-1] ** 2) / (2.0 * ds)
    return np.r_[0.0, np.cumsum(dt)], s[:-1], sd[:-1], acc


def smoothing_window(
    spline: CubicSpline, s: np.ndarray, sd: np.ndarray, dddq_max: np.ndarray, jerk_share: float
) -> float:
    """Width (s) of the moving average that keeps the jerk of the acceleration jumps of
    the law through ``(s, sd)`` within ``jerk_share`` of ``dddq_max`` (n,): the largest
    ``|q'_i(s_k)| |da_k| / (jerk_share dddq_max_i)`` over gridpoints ``k`` and joints
    ``i``, ``da_k`` the jump of the path acceleration at gridpoint ``k`` (from rest at
    the ends)."""
    _, _, _, acc = _stages(s, sd)
    jumps = np.abs(np.diff(np.r_[0.0, acc, 0.0]))  # (N,) at each gridpoint
    d1 = np.abs(spline(s, 1))  # (N, n)
    return float(np.max(d1 * jumps[:, None] / (jerk_share * dddq_max)))


def smoothed_law(s: np.ndarray, sd: np.ndarray, window_s: float) -> TimeLaw:
    """The law through gridpoint speeds ``sd`` (N,) at ``s`` (N,, from 0 to 1), constant
    path acceleration between gridpoints, averaged over a moving window of
    ``window_s`` seconds: ``s_w(t) = (1/w) int_{t-w}^{t} s(tau) dtau``, the raw law at
    rest at 0 before its start and at 1 after its end. Its jerk
    ``(a(t) - a(t - w)) / w`` is constant between the raw breakpoints and those shifted
    by ``w``; it lasts ``w`` longer than the raw law."""
    w = float(window_s)
    t_k, s_k, v_k, a_k = _stages(s, sd)
    T = float(t_k[-1])
    # Integral of the raw s(t) from 0 to each stage start (exact: s is quadratic per stage).
    h = np.diff(t_k)
    I_k = np.r_[0.0, np.cumsum(h * (s_k + h * (v_k / 2.0 + h * a_k / 6.0)))]

    def raw(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """a (from the right), s_d, s and its integral of the raw law at times x."""
        i = np.clip(np.searchsorted(t_k, x, side="right") - 1, 0, len(a_k) - 1)
        hx = x - t_k[i]
        a = np.where((x < 0.0) | (x >= T), 0.0, a_k[i])
        v = np.where(x < 0.0, 0.0, np.where(x >= T, 0.0, v_k[i] + a_k[i] * hx))
        p = np.where(x < 0.0, 0.0, np.where(x >= T, 1.0, s_k[i] + hx * (v_k[i] + hx * a_k[i] / 2.0)))
        integral = np.where(
            x < 0.0,
            0.0,
            np.where(x >= T, I_k[-1] + (x - T), I_k[i] + hx * (s_k[i] + hx * (v_k[i] / 2.0 + hx * a_k[i] / 6.0))),
        )
        return a, v, p, integral

    ends = np.unique(np.r_[t_k, t_k + w])
    ends = ends[np.r_[True, np.diff(ends) > _TIME_EPS]]
    starts = ends[:-1]  # the last one is the end, T + w
    _, v_now, p_now, i_now = raw(starts)
    _, v_before, p_before, i_before = raw(starts - w)
    # The jerk from mid-phase: at a start t_k + w, (t_k + w) - w may round below t_k.
    middle = 0.5 * (starts + ends[1:])
    a_now, a_before = raw(middle)[0], raw(middle - w)[0]
    return TimeLaw(
        T + w, starts, (i_now - i_before) / w, (p_now - p_before) / w, (v_now - v_before) / w, (a_now - a_before) / w
    )


def topp_law(
    spline: CubicSpline,
    dq_max: np.ndarray,
    ddq_max: np.ndarray,
    dddq_max: np.ndarray,
    gridpoints: int,
    jerk_share: float,
    knots: bool = False,
    speed_cap: tuple[np.ndarray, np.ndarray] | None = None,
) -> TimeLaw:
    """The time-optimal law along ``spline`` under the velocity and acceleration limits
    (n,) on ``gridpoints`` parameters (:func:`optimal_speeds`), averaged over the window
    that keeps its acceleration jumps within ``jerk_share`` of the jerk limits ``dddq_max``
    (:func:`smoothing_window`, :func:`smoothed_law`).

    Raises
    ------
    PlanningError
        toppra failed.
    """
    s, sd = optimal_speeds(spline, dq_max, ddq_max, gridpoints, knots, speed_cap)
    return smoothed_law(s, sd, smoothing_window(spline, s, sd, dddq_max, jerk_share))
