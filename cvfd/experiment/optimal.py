"""How far cvfd's executed motion is from time-optimal on the same paths (TOPP-RA).

cvfd time-scales each :class:`~cvfd.planning.path.JointPath` with a jerk-limited 1-DoF
time law ``s(t)`` (:mod:`cvfd.planning.timescale`), rest to rest: a TOPP-RA law of its
own, smoothed to the jerk limit (:mod:`cvfd.planning.topp_law`), or a ruckig profile
under path rates, whichever is faster. The benchmark compares that with the
*time-optimal* rest-to-rest parameterisation of the very same paths, computed by the
``toppra`` package (TOPP-RA: reachability analysis over a grid of path parameters), and
reports the ratio ``cvfd duration / optimal duration``. The reference is computed
here, on its own finer grid and against the limits without cvfd's margin, and shares
no code with the planner's law: a yardstick should not move with what it measures.

What is compared, so that the ratio is fair:

* **The same curve.** The optimum follows the cubic spline through the path's
  waypoints with not-a-knot end conditions (:data:`SPLINE_BC`) at the executed
  segment's knots (``TimedSegment.spline.x``: the ScLERP parameter or the joints' arc
  length, whichever cvfd's time scaling chose), which is exactly the curve cvfd executes.
* **The same limits, without cvfd's margin.** :func:`~cvfd.planning.timescale.time_scale`
  scales the robot's limits by ``speed_factor`` and then plans to ``safety_margin``
  (0.95) of those; the 1 kHz check verifies the speed-scaled limits *without* the
  margin. The optimum is computed against those speed-scaled limits without the margin
  (the robot's true limits at that speed factor): pass the ``speed_factor`` the motion
  was planned with. The margin is one of the costs the ratio measures.
* **Velocity and acceleration only.** TOPP-RA handles ``|dq| <= dq_max`` and
  ``|ddq| <= ddq_max`` per joint; it has no jerk limit. The optimum is therefore a lower
  bound of any jerk-limited motion on the path, and the ratio is >= 1 up to the
  discretisation of either side.
* **Rest to rest per segment.** cvfd stops at every join between segments; the optimum
  of a motion is the sum of its segments' rest-to-rest optima
  (:func:`motion_optimal_duration`), so the ratio measures the time law, not the choice
  to stop. ``trajectory.duration`` does include cvfd's dwell between segments
  (``join_dwell_periods``, 2 ms each) and its rounding of every segment to whole control
  periods; both are in the ratio (a few ms per motion).

The ratio thus lumps together, on cvfd's side: the jerk limit (the smoothing window of
its TOPP-RA law, a few ms per segment), the 0.95 margin (``1 / sqrt(0.95)`` = 1.026
where acceleration bounds the motion), its coarser grid, and the 1 ms rounding; on a
segment where the path-rate law is kept, rates that are constant over the segment.

Numerics: toppra works with the squared path speed and absolute tolerances, and fails
(or hits its internal speed cap) on paths that move very little per unit of ``s``. Each
path is therefore solved in normalised units: joint angles relative to the start
divided by the largest joint travel ``D``, and time divided by ``T0``, the longest
single-joint bang-coast-bang time over its travel (both exactly undone afterwards:
``q = q0 + D q_n``, ``t = T0 t_n``, limits ``v T0 / D`` and ``a T0^2 / D``). The
constraints are enforced on a uniform grid of :attr:`OptimalConfig.gridpoints` path
parameters (toppra's interpolation scheme, both ends of every stage); the duration
decreases towards the continuous optimum as the grid is refined (1000 points: within
about 0.1 % of 2000 on cvfd's paths; toppra's own automatic grid, 100-200 points, is
0.1-0.5 % long), so a coarse grid flatters cvfd, never the reverse.

Typical use::

    motion = plan_motion(model, Q_READY, plan, time_scaling=TimeScalingConfig(speed_factor=f))
    ratio = optimality_ratio(motion.trajectory, model.limits, speed_factor=f)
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
from cvfd.planning.limits import JointLimits
from cvfd.planning.path import JointPath
from cvfd.planning.path_rates import bang_coast_bang_duration
from cvfd.planning.timescale import Trajectory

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


def time_optimal_duration(path: JointPath, limits: JointLimits, gridpoints: int | None = None,
                          knots: np.ndarray | None = None) -> float:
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
        raise PlanningError(
            f"time-optimal reference: path {name!r} has {n} joints, the limits {len(limits.dq_max)}"
        )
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


__all__ = [
    "DEFAULT_GRIDPOINTS",
    "OptimalConfig",
    "SPLINE_BC",
    "STILL_TOLERANCE_RAD",
    "motion_optimal_duration",
    "optimality_ratio",
    "segment_optimal_durations",
    "time_optimal_duration",
]
