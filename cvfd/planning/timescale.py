"""Time scaling of geometric joint paths along their path parameter (ruckig, 1 DoF).

The geometric path is the point: the TCP must stay on each segment's screw, so the
joints are never interpolated in time on their own. Each :class:`JointPath` becomes a
C2 joint curve ``q(s)`` (a cubic spline through its waypoints, ``s`` being the ScLERP
parameter itself) and only the *time law* ``s(t)`` is planned, by ruckig, as a 1-DoF
state-to-state trajectory ``s: 0 -> 1`` from rest to rest (community edition, offline,
no intermediate waypoints). Then, by the chain rule,

    dq/dt    = q' s_d
    d2q/dt2  = q' s_dd + q'' s_d^2
    d3q/dt3  = q' s_ddd + 3 q'' s_d s_dd + q''' s_d^3

with ``'`` the derivative along ``s`` and ``s_d, s_dd, s_ddd`` the time derivatives of
``s``. Limits on ``s_d, s_dd, s_ddd`` (:class:`PathRateLimits`) are derived from the
joint limits with these formulas and the exact maxima of ``|q'|, |q''|, |q'''|`` over
the segment (:func:`path_rate_limits`); see the module's functions for the details.
That bound holds in continuous time, everywhere. With ``config.tighten`` (default) each
segment's time law is then compressed uniformly in time until its 1 kHz command stream
(finite differences, what libfranka checks and what :mod:`cvfd.planning.check`
verifies) reaches the safety margin; the commands then meet the limits, while the
continuous-time jerk inside jerk phases shorter than a few control periods may exceed
the jerk limit (up to about 1.3x seen at speed factor 1): that spike lasts less than
the controller can see. ``tighten=False`` keeps the continuous-time guarantee, about
5-10 % slower.

Segments run back to back, each from rest to rest (with a rest of
``config.join_dwell_periods`` control periods between them); durations are whole
multiples of the control period (the time-optimal law slowed uniformly to the next
one), so a 1 kHz command stream lands on every segment's end point exactly.

One set of path rates per segment, from the worst ``q', q'', q'''`` on it, is slower
than a time-optimal law where the joint motion per unit of ``s`` varies along the
segment. Two remedies, each kept only where it is faster. Since ``s`` is only a
parameter of the curve, each segment is time-scaled along each of
``config.parameterisations`` of its waypoints (:func:`spline_knots`): the ScLERP
parameter itself, and the joints' arc length in units of their velocity limits (which
evens out ``|q'|`` along the segment). Both splines pass through the same waypoints;
:meth:`Trajectory.sample_s` maps the spline's parameter back to the path's ``s``. And
with ``config.piecewise_velocity`` each is also planned with rates that vary along it
(:mod:`cvfd.planning.piecewise_rates`: pieces of the spline with their own maxima). The
bounds themselves are in :mod:`cvfd.planning.path_rates`.

The fastest remedy, on by default (``config.topp_law``): the time-optimal law under the
velocity and acceleration limits (TOPP-RA, the ``toppra`` package), its path speed
varying continuously along the curve, averaged over a few milliseconds so that its
acceleration jumps meet the jerk limit (:mod:`cvfd.planning.topp_law`). It is a
candidate like the others, measured and compressed at 1 kHz like them; the single law
is always planned too, and is what remains if toppra fails.

Limitations: every join is a stop; a piecewise law comes to zero path acceleration at
each boundary between its pieces.

Typical use::

    traj = time_scale(paths, PANDA_LIMITS, TimeScalingConfig(speed_factor=0.5))
    times, q, dq, ddq = traj.sample_uniform()           # (K,), (K, 7) x 3
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from ruckig import InputParameter, Ruckig, RuckigError
from ruckig import Trajectory as RuckigTrajectory
from scipy.interpolate import CubicSpline

from cvfd.errors import PlanningError, TrajectoryLimitError
from cvfd.planning.check import check_trajectory, peak_ratios  # check.py needs this module for typing only
from cvfd.planning.limits import CONTROL_PERIOD_S, PANDA_LIMITS, JointLimits
from cvfd.planning.path import JointPath
from cvfd.planning.path_rates import PATH_RATE_CAP as _PATH_RATE_CAP
from cvfd.planning.path_rates import (
    PathRateLimits,
    bang_coast_bang_duration,
    derivative_bounds,
    path_rate_limits,
    rest_to_rest_duration,
)
from cvfd.planning.piecewise_rates import RUCKIG_OK as _RUCKIG_OK
from cvfd.planning.piecewise_rates import PiecewiseRates, piecewise_rates, plan_phases, ruckig_phases
from cvfd.planning.topp_law import FixedLaw, topp_law

#: What a segment's time law is planned from: path-rate limits (one set, or one per
#: piece of the path), or the law itself (TOPP-RA's, smoothed).
LawSpec = PathRateLimits | PiecewiseRates | FixedLaw
#: Spline end conditions: not-a-knot reproduces a cubic path exactly and needs no
#: made-up end derivatives.
_SPLINE_BC = "not-a-knot"
#: Relative slack when counting whole control periods in a duration (float rounding).
_TIME_ROUNDING = 1e-9
#: Share of the ScLERP parameter added to the arc-length parameter: keeps the knots
#: strictly increasing where waypoints do not move the joints at all, and is too small
#: to bend the curve anywhere else (a larger share would, where the joints move slowly).
_ARC_LENGTH_BLEND = 1e-6
#: The TOPP-RA law is planned only where the single law takes longer than this times
#: the slowest joint's own rest-to-rest time (a lower bound of any law): on a straight
#: joint line the single law is within 3 % of it, and TOPP-RA could gain nothing.
TOPP_GAIN_FACTOR = 1.03
#: The parameterisations :func:`spline_knots` knows.
PARAMETERISATIONS = ("path", "arc_length")


@dataclass(frozen=True)
class TimeScalingConfig:
    """Options of :func:`time_scale`.

    Attributes
    ----------
    speed_factor : float, in (0, 1], default 0.5
        Fraction of the robot's dynamic limits the trajectory may use: velocity,
        acceleration and jerk limits all become ``v * f``, ``a * f``, ``j * f``
        (the positions are untouched). The duration grows by somewhat less than
        ``1 / f`` where acceleration or jerk, not velocity, dominates.
    safety_margin : float, in (0, 1], default 0.95
        Fraction of the (speed-scaled) limits the profile plans to reach, so that the
        finite-difference check at 1 kHz passes despite sampling and rounding. The
        trajectory is *verified* against the speed-scaled limits without the margin.
    control_period_s : float, default :data:`CONTROL_PERIOD_S` (0.001 s)
        Period of the command stream: segment durations are rounded up to whole
        multiples of it and the verification samples at
        ``1 / control_period_s``.
    tighten : bool, default True
        After the conservative chain-rule bound, measure the peaks the segment's command
        stream actually reaches (finite differences at the control rate, as verified)
        and compress its time law uniformly in time (``s_d k``, ``s_dd k^2``,
        ``s_ddd k^3``) until the tightest joint quantity meets the margin.
    tighten_passes : int, default 4
        At most this many measurements per segment (the finite differences do not
        scale exactly like ``k, k^2, k^3``, so a compression may miss the margin either
        way); the fastest measured rates within the margin are kept, and the passes
        stop once they are within ``tighten_tolerance`` of it.
    tighten_tolerance : float, default 0.01
        Relative distance to the margin at which tightening stops.
    max_retries : int, default 4
        How often a segment that fails the 1 kHz verification is slowed and re-planned
        before :class:`TrajectoryLimitError` is raised.
    retry_time_factor : float, in (0, 1), default 0.9
        Uniform time compression factor of one retry (at most; a retry slows the
        segment by more when its measured excess asks for it).
    still_tolerance_rad : float, default 1e-9
        A path whose joints all stay within this of their first waypoint (rad) is
        "no motion": a zero-duration segment.
    join_tolerance_rad : float, default 1e-6
        Largest joint jump allowed between the end of one path and the start of the
        next (rad); the segments are executed back to back.
    join_dwell_periods : int, default 2
        Control periods the robot holds still between two segments (2 ms by default).
        Two periods keep every finite-difference stencil (velocity 2 commands, jerk 4)
        from spanning the motions of both segments, so each segment meets the limits in
        the stream exactly as it was measured alone; with 0 the segments touch and a
        jerk peak across a join is left to the verification and its retries.
    bound_grid : int, default 12
        Candidate values per axis when splitting the joint limits between the terms of
        the chain rule (see :func:`path_rate_limits`).
    parameterisations : tuple of str, default ("arc_length",)
        The parameters of each segment's curve its time law is planned along (see
        :func:`spline_knots`); the fastest is kept. With the TOPP-RA law the parameter
        hardly matters (the law follows the curve, not its parameter): on 12 plans of
        the benchmark's slowest trials, adding ``"path"`` changed no motion's duration
        by more than 0.1 % and doubled the time scaling's cost.
    piecewise_velocity : bool, default False
        Also plan each segment with a path-velocity limit that varies along it
        (:mod:`cvfd.planning.piecewise_rates`: each part of the curve as fast as its own
        joint motion allows) and keep it where it is faster than one set of rates. The
        TOPP-RA law is faster wherever this one is; an option for ``topp_law=False``.
    topp_law : bool, default True
        Also plan each segment with the time-optimal law under the velocity and
        acceleration limits (TOPP-RA), smoothed to the jerk limit
        (:mod:`cvfd.planning.topp_law`), and keep it where it is the fastest.
    topp_gridpoints : int, default 100
        Parameters along the segment at which TOPP-RA enforces the limits (>= 10),
        spaced evenly along the joints' arc length; between them the 1 kHz measurement
        and compression keep the law within the limits. On 12 of the benchmark's
        slowest plans, 100 points made the motions 0.2 % longer on average than 200
        (2 % at most) for two thirds of the time scaling's cost (about 5 ms a segment
        on this machine). TOPP-RA is skipped where the single law is within
        :data:`TOPP_GAIN_FACTOR` of a lower bound (a straight joint line).
    topp_jerk_share : float, in (0, 1], default 0.8
        Share of the jerk limit the smoothed acceleration jumps of the TOPP-RA law may
        use; the rest is left to the chain rule's other jerk terms.
    """

    speed_factor: float = 0.5
    safety_margin: float = 0.95
    control_period_s: float = CONTROL_PERIOD_S
    tighten: bool = True
    tighten_passes: int = 4
    tighten_tolerance: float = 0.01
    max_retries: int = 4
    retry_time_factor: float = 0.9
    still_tolerance_rad: float = 1e-9
    join_tolerance_rad: float = 1e-6
    join_dwell_periods: int = 2
    bound_grid: int = 12
    parameterisations: tuple = ("arc_length",)
    piecewise_velocity: bool = False
    topp_law: bool = True
    topp_gridpoints: int = 100
    topp_jerk_share: float = 0.8

    def __post_init__(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"time scaling: {what}")

        need(0.0 < self.speed_factor <= 1.0, f"speed_factor must be in (0, 1], got {self.speed_factor}")
        need(0.0 < self.safety_margin <= 1.0, f"safety_margin must be in (0, 1], got {self.safety_margin}")
        need(self.control_period_s > 0.0, f"control_period_s must be > 0, got {self.control_period_s}")
        need(self.tighten_passes >= 1, f"tighten_passes must be >= 1, got {self.tighten_passes}")
        need(0.0 < self.tighten_tolerance < 1.0, f"tighten_tolerance must be in (0, 1), got {self.tighten_tolerance}")
        need(self.max_retries >= 0, f"max_retries must be >= 0, got {self.max_retries}")
        need(0.0 < self.retry_time_factor < 1.0, f"retry_time_factor must be in (0, 1), got {self.retry_time_factor}")
        need(self.still_tolerance_rad >= 0.0, f"still_tolerance_rad must be >= 0, got {self.still_tolerance_rad}")
        need(self.join_tolerance_rad >= 0.0, f"join_tolerance_rad must be >= 0, got {self.join_tolerance_rad}")
        need(self.join_dwell_periods >= 0, f"join_dwell_periods must be >= 0, got {self.join_dwell_periods}")
        need(self.bound_grid >= 2, f"bound_grid must be >= 2, got {self.bound_grid}")
        object.__setattr__(self, "parameterisations", tuple(self.parameterisations))
        need(len(self.parameterisations) > 0 and set(self.parameterisations) <= set(PARAMETERISATIONS),
             f"parameterisations must be some of {list(PARAMETERISATIONS)}, got {list(self.parameterisations)}")
        need(isinstance(self.piecewise_velocity, bool), f"piecewise_velocity must be true or false, got "
             f"{self.piecewise_velocity!r}")
        need(isinstance(self.topp_law, bool), f"topp_law must be true or false, got {self.topp_law!r}")
        need(int(self.topp_gridpoints) == self.topp_gridpoints and self.topp_gridpoints >= 10,
             f"topp_gridpoints must be an integer >= 10, got {self.topp_gridpoints}")
        need(0.0 < self.topp_jerk_share <= 1.0, f"topp_jerk_share must be in (0, 1], got {self.topp_jerk_share}")


# --------------------------------------------------------------------------- curves


def spline_knots(path: JointPath, parameterisation: str = "path", dq_max: np.ndarray | None = None) -> np.ndarray:
    """Parameter values (M,) of the path's M waypoints, from ``path.s[0]`` to ``path.s[-1]``.

    ``"path"``: ``path.s``, the ScLERP parameter. ``"arc_length"``: the cumulative
    length of the waypoint polygon, each joint's step divided by its velocity limit
    ``dq_max`` (n,) rad/s (Euclidean norm over the joints), plus
    :data:`_ARC_LENGTH_BLEND` of ``path.s``; ``path.s`` where the joints do not move."""
    s = np.asarray(path.s, dtype=float)
    if parameterisation == "path":
        return s
    if parameterisation != "arc_length":
        raise PlanningError(f"time scaling: unknown parameterisation {parameterisation!r}; known: {PARAMETERISATIONS}")
    scale = np.ones(path.q.shape[1]) if dq_max is None else np.asarray(dq_max, dtype=float)
    steps = np.linalg.norm(np.diff(path.q, axis=0) / scale, axis=1)
    span = s[-1] - s[0]
    if len(steps) == 0 or steps.sum() <= 0.0 or span <= 0.0:
        return s
    u = np.r_[0.0, np.cumsum(steps)] / steps.sum() + _ARC_LENGTH_BLEND * (s - s[0]) / span
    return s[0] + span * u / u[-1]


def joint_spline(path: JointPath, parameterisation: str = "path", dq_max: np.ndarray | None = None) -> CubicSpline:
    """C2 curve ``q(u)`` through the path's waypoints: knots ``u`` (M,) from
    :func:`spline_knots`, ``q`` (M, n)."""
    return CubicSpline(spline_knots(path, parameterisation, dq_max), path.q, axis=0, bc_type=_SPLINE_BC)


# --------------------------------------------------------------------------- time law


@dataclass(frozen=True)
class TimeLaw:
    """``s(tau)`` of one segment, piecewise constant jerk, from rest at ``s = 0`` to rest
    at ``s = 1``; ``tau`` (s) is the time since the segment started.

    Attributes
    ----------
    duration : float
        Seconds; 0 for a segment without motion.
    phase_start : ndarray (P,)
        Start time of each constant-jerk phase (s), increasing, first 0.
    s0, sd0, sdd0 : ndarray (P,)
        ``s`` (1), ``s_d`` (1/s), ``s_dd`` (1/s^2) at each phase start.
    jerk : ndarray (P,)
        ``s_ddd`` (1/s^3) during each phase.
    """

    duration: float
    phase_start: np.ndarray
    s0: np.ndarray
    sd0: np.ndarray
    sdd0: np.ndarray
    jerk: np.ndarray

    @staticmethod
    def still() -> "TimeLaw":
        """The law of a segment without motion: it is over (``s = 1``) at once."""
        one = np.ones(1)
        zero = np.zeros(1)
        return TimeLaw(0.0, zero, one, zero, zero, zero)

    @staticmethod
    def from_ruckig(trajectory: RuckigTrajectory) -> "TimeLaw":
        """Phases of ruckig's 1-DoF profile (its brake phases first, if any)."""
        durations, j, a, v, p = ruckig_phases(trajectory)
        starts = np.r_[0.0, np.cumsum(durations)[:-1]]
        return TimeLaw(float(trajectory.duration), starts, np.array(p), np.array(v), np.array(a), np.array(j))

    def slowed(self, c: float, duration: float) -> "TimeLaw":
        """The law ``s(c tau)`` (``c`` in (0, 1]), which lasts ``duration`` (= the old
        duration / c, given to keep it a whole number of control periods exactly)."""
        return TimeLaw(
            duration, self.phase_start / c, self.s0.copy(), self.sd0 * c, self.sdd0 * c**2, self.jerk * c**3
        )

    def positions(self, tau: np.ndarray) -> np.ndarray:
        """``s`` alone at times ``tau`` (K,), (K,): the cheap path for command streams."""
        tau = np.clip(np.asarray(tau, dtype=float), 0.0, self.duration)
        k = np.searchsorted(self.phase_start, tau, side="right") - 1
        h = tau - self.phase_start[k]
        s = self.s0[k] + h * (self.sd0[k] + h * (self.sdd0[k] / 2.0 + h * self.jerk[k] / 6.0))
        s[tau >= self.duration] = 1.0
        return np.clip(s, 0.0, 1.0)

    def evaluate(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``s, s_d, s_dd, s_ddd`` at times ``tau`` (K,), each (K,). Before the start the
        segment is at rest at ``s = 0``; from ``duration`` on, at rest at ``s = 1``."""
        tau = np.asarray(tau, dtype=float)
        k = np.clip(np.searchsorted(self.phase_start, tau, side="right") - 1, 0, len(self.phase_start) - 1)
        h = tau - self.phase_start[k]
        jk, ak, vk = self.jerk[k], self.sdd0[k], self.sd0[k]
        s = self.s0[k] + h * (vk + h * (ak / 2.0 + h * jk / 6.0))
        sd = vk + h * (ak + h * jk / 2.0)
        sdd = ak + h * jk
        sddd = jk.copy()
        before, after = tau <= 0.0, tau >= self.duration
        for arr, start_value, end_value in ((s, 0.0, 1.0), (sd, 0.0, 0.0), (sdd, 0.0, 0.0), (sddd, 0.0, 0.0)):
            arr[before] = start_value
            arr[after] = end_value
        return np.clip(s, 0.0, 1.0), sd, sdd, sddd


class _TimeLawPlanner:
    """One ruckig instance for the 1-DoF laws ``s: 0 -> 1`` from rest to rest."""

    def __init__(self, control_period_s: float):
        self._period = control_period_s
        self._otg = Ruckig(1)  # offline: no control cycle needed
        self._inp = InputParameter(1)
        self._inp.current_position = [0.0]
        self._inp.current_velocity = [0.0]
        self._inp.current_acceleration = [0.0]
        self._inp.target_position = [1.0]
        self._inp.target_velocity = [0.0]
        self._inp.target_acceleration = [0.0]
        self._out = RuckigTrajectory(1)

    def plan(self, rates: LawSpec) -> TimeLaw:
        """Time-optimal law under ``rates`` (a :class:`FixedLaw` as it is; for
        :class:`PiecewiseRates`: piece by piece,
        :func:`~cvfd.planning.piecewise_rates.plan_phases`), then slowed uniformly to the
        next whole number of control periods (at least one).

        Uniform slowing ``s(c tau)``, ``c <= 1``, lowers every derivative, so the
        rates still hold. (ruckig's own discrete durations re-solve the profile for
        the rounded time, which fails numerically for very short, stiff laws.)
        """
        if isinstance(rates, FixedLaw):
            return self._rounded(TimeLaw(rates.duration, rates.phase_start, rates.s0, rates.sd0, rates.sdd0,
                                         rates.jerk))
        if isinstance(rates, PiecewiseRates):
            starts, s0, sd0, sdd0, jerk, duration = plan_phases(rates)
            return self._rounded(TimeLaw(duration, starts, s0, sd0, sdd0, jerk))
        self._inp.max_velocity = [rates.velocity]
        self._inp.max_acceleration = [rates.acceleration]
        self._inp.max_jerk = [rates.jerk]
        try:
            result = self._otg.calculate(self._inp, self._out)
        except RuckigError as e:
            raise PlanningError(f"time scaling: ruckig failed for path rates {rates}: {e}") from e
        if result not in _RUCKIG_OK:
            raise PlanningError(f"time scaling: ruckig failed ({result}) for path rates {rates}")
        return self._rounded(TimeLaw.from_ruckig(self._out))

    def _rounded(self, law: TimeLaw) -> TimeLaw:
        periods = max(1, math.ceil(law.duration / self._period - _TIME_ROUNDING))
        return law.slowed(law.duration / (periods * self._period), periods * self._period)


# --------------------------------------------------------------------------- trajectory


@dataclass(frozen=True)
class TimedSegment:
    """One path with its time law, placed on the trajectory's clock.

    Attributes
    ----------
    start_time, duration : float
        Seconds; the segment covers ``[start_time, start_time + duration]``.
    path : JointPath
        The geometric path it follows.
    spline : CubicSpline
        ``q(s)``: the C2 joint curve through the path's waypoints.
    time_law : TimeLaw
        ``s(tau)``, ``tau = t - start_time``.
    rates : PathRateLimits or PiecewiseRates or FixedLaw
        The limits the time law was planned under (one set, or per piece of the path),
        or the law itself (TOPP-RA's, smoothed).
    """

    start_time: float
    duration: float
    path: JointPath
    spline: CubicSpline = field(repr=False)
    time_law: TimeLaw = field(repr=False)
    rates: LawSpec

    @property
    def label(self) -> str:
        return self.path.label

    @property
    def end_time(self) -> float:
        return self.start_time + self.duration


class Trajectory:
    """Time-scaled joint trajectory: segments back to back, each from rest to rest
    (possibly a few control periods of rest apart, see
    :attr:`TimeScalingConfig.join_dwell_periods`).

    Times ``t`` are seconds from the start of the first segment; joint arrays are
    (7,) for one time and (K, 7) for K times, joint order 1..7, rad, rad/s, rad/s^2.
    Before 0 the trajectory rests at its start, after :attr:`duration` at its end.
    """

    def __init__(self, segments: Sequence[TimedSegment]):
        if not segments:
            raise PlanningError("a trajectory needs at least one segment")
        self.segments: list[TimedSegment] = list(segments)
        self.segment_start_times = np.array([seg.start_time for seg in self.segments])
        self.duration: float = self.segments[-1].end_time

    def __repr__(self) -> str:
        return f"Trajectory({len(self.segments)} segments, {self.duration:.3f} s)"

    def locate(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment index (K,) and time within it ``tau`` (K,) for times (K,).

        A time on a join belongs to the segment that starts there (both are at rest at
        the same joint angles), a time in a rest between segments to the one before;
        zero-duration segments own no time unless last.
        """
        times = np.asarray(times, dtype=float)
        idx = np.searchsorted(self.segment_start_times, times, side="right") - 1
        idx = np.clip(idx, 0, len(self.segments) - 1)
        return idx, times - self.segment_start_times[idx]

    def _groups(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[int, slice | np.ndarray]]]:
        """:meth:`locate` plus, per segment that owns some of the times, which ones:
        a slice when the times are sorted (command streams), else a mask."""
        idx, tau = self.locate(times)
        if len(idx) > 1 and np.all(idx[1:] >= idx[:-1]):
            cuts = np.flatnonzero(np.diff(idx)) + 1
            bounds = np.r_[0, cuts, len(idx)]
            return idx, tau, [(int(idx[a]), slice(a, b)) for a, b in zip(bounds[:-1], bounds[1:])]
        return idx, tau, [(int(i), idx == i) for i in np.unique(idx)]

    def sample_s(self, t: float) -> tuple[int, float]:
        """(segment index, path parameter ``s`` in [0, 1]) at time ``t``."""
        idx, s = self.sample_s_many(np.array([t], dtype=float))
        return int(idx[0]), float(s[0])

    def sample_s_many(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`sample_s`: segment indices (K,) and ``s`` (K,). The time
        law runs along the spline's parameter; between two waypoints ``s`` is taken
        linear in it (exact at the waypoints)."""
        idx, tau, groups = self._groups(times)
        s = np.empty(len(idx))
        for i, which in groups:
            seg = self.segments[i]
            s[which] = np.interp(seg.time_law.positions(tau[which]), seg.spline.x, seg.path.s)
        return idx, s

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint angles, velocities, accelerations at time ``t``, (7,) each."""
        q, dq, ddq = self.sample_many(np.array([t], dtype=float))
        return q[0], dq[0], ddq[0]

    def sample_many(self, times: np.ndarray, order: int = 2) -> tuple[np.ndarray, ...]:
        """Joint derivatives 0..``order`` (at most 3: jerk) at times (K,), each (K, 7)."""
        idx, tau, groups = self._groups(times)
        n = self.segments[0].path.q.shape[1]
        out = tuple(np.empty((len(idx), n)) for _ in range(order + 1))
        for i, which in groups:
            seg = self.segments[i]
            for k, value in enumerate(_joint_derivatives(seg.spline, *seg.time_law.evaluate(tau[which]), order)):
                out[k][which] = value
        return out

    def positions(self, times: np.ndarray) -> np.ndarray:
        """Joint angles (K, 7) at times (K,)."""
        idx, tau, groups = self._groups(times)
        q = np.empty((len(idx), self.segments[0].path.q.shape[1]))
        for i, which in groups:
            seg = self.segments[i]
            q[which] = seg.spline(seg.time_law.positions(tau[which]))
        return q

    def uniform_times(self, dt: float = CONTROL_PERIOD_S) -> np.ndarray:
        """``0, dt, 2 dt, ...`` up to and including the end (the last clipped to
        :attr:`duration` if the duration is not a whole number of ``dt``), (K,)."""
        n = math.ceil(self.duration / dt - _TIME_ROUNDING)
        return np.minimum(np.arange(n + 1) * dt, self.duration)

    def sample_uniform(
        self, dt: float = CONTROL_PERIOD_S
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The command stream of a controller at period ``dt``: times (K,), joint
        angles, velocities, accelerations (K, 7) each."""
        times = self.uniform_times(dt)
        q, dq, ddq = self.sample_many(times)
        return times, q, dq, ddq



def _joint_derivatives(
    spline: CubicSpline, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray, sddd: np.ndarray, order: int
) -> list[np.ndarray]:
    """The chain rule: q, dq, ddq, dddq (K, n) from q(s) and s(t)'s derivatives (K,)."""
    out = [spline(s)]
    if order >= 1:
        d1 = spline(s, 1)
        out.append(d1 * sd[:, None])
    if order >= 2:
        d2 = spline(s, 2)
        out.append(d1 * sdd[:, None] + d2 * (sd**2)[:, None])
    if order >= 3:
        d3 = spline(s, 3)
        out.append(d1 * sddd[:, None] + 3.0 * d2 * (sd * sdd)[:, None] + d3 * (sd**3)[:, None])
    return out


# --------------------------------------------------------------------------- time_scale


@dataclass(frozen=True)
class _SegmentPlan:
    """What a segment needs before it is placed on the clock."""

    path: JointPath
    spline: CubicSpline
    rates: LawSpec
    still: bool


def _check_paths(paths: Sequence[JointPath], limits: JointLimits, config: TimeScalingConfig) -> None:
    if len(paths) == 0:
        raise PlanningError("time scaling: no paths given")
    n = len(limits.dq_max)
    for i, path in enumerate(paths):
        if path.q.shape[1] != n:
            raise PlanningError(f"time scaling: segment {i} has {path.q.shape[1]} joints, the limits {n}")
    for i in range(len(paths) - 1):
        jump = np.abs(paths[i + 1].q[0] - paths[i].q[-1])
        if np.max(jump) > config.join_tolerance_rad:
            joint = int(np.argmax(jump))
            raise PlanningError(
                f"time scaling: segment {i + 1} {paths[i + 1].label!r} does not start where segment {i} "
                f"{paths[i].label!r} ends (joint {joint + 1} jumps {jump[joint]:.3g} rad)"
            )


#: How joint velocity, acceleration and jerk grow with a uniform time compression k:
#: exactly k, k^2, k^3 for the continuous trajectory.
_TIME_SCALING_EXPONENTS = np.array([1.0, 2.0, 3.0])
#: Range of the exponents re-estimated from the command stream, whose jerk (a third
#: difference over 3 ms) grows more slowly than k^3 when jerk phases last only a few
#: control periods.
_EXPONENT_RANGE = (0.5, 3.0)
#: A measured law that would need slowing by more than 1 / this is not near its limits
#: but broken somewhere (a law with a jump in it would be stretched without end):
#: :func:`_tightened` refuses it.
_SMALLEST_COMPRESSION = 0.25
#: Smallest |log k| from which an exponent is re-estimated (below it, noise).
_EXPONENT_MIN_LOG_STEP = 1e-3


def _compression(ratios: np.ndarray, exponents: np.ndarray = _TIME_SCALING_EXPONENTS) -> float:
    """Uniform time compression ``k`` that brings peak ratios ``(r_v, r_a, r_j)`` to 1
    when they grow like ``k ** exponents``: ``min_i r_i ** (-1 / e_i)`` (inf when
    nothing moves)."""
    r = np.maximum(ratios, np.finfo(float).tiny)
    return float(np.min(r ** (-1.0 / exponents)))


def _segment_commands(spline: CubicSpline, law: TimeLaw, dt: float) -> np.ndarray:
    """The segment's own position commands every ``dt`` from its start to its end (K, n)."""
    n = round(law.duration / dt)
    return spline(law.positions(np.arange(n + 1) * dt))


def _tightened(
    spline: CubicSpline, rates: LawSpec, target: JointLimits,
    planner: _TimeLawPlanner, config: TimeScalingConfig,
) -> LawSpec:
    """Compress ``rates`` until the segment's command stream meets ``target``."""
    rate_hz = 1.0 / config.control_period_s
    best = rates  # the chain-rule bound holds everywhere, so its stream meets the target too
    exponents = _TIME_SCALING_EXPONENTS.copy()
    previous: tuple[np.ndarray, float] | None = None  # (ratios, k applied after them)
    for _ in range(config.tighten_passes):
        law = planner.plan(rates)
        ratios = peak_ratios(_segment_commands(spline, law, config.control_period_s), target, rate_hz)
        if previous is not None and abs(math.log(previous[1])) > _EXPONENT_MIN_LOG_STEP:
            # Secant step in log space: how each ratio actually grew with the last k.
            with np.errstate(divide="ignore", invalid="ignore"):
                measured = np.log(ratios / previous[0]) / math.log(previous[1])
            exponents = np.where(np.isfinite(measured), np.clip(measured, *_EXPONENT_RANGE), exponents)
        k = _compression(ratios, exponents)
        if not np.isfinite(k):
            break
        if k < _SMALLEST_COMPRESSION:
            raise PlanningError(f"time scaling: a time law measured {np.max(ratios):.3g} x its limits at 1 kHz; "
                                f"refused rather than slowed {1.0 / k:.3g} times")
        if np.all(ratios <= 1.0):  # measured within the target: the fastest such rates so far
            best = rates
            if k - 1.0 <= config.tighten_tolerance:
                break
        rates = rates.compressed(k).capped()
        previous = (ratios, k)
    return best


def _plan_segment(
    path: JointPath, target: JointLimits, planner: _TimeLawPlanner, config: TimeScalingConfig
) -> _SegmentPlan:
    if np.max(np.abs(path.q - path.q[0])) <= config.still_tolerance_rad:
        return _SegmentPlan(path, joint_spline(path), PathRateLimits(*_PATH_RATE_CAP), still=True)
    fastest: tuple[float, _SegmentPlan] | None = None
    for parameterisation in config.parameterisations:
        spline = joint_spline(path, parameterisation, target.dq_max)
        bounds = derivative_bounds(spline)
        single = path_rate_limits(bounds, target.dq_max, target.ddq_max, target.dddq_max, config.bound_grid).capped()
        rates = _tightened(spline, single, target, planner, config) if config.tighten else single
        options = [(_law_duration(rates, planner), rates)]  # the single law always exists
        for candidate in _optional_laws(path, spline, single, options[0][0], target, config):
            try:
                rates = _tightened(spline, candidate, target, planner, config) if config.tighten else candidate
                options.append((_law_duration(rates, planner), rates))
            except PlanningError:
                continue  # an option: the single law remains
        duration, rates = min(options, key=lambda option: option[0])
        if fastest is None or duration < fastest[0]:
            fastest = (duration, _SegmentPlan(path, spline, rates, still=False))
    assert fastest is not None, "TimeScalingConfig checks that parameterisations is not empty"
    return fastest[1]


def _optional_laws(path: JointPath, spline: CubicSpline, single: PathRateLimits, single_s: float,
                   target: JointLimits, config: TimeScalingConfig) -> list[PiecewiseRates | FixedLaw]:
    """The laws the config asks for beside the single one (``single_s``: its duration),
    those that are worth planning and could be."""
    laws: list[PiecewiseRates | FixedLaw] = []
    if config.piecewise_velocity:
        piecewise = piecewise_rates(spline, single, target.dq_max, target.ddq_max, target.dddq_max,
                                    config.bound_grid)
        laws += [] if piecewise is None else [piecewise]
    if config.topp_law and single_s > TOPP_GAIN_FACTOR * _joint_travel_bound(path, target):
        try:
            laws.append(topp_law(spline, target.dq_max, target.ddq_max, target.dddq_max, config.topp_gridpoints,
                                 config.topp_jerk_share))
        except PlanningError:
            pass  # toppra failed: the single law remains
    return laws


def _joint_travel_bound(path: JointPath, target: JointLimits) -> float:
    """A lower bound (s) of any rest-to-rest law along ``path``: the slowest joint's
    time-optimal move over its net travel alone, under the velocity and acceleration
    limits (bang-coast-bang)."""
    return float(np.max(bang_coast_bang_duration(np.abs(path.q[-1] - path.q[0]), target.dq_max, target.ddq_max)))


def _law_duration(rates: LawSpec, planner: _TimeLawPlanner) -> float:
    """Duration (s) of the time law under ``rates``: closed form for one set of rates."""
    if isinstance(rates, (PiecewiseRates, FixedLaw)):
        return planner.plan(rates).duration
    return float(rest_to_rest_duration(rates.velocity, rates.acceleration, rates.jerk))


def _assemble(plans: Sequence[_SegmentPlan], planner: _TimeLawPlanner, config: TimeScalingConfig) -> Trajectory:
    segments = []
    steps = 0  # whole control periods so far: start times carry no rounding drift
    for i, plan in enumerate(plans):
        law = TimeLaw.still() if plan.still else planner.plan(plan.rates)
        n = round(law.duration / config.control_period_s)
        law = replace(law, duration=n * config.control_period_s)
        segments.append(
            TimedSegment(steps * config.control_period_s, law.duration, plan.path, plan.spline, law, plan.rates)
        )
        steps += n
        if not plan.still and i < len(plans) - 1:
            steps += config.join_dwell_periods
    return Trajectory(segments)


def time_scale(
    paths: Sequence[JointPath],
    limits: JointLimits = PANDA_LIMITS,
    config: TimeScalingConfig = TimeScalingConfig(),
) -> Trajectory:
    """Time-scale consecutive joint paths without leaving them.

    Parameters
    ----------
    paths : sequence of JointPath
        Consecutive segments; each starts where the previous one ends (within
        ``config.join_tolerance_rad``).
    limits : JointLimits
        The robot's limits; the dynamic ones are scaled by ``config.speed_factor``.
    config : TimeScalingConfig

    Returns
    -------
    Trajectory
        Verified at ``1 / config.control_period_s`` (finite differences of the
        position commands) against the speed-scaled limits.

    Raises
    ------
    TrajectoryLimitError
        If a segment still breaks a limit after ``config.max_retries`` slow-downs, or
        its path leaves the joint position range (time scaling cannot fix that).
    PlanningError
        For paths that do not join, or joint counts that do not match the limits.
    """
    _check_paths(paths, limits, config)
    f = config.speed_factor
    allowed = limits.scaled(f, f, f)
    m = config.safety_margin
    target = allowed.scaled(m, m, m)
    planner = _TimeLawPlanner(config.control_period_s)
    plans = [_plan_segment(p, target, planner, config) for p in paths]
    rate_hz = 1.0 / config.control_period_s
    for attempt in range(config.max_retries + 1):
        traj = _assemble(plans, planner, config)
        report = check_trajectory(traj, allowed, rate_hz=rate_hz)
        if not report.position_limit_ok:
            raise TrajectoryLimitError(f"time scaling: the path leaves the joint range: {report.worst}")
        ratios = report.segment_ratios  # (N, 3): velocity, acceleration, jerk
        bad = np.flatnonzero(np.any(ratios > 1.0, axis=1))
        if len(bad) == 0:
            return traj
        if attempt == config.max_retries:
            break
        for i in bad:
            k = config.retry_time_factor * min(1.0, _compression(ratios[i]))
            plans[i] = replace(plans[i], rates=plans[i].rates.compressed(k))
    raise TrajectoryLimitError(
        f"time scaling: still over the limits after {config.max_retries} slow-downs: {report.worst}"
    )
