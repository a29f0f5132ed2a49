"""How far cvfd's executed motion is from time-optimal on the same paths (TOPP-RA).

Reports ``cvfd duration / optimal duration``. The optimum (``toppra``, no code shared with the planner) is the
time-optimal rest-to-rest parameterisation of each executed segment's own curve (its spline, :data:`SPLINE_BC`),
summed over the motion (:func:`motion_optimal_duration`), under velocity and acceleration limits only (a lower
bound: the ratio is >= 1 up to discretisation), speed-scaled but without cvfd's safety margin: pass the
``speed_factor`` the motion was planned with. cvfd's dwells and rounding to control periods are in the ratio; a
coarse :attr:`OptimalConfig.gridpoints` flatters cvfd, never the reverse. Raises :class:`PlanningError` when
toppra fails on a segment or nothing moves.

Typical use::

    motion = plan_motion(model, Q_READY, plan, time_scaling=TimeScalingConfig(speed_factor=f))
    ratio = optimality_ratio(motion.trajectory, model.limits, speed_factor=f)

Design notes: docs/design/time-optimal-bound.md
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
from toppra.exceptions import ToppraError

from cvfd.errors import PlanningError
from cvfd.planning.blend import composite_spline
from cvfd.planning.limits import JointLimits
from cvfd.planning.path import JointPath
from cvfd.planning.path_rates import bang_coast_bang_duration
from cvfd.planning.trajectory import TimedSegment, Trajectory, joint_derivatives

#: Spline end conditions of the geometric curve: those of
#: :func:`cvfd.planning.timescale.joint_spline`, so both follow the same ``q(s)``.
SPLINE_BC = "not-a-knot"
#: Uniform grid size along each path (see the module's notes on discretisation).
DEFAULT_GRIDPOINTS = 1000
#: A path whose joints all stay within this of their first waypoint (rad) does not move:
#: duration 0 (the default "no motion" tolerance of :class:`TimeScalingConfig`).
STILL_TOLERANCE_RAD = 1e-9
#: toppra's LP solver (pure Cython, no external dependency; the one toppra picks itself
#: when nothing else is installed).
_SOLVER = "seidel"
_PARAMETRIZER = "ParametrizeConstAccel"


@dataclass(frozen=True)
class OptimalConfig:
    """Options of the time-optimal reference.

    Attributes
    ----------
    gridpoints : int, default :data:`DEFAULT_GRIDPOINTS` (1000)
        Number of uniformly spaced path parameters in [0, 1] at which TOPP-RA enforces
        the limits, per segment (>= 2). More is closer to the continuous optimum
        (from above) and slower (about 15 ms per segment at 1000).
    """

    gridpoints: int = DEFAULT_GRIDPOINTS

    def __post_init__(self) -> None:
        if int(self.gridpoints) != self.gridpoints or self.gridpoints < 2:
            raise ValueError(f"optimal: gridpoints must be an integer >= 2, got {self.gridpoints}")


def time_optimal_duration(
    path: JointPath, limits: JointLimits, gridpoints: int | None = None, knots: np.ndarray | None = None
) -> float:
    """Time-optimal rest-to-rest duration (s) along ``path`` under ``limits``.

    Parameters
    ----------
    path : JointPath
        The geometric path; its curve is the not-a-knot cubic spline through
        ``(knots, path.q)``, as cvfd executes it.
    limits : JointLimits
        Used as given: ``|dq| <= limits.dq_max`` and ``|ddq| <= limits.ddq_max`` per
        joint (scale them first for a speed factor; jerk and positions are ignored).
    gridpoints : int, optional
        Uniform grid size (>= 2); default :data:`DEFAULT_GRIDPOINTS`.
    knots : ndarray (M,), optional
        The spline's parameter at the waypoints: the executed segment's
        (``TimedSegment.spline.x``); default ``path.s``.

    Returns
    -------
    float
        Seconds; 0.0 for a path whose joints stay within :data:`STILL_TOLERANCE_RAD`.

    Raises
    ------
    PlanningError
        toppra found no parameterisation (or failed numerically), or the path's joint
        count does not match the limits; the message names the path's label.
    ValueError
        ``gridpoints`` < 2.
    """
    n_grid = DEFAULT_GRIDPOINTS if gridpoints is None else OptimalConfig(gridpoints).gridpoints
    name = path.label or "(unlabelled)"
    q = path.q
    n = q.shape[1]
    if len(limits.dq_max) != n or len(limits.ddq_max) != n:
        raise PlanningError(f"time-optimal reference: path {name!r} has {n} joints, the limits {len(limits.dq_max)}")
    offset = q - q[0]
    if np.max(np.abs(offset)) <= STILL_TOLERANCE_RAD:
        return 0.0
    v = np.asarray(limits.dq_max, dtype=float)
    a = np.asarray(limits.ddq_max, dtype=float)
    # Normalised units (see the module's notes): travel D -> 1, time T0 -> 1.
    travel = np.abs(np.diff(q, axis=0)).sum(axis=0)  # (n,) rad, per joint
    d_scale = float(travel.max())
    t_scale = float(bang_coast_bang_duration(travel, v, a).max())
    u = np.asarray(path.s if knots is None else knots, dtype=float)
    u = (u - u[0]) / (u[-1] - u[0])  # the grid below spans [0, 1]
    curve = toppra.SplineInterpolator(u, offset / d_scale, bc_type=SPLINE_BC)
    constraints = [
        toppra.constraint.JointVelocityConstraint(v * t_scale / d_scale),
        toppra.constraint.JointAccelerationConstraint(a * t_scale**2 / d_scale),
    ]
    try:
        instance = toppra.algorithm.TOPPRA(
            constraints,
            curve,
            gridpoints=np.linspace(0.0, 1.0, n_grid),
            solver_wrapper=_SOLVER,
            parametrizer=_PARAMETRIZER,
        )
        result = instance.compute_trajectory(0.0, 0.0)  # rest to rest
    except (ToppraError, ValueError, ArithmeticError, AssertionError) as e:
        raise PlanningError(f"time-optimal reference: toppra failed on path {name!r}: {e}") from e
    if result is None:
        code = instance.problem_data.return_code
        raise PlanningError(f"time-optimal reference: toppra found no parameterisation of path {name!r} ({code})")
    duration = float(result.duration) * t_scale
    if not math.isfinite(duration) or duration <= 0.0:
        raise PlanningError(f"time-optimal reference: toppra returned duration {duration} for path {name!r}")
    return duration


def _reference_limits(limits: JointLimits, speed_factor: float) -> JointLimits:
    """The limits cvfd's trajectory is verified against at ``speed_factor``: the
    robot's, scaled by it, without :class:`TimeScalingConfig`'s safety margin."""
    return limits.scaled(speed_factor, speed_factor, speed_factor)


def segment_optimal_durations(
    trajectory: Trajectory, limits: JointLimits, speed_factor: float = 1.0, config: OptimalConfig = OptimalConfig()
) -> list[float]:
    """Time-optimal rest-to-rest duration (s) of each of the trajectory's segments' paths,
    in order, under ``limits`` scaled by ``speed_factor`` (no safety margin)."""
    reference = _reference_limits(limits, speed_factor)
    return [time_optimal_duration(seg.path, reference, config.gridpoints, seg.spline.x) for seg in trajectory.segments]


def motion_optimal_duration(
    trajectory: Trajectory, limits: JointLimits, speed_factor: float = 1.0, config: OptimalConfig = OptimalConfig()
) -> float:
    """Sum of the segments' time-optimal rest-to-rest durations (s): the fastest the
    trajectory's paths can be run under the velocity and acceleration limits when, as
    cvfd executes them, every segment starts and ends at rest.

    ``limits`` are the robot's (e.g. :data:`~cvfd.planning.limits.PANDA_LIMITS`) and
    ``speed_factor`` the one the trajectory was planned with
    (:attr:`TimeScalingConfig.speed_factor`): the reference uses ``limits`` scaled by it,
    without the safety margin.
    """
    return float(sum(segment_optimal_durations(trajectory, limits, speed_factor, config)))


def optimality_ratio(
    trajectory: Trajectory, limits: JointLimits, speed_factor: float = 1.0, config: OptimalConfig = OptimalConfig()
) -> float:
    """``trajectory.duration / motion_optimal_duration(trajectory, ...)``: how much longer
    cvfd's motion takes than the time-optimal (velocity and acceleration limited) motion
    on the same paths, with the same stops; >= 1 up to discretisation. Arguments as for
    :func:`motion_optimal_duration`.

    Raises
    ------
    PlanningError
        toppra failed on a segment, or nothing in the trajectory moves (no ratio).
    """
    optimum = motion_optimal_duration(trajectory, limits, speed_factor, config)
    if optimum <= 0.0:
        raise PlanningError("time-optimal reference: the trajectory does not move; no optimality ratio")
    return float(trajectory.duration / optimum)


def stop_to_stop_runs(trajectory: Trajectory) -> list[list[int]]:
    """Indices of the trajectory's segments, grouped into runs between stops: a segment
    joins the one before when the arm passes their join moving (joint speed above
    :data:`MOVING_RAD_S` at the end of the one before)."""
    runs: list[list[int]] = []
    for i, seg in enumerate(trajectory.segments):
        before = trajectory.segments[i - 1] if i else None
        if before is not None and _end_speed(before) > MOVING_RAD_S:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


#: A joint speed (rad/s, norm over the joints) above which the arm is moving, not at rest.
MOVING_RAD_S = 1e-6


def _end_speed(seg: TimedSegment) -> float:
    """The joint speed (rad/s, norm) at the end of a timed segment."""
    s, sd, sdd, sddd = seg.time_law.evaluate(np.array([seg.duration]))
    return float(np.linalg.norm(joint_derivatives(seg.spline, s, sd, sdd, sddd, 1)[1]))


def whole_path_optimal_duration(
    trajectory: Trajectory, limits: JointLimits, speed_factor: float = 1.0, config: OptimalConfig = OptimalConfig()
) -> float:
    """Sum over the trajectory's runs between stops (:func:`stop_to_stop_runs`) of the
    time-optimal rest-to-rest duration (s) along each run's whole curve (the curve
    through all its waypoints that cvfd executes, :func:`cvfd.planning.blend.composite_spline`;
    ``config.gridpoints`` per segment): the fastest the same path can be run with stops
    only where the task stops. ``limits`` and ``speed_factor`` as for
    :func:`motion_optimal_duration`."""
    reference = _reference_limits(limits, speed_factor)
    total = 0.0
    for run in stop_to_stop_runs(trajectory):
        paths = [trajectory.segments[i].path for i in run]
        if len(paths) == 1:
            seg = trajectory.segments[run[0]]
            total += time_optimal_duration(seg.path, reference, config.gridpoints, seg.spline.x)
            continue
        spline, _ = composite_spline(paths, reference.dq_max)
        whole = JointPath(
            spline.x,
            np.asarray(spline(spline.x)),
            paths[0].T_base_start,
            paths[-1].T_base_end,
            " + ".join(p.label for p in paths),
            on_screw=False,
        )
        total += time_optimal_duration(whole, reference, config.gridpoints * len(paths), spline.x)
    return total


__all__ = [
    "DEFAULT_GRIDPOINTS",
    "OptimalConfig",
    "SPLINE_BC",
    "STILL_TOLERANCE_RAD",
    "motion_optimal_duration",
    "optimality_ratio",
    "segment_optimal_durations",
    "stop_to_stop_runs",
    "time_optimal_duration",
    "whole_path_optimal_duration",
]
