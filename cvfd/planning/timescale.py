"""Time scaling of geometric joint paths along their path parameter (ruckig, 1 DoF).

Each :class:`JointPath` becomes a C2 joint curve ``q(s)`` (a cubic spline through its waypoints) and only the time
law ``s(t)`` is planned, so the TCP stays on each segment's screw; path-rate limits come from the joint limits
(:class:`PathRateLimits`, :func:`path_rate_limits`). With ``config.tighten`` (default) the 1 kHz commands meet the
limits with the safety margin (the continuous-time jerk may exceed it in jerk phases shorter than a few control
periods); ``tighten=False`` keeps the continuous-time guarantee. Segments run rest to rest (every join is a stop,
``config.join_dwell_periods`` between them), each a whole number of control periods. Raises
:class:`PlanningError` or :class:`TrajectoryLimitError` when no trajectory meets the limits.

Typical use::

    traj = time_scale(paths, PANDA_LIMITS, TimeScalingConfig(speed_factor=0.5))
    times, q, dq, ddq = traj.sample_uniform()           # (K,), (K, 7) x 3

Design notes: docs/design/time-scaling.md
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from ruckig import InputParameter, Ruckig, RuckigError
from ruckig import Trajectory as RuckigTrajectory
from scipy.interpolate import CubicSpline

from cvfd.errors import PlanningError, TrajectoryLimitError
from cvfd.planning.blend import composite_spline
from cvfd.planning.group_law import CAP_PASSES, GroupPlan, measured_cap, pieces, segment_commands
from cvfd.planning.check import check_trajectory, peak_ratios
from cvfd.planning.limits import PANDA_LIMITS, JointLimits
from cvfd.planning.path import JointPath, arc_length
from cvfd.planning.path_rates import PATH_RATE_CAP as _PATH_RATE_CAP
from cvfd.planning.path_rates import (
    PathRateLimits,
    bang_coast_bang_duration,
    derivative_bounds,
    path_rate_limits,
    rest_to_rest_duration,
)
from cvfd.planning.time_law import RUCKIG_OK, TIME_ROUNDING, TimeLaw
from cvfd.planning.time_scaling_config import PARAMETERISATIONS, TimeScalingConfig
from cvfd.planning.topp_law import topp_law
from cvfd.planning.trajectory import LawSpec, TimedSegment, Trajectory

#: Spline end conditions: not-a-knot reproduces a cubic path exactly and needs no
#: made-up end derivatives.
_SPLINE_BC = "not-a-knot"
#: The TOPP-RA law is planned only where the single law takes longer than this times
#: the slowest joint's own rest-to-rest time (a lower bound of any law): on a straight
#: joint line the single law is within 3 % of it, and TOPP-RA could gain nothing.
TOPP_GAIN_FACTOR = 1.03
# --------------------------------------------------------------------------- curves


def spline_knots(path: JointPath, parameterisation: str = "path", dq_max: np.ndarray | None = None) -> np.ndarray:
    """Parameter values (M,) of the path's M waypoints, from ``path.s[0]`` to ``path.s[-1]``.

    ``"path"``: ``path.s``, the ScLERP parameter. ``"arc_length"``: the cumulative
    length of the waypoint polygon, each joint's step divided by its velocity limit
    ``dq_max`` (n,) rad/s (Euclidean norm over the joints), plus
    :data:`~cvfd.planning.path.ARC_LENGTH_BLEND` of ``path.s`` (:func:`~cvfd.planning.path.arc_length`); ``path.s`` where the joints do not move."""
    s = np.asarray(path.s, dtype=float)
    if parameterisation == "path":
        return s
    if parameterisation != "arc_length":
        raise PlanningError(f"time scaling: unknown parameterisation {parameterisation!r}; known: {PARAMETERISATIONS}")
    return arc_length(path, dq_max)[0]  # s spans [0, 1]


def joint_spline(path: JointPath, parameterisation: str = "path", dq_max: np.ndarray | None = None) -> CubicSpline:
    """C2 curve ``q(u)`` through the path's waypoints: knots ``u`` (M,) from
    :func:`spline_knots`, ``q`` (M, n)."""
    return CubicSpline(spline_knots(path, parameterisation, dq_max), path.q, axis=0, bc_type=_SPLINE_BC)


# --------------------------------------------------------------------------- time law planner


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
        """Time-optimal law under ``rates`` (a given :class:`TimeLaw` as it is), then
        slowed uniformly to the next whole number of control periods (at least one).

        Uniform slowing ``s(c tau)``, ``c <= 1``, lowers every derivative, so the
        rates still hold. (ruckig's own discrete durations re-solve the profile for
        the rounded time, which fails numerically for very short, stiff laws.)
        """
        if isinstance(rates, TimeLaw):
            return self._rounded(rates)
        self._inp.max_velocity = [rates.velocity]
        self._inp.max_acceleration = [rates.acceleration]
        self._inp.max_jerk = [rates.jerk]
        try:
            result = self._otg.calculate(self._inp, self._out)
        except RuckigError as e:
            raise PlanningError(f"time scaling: ruckig failed for path rates {rates}: {e}") from e
        if result not in RUCKIG_OK:
            raise PlanningError(f"time scaling: ruckig failed ({result}) for path rates {rates}")
        return self._rounded(TimeLaw.from_ruckig(self._out))

    def _rounded(self, law: TimeLaw) -> TimeLaw:
        periods = max(1, math.ceil(law.duration / self._period - TIME_ROUNDING))
        return law.slowed(law.duration / (periods * self._period), periods * self._period)


# --------------------------------------------------------------------------- trajectory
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


def _tightened(
    spline: CubicSpline,
    rates: LawSpec,
    target: JointLimits,
    planner: _TimeLawPlanner,
    config: TimeScalingConfig,
) -> LawSpec:
    """Compress ``rates`` until the segment's command stream meets ``target``. Path
    rates from the chain-rule bound meet it as they are; a given law (a TOPP-RA one)
    that no pass brings within it raises PlanningError."""
    rate_hz = 1.0 / config.control_period_s
    # The chain-rule bound holds everywhere, so its stream meets the target too.
    best: LawSpec | None = None if isinstance(rates, TimeLaw) else rates
    exponents = _TIME_SCALING_EXPONENTS.copy()
    previous: tuple[np.ndarray, float] | None = None  # (ratios, k applied after them)
    for _ in range(config.tighten_passes):
        law = planner.plan(rates)
        ratios = peak_ratios(segment_commands(spline, law, config.control_period_s), target, rate_hz)
        if previous is not None and abs(math.log(previous[1])) > _EXPONENT_MIN_LOG_STEP:
            # Secant step in log space: how each ratio actually grew with the last k.
            with np.errstate(divide="ignore", invalid="ignore"):
                measured = np.log(ratios / previous[0]) / math.log(previous[1])
            exponents = np.where(np.isfinite(measured), np.clip(measured, *_EXPONENT_RANGE), exponents)
        k = _compression(ratios, exponents)
        if not np.isfinite(k):
            break
        if k < _SMALLEST_COMPRESSION:
            raise PlanningError(
                f"time scaling: a time law measured {np.max(ratios):.3g} x its limits at 1 kHz; "
                f"refused rather than slowed {1.0 / k:.3g} times"
            )
        if np.all(ratios <= 1.0):  # measured within the target: the fastest such rates so far
            best = rates
            if k - 1.0 <= config.tighten_tolerance:
                break
        else:
            # At least one control period longer: a smaller step rounds to the same law.
            k = min(k, law.duration / (law.duration + config.control_period_s))
        rates = rates.compressed(k).capped()
        previous = (ratios, k)
    if best is None:
        raise PlanningError(
            f"time scaling: a time law still over its limits after {config.tighten_passes} compressions"
        )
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
        optional = _optional_laws(path, spline, single, options[0][0], target, planner, config)
        options += _tightened_options(spline, optional, target, planner, config)
        duration, rates = min(options, key=lambda option: option[0])
        if fastest is None or duration < fastest[0]:
            fastest = (duration, _SegmentPlan(path, spline, rates, still=False))
    assert fastest is not None, "TimeScalingConfig checks that parameterisations is not empty"
    return fastest[1]


def _optional_laws(
    path: JointPath,
    spline: CubicSpline,
    single: PathRateLimits,
    single_s: float,
    target: JointLimits,
    planner: _TimeLawPlanner,
    config: TimeScalingConfig,
) -> list[TimeLaw]:
    """The laws the config asks for beside the single one (``single_s``: its duration),
    those that are worth planning and could be."""
    laws: list[TimeLaw] = []
    if config.topp_law and single_s > TOPP_GAIN_FACTOR * _joint_travel_bound(path, target):
        try:
            laws += topp_laws(spline, target, config, config.topp_gridpoints, False, planner)
        except PlanningError:
            pass  # toppra failed: the single law remains
    return laws


def topp_laws(
    spline: CubicSpline,
    target: JointLimits,
    config: TimeScalingConfig,
    gridpoints: int,
    knots: bool,
    planner: _TimeLawPlanner | None = None,
) -> list[TimeLaw]:
    """The TOPP-RA law along ``spline`` (:func:`cvfd.planning.topp_law.topp_law`) and,
    while its commands at the control rate exceed ``target`` (between gridpoints, or
    through the chain rule's jerk terms), the law planned again under path-speed caps
    there (:func:`cvfd.planning.group_law.measured_cap`), up to :data:`CAP_PASSES` laws
    in all: a slow-down where the excess is instead of the uniform compression of the
    whole law. All are candidates: the caps do not improve the law monotonically, and
    can cost more than the compression they save. ``planner``: the caller's ruckig
    (default a new one). Raises PlanningError when toppra fails on the first."""
    planner = planner if planner is not None else _TimeLawPlanner(config.control_period_s)
    laws: list[TimeLaw] = []
    cap: tuple[np.ndarray, np.ndarray] | None = None
    for _ in range(CAP_PASSES):
        try:
            law = topp_law(
                spline, target.dq_max, target.ddq_max, target.dddq_max, gridpoints, config.topp_jerk_share,
                knots=knots, speed_cap=cap,
            )  # fmt: skip
        except PlanningError:
            if not laws:
                raise
            break  # the caps made it infeasible: the laws so far remain
        laws.append(law)
        cap = measured_cap(spline, planner.plan(law), target, config.control_period_s, cap)
        if cap is None:
            break
    return laws


def _tightened_options(
    spline: CubicSpline,
    candidates: Sequence[LawSpec],
    target: JointLimits,
    planner: _TimeLawPlanner,
    config: TimeScalingConfig,
) -> list[tuple[float, LawSpec]]:
    """Each candidate tightened to its 1 kHz commands (``config.tighten``), with its
    duration (s); a candidate the tightening cannot bring within ``target`` is left out."""
    options: list[tuple[float, LawSpec]] = []
    for candidate in candidates:
        try:
            rates = _tightened(spline, candidate, target, planner, config) if config.tighten else candidate
        except PlanningError:
            continue
        options.append((_law_duration(rates, planner), rates))
    return options


def _joint_travel_bound(path: JointPath, target: JointLimits) -> float:
    """A lower bound (s) of any rest-to-rest law along ``path``: the slowest joint's
    time-optimal move over its net travel alone, under the velocity and acceleration
    limits (bang-coast-bang)."""
    return float(np.max(bang_coast_bang_duration(np.abs(path.q[-1] - path.q[0]), target.dq_max, target.ddq_max)))


def _law_duration(rates: LawSpec, planner: _TimeLawPlanner) -> float:
    """Duration (s) of the time law under ``rates``: closed form for one set of rates."""
    if isinstance(rates, TimeLaw):
        return planner.plan(rates).duration
    return float(rest_to_rest_duration(rates.velocity, rates.acceleration, rates.jerk))


def _plan_group(
    paths: Sequence[JointPath], target: JointLimits, planner: _TimeLawPlanner, config: TimeScalingConfig
) -> GroupPlan:
    """The TOPP-RA law over the curve through all of ``paths``' waypoints (its grid holds
    every waypoint: a corner rounded close bends within a few of them), measured and
    compressed like a segment's. Raises PlanningError when toppra fails or no law of it
    meets the limits at the control rate."""
    spline, bounds = composite_spline(paths, target.dq_max)
    laws = topp_laws(spline, target, config, config.topp_gridpoints * len(paths), True, planner)
    options = _tightened_options(spline, laws, target, planner, config)
    if not options:
        raise PlanningError("time scaling: no TOPP-RA law of the group meets the limits at the control rate")
    rates = min(options, key=lambda option: option[0])[1]
    assert isinstance(rates, TimeLaw), "a given law stays a law when tightened"
    return GroupPlan(tuple(paths), spline, bounds, rates)


def _assemble(
    plans: Sequence[_SegmentPlan | GroupPlan], planner: _TimeLawPlanner, config: TimeScalingConfig
) -> Trajectory:
    segments = []
    steps = 0  # whole control periods so far: start times carry no rounding drift
    for i, plan in enumerate(plans):
        law = TimeLaw.still() if plan.still else planner.plan(plan.rates)
        n = round(law.duration / config.control_period_s)
        law = replace(law, duration=n * config.control_period_s)
        if isinstance(plan, GroupPlan):
            segments += pieces(plan, law, steps * config.control_period_s)
        else:
            segments.append(
                TimedSegment(steps * config.control_period_s, law.duration, plan.path, plan.spline, law, plan.rates)
            )
        steps += n
        if not plan.still and i < len(plans) - 1:
            steps += config.join_dwell_periods
    return Trajectory(segments)


def _units(
    paths: Sequence[JointPath],
    passed: Sequence[bool],
    target: JointLimits,
    planner: _TimeLawPlanner,
    config: TimeScalingConfig,
) -> list[_SegmentPlan | GroupPlan]:
    """One plan per run of paths joined by passed joins: a group, where toppra plans it
    and it is faster than each path on its own, rest to rest (a corner rounded close can
    only be passed slowly, and the caps there cost time); else each path on its own."""
    runs: list[list[JointPath]] = [[paths[0]]]
    for path, through in zip(paths[1:], passed):
        if through:
            runs[-1].append(path)
        else:
            runs.append([path])
    plans: list[_SegmentPlan | GroupPlan] = []
    for run in runs:
        alone = [_plan_segment(p, target, planner, config) for p in run]
        if len(run) > 1:
            try:
                group = _plan_group(run, target, planner, config)
            except PlanningError:
                group = None  # stops at its joins, as without blending
            dwells = config.join_dwell_periods * config.control_period_s * sum(not p.still for p in alone[:-1])
            rest_to_rest = sum(0.0 if p.still else _law_duration(p.rates, planner) for p in alone) + dwells
            if group is not None and _law_duration(group.rates, planner) < rest_to_rest:
                plans.append(replace(group, alone=tuple(alone), alone_s=rest_to_rest))
                continue
        plans += alone
    return plans


def time_scale(
    paths: Sequence[JointPath],
    limits: JointLimits = PANDA_LIMITS,
    config: TimeScalingConfig = TimeScalingConfig(),
    passed: Sequence[bool] | None = None,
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
    passed : sequence of bool (len(paths) - 1,), optional
        Joins to pass without stopping (:func:`cvfd.planning.blend.blend_joins` decides
        which may be): the segments on both sides share one curve and one time law.
        None: every join is a stop.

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
    if passed is not None and len(passed) != len(paths) - 1:
        raise PlanningError(f"time scaling: {len(passed)} joins to pass for {len(paths)} paths")
    f = config.speed_factor
    allowed = limits.scaled(f, f, f)
    m = config.safety_margin
    target = allowed.scaled(m, m, m)
    planner = _TimeLawPlanner(config.control_period_s)
    plans = _units(paths, passed if passed is not None else [False] * (len(paths) - 1), target, planner, config)
    rate_hz = 1.0 / config.control_period_s
    for attempt in range(config.max_retries + 1):
        owner = np.repeat(np.arange(len(plans)), [len(p.paths) if isinstance(p, GroupPlan) else 1 for p in plans])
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
        slowed: list[_SegmentPlan | GroupPlan] = []
        for u, plan in enumerate(plans):
            if u not in owner[bad]:
                slowed.append(plan)
                continue
            k = config.retry_time_factor * min(1.0, min(_compression(ratios[i]) for i in bad if owner[i] == u))
            if not isinstance(plan, GroupPlan):
                slowed.append(replace(plan, rates=plan.rates.compressed(k)))
                continue
            group = replace(plan, rates=plan.rates.compressed(k))
            if _law_duration(group.rates, planner) >= group.alone_s:
                slowed += group.alone  # slowed, the group no longer beats its stops: stop there
            else:
                slowed.append(group)
        plans = slowed
    raise TrajectoryLimitError(
        f"time scaling: still over the limits after {config.max_retries} slow-downs: {report.worst}"
    )
