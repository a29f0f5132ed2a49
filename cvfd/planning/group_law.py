"""One time law over several segments: where it is capped, and each segment's window of it.

Where the time scaler (:mod:`cvfd.planning.timescale`) passes joins without stopping
(:mod:`cvfd.planning.blend`), it plans one TOPP-RA law along the curve through the
segments' waypoints. A corner rounded close bends between TOPP-RA's gridpoints, so the
law's commands at the control rate are measured (:func:`segment_commands`) and, where they
exceed a limit, the path speed is capped there (:func:`measured_cap`) and the law planned
again. The law is then cut into one window per segment (:func:`pieces`), each with its part
of the curve, so that the trajectory keeps one segment per path.

Units: ``s`` the curve's parameter (unitless, [0, 1]), time in seconds, path speed 1/s;
joint limits rad/s, rad/s^2, rad/s^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from cvfd.planning.blend import piece_spline
from cvfd.planning.limits import JointLimits
from cvfd.planning.path import JointPath
from cvfd.planning.time_law import TimeLaw
from cvfd.planning.topp_law import NO_CAP
from cvfd.planning.trajectory import TimedSegment


def segment_commands(spline: CubicSpline, law: TimeLaw, dt: float) -> np.ndarray:
    """The segment's own position commands every ``dt`` from its start to its end (K, n)."""
    n = round(law.duration / dt)
    return spline(law.positions(np.arange(n + 1) * dt))


@dataclass(frozen=True)
class GroupPlan:
    """Consecutive segments whose joins are passed without stopping: one curve through
    all their waypoints, one time law along it (:mod:`cvfd.planning.blend`)."""

    paths: tuple[JointPath, ...]
    spline: CubicSpline
    #: (P + 1,) where each path starts on the curve's parameter, and the last ends.
    bounds: np.ndarray
    rates: TimeLaw
    #: The same segments planned each on its own (rest to rest), and how long they take
    #: together with the stops between them (s): what the group must beat.
    alone: tuple = ()
    alone_s: float = float("inf")
    still: bool = False


#: TOPP-RA runs of a law at most (a group's or a segment's): the first, then again under
#: the speed caps where its 1 kHz commands exceeded a limit (near rounded corners,
#: between gridpoints).
CAP_PASSES = 5
#: A cap is set this much below the speed that was measured too fast.
_CAP_MARGIN = 0.99
#: A cap covers the path from this many commands before an excess to as many after it
#: (the stencils of the 1 kHz differences reach 3 commands). These three were chosen
#: against 0.97, 4 commands and 3 passes on 176 tasks (safety margin 0.95, only the
#: first and the last capped law kept then): harvests 1.057x instead of 1.066x their
#: whole-path bound at p95, the worst 1.077x instead of 1.215x.
_CAP_SPREAD = 2
#: Fine grid of the speed cap along the curve's parameter.
_CAP_GRID = 2001


def measured_cap(
    spline: CubicSpline,
    law: TimeLaw,
    target: JointLimits,
    dt: float,
    cap: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Path-speed caps (``s``, ``cap`` on a fine grid) lowered wherever the law's
    commands every ``dt`` exceed ``target`` (the speed there times the root of the excess
    that scales like it: 1, 1/2, 1/3 for velocity, acceleration, jerk), over the few
    commands around; None when nothing exceeds."""
    q = segment_commands(spline, law, dt)
    ratios = np.zeros(len(q))  # per command: the worst excess of a stencil touching it
    for order, (limit, root) in enumerate(((target.dq_max, 1.0), (target.ddq_max, 2.0), (target.dddq_max, 3.0)), 1):
        r = np.max(np.abs(np.diff(q, order, axis=0)) / (limit * dt**order), axis=1) ** (1.0 / root)
        for shift in range(order + 1):  # every command the stencil touches
            ratios[shift : shift + len(r)] = np.maximum(ratios[shift : shift + len(r)], r)
    over = np.flatnonzero(ratios > 1.0)
    if len(over) == 0:
        return None
    s_grid, cap_grid = cap if cap is not None else (np.linspace(0.0, 1.0, _CAP_GRID), np.full(_CAP_GRID, NO_CAP))
    cap_grid = cap_grid.copy()
    times = np.arange(len(q)) * dt
    s_now, sd_now = law.evaluate(times)[:2]
    for k in over.tolist():
        lo, hi = max(k - _CAP_SPREAD, 0), min(k + _CAP_SPREAD, len(q) - 1)
        inside = (s_grid >= s_now[lo]) & (s_grid <= s_now[hi])
        inside[np.clip(np.searchsorted(s_grid, s_now[k]), 0, len(s_grid) - 1)] = True
        cap_grid[inside] = np.minimum(cap_grid[inside], _CAP_MARGIN * sd_now[k] / ratios[k])
    return s_grid, np.where(np.isfinite(cap_grid), cap_grid, NO_CAP)


#: Bisection steps of :func:`times_at` (the law's duration / 2**60: far below a nanosecond).
_BISECTION_STEPS = 60


def times_at(law: TimeLaw, s: np.ndarray) -> np.ndarray:
    """The first times (K,) at which the non-decreasing law reaches ``s`` (K,)."""
    lo, hi = np.zeros(len(s)), np.full(len(s), law.duration)
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        below = law.positions(mid) < s
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return hi


def pieces(plan: GroupPlan, law: TimeLaw, start_time: float) -> list[TimedSegment]:
    """The group's segments, each with its part of the curve and its window of the law."""
    cuts = np.r_[0.0, times_at(law, plan.bounds[1:-1]), law.duration]
    s_cut = np.r_[0.0, law.positions(cuts[1:-1]), 1.0]
    knot = np.r_[0, np.cumsum([len(p.s) - 1 for p in plan.paths])]
    out = []
    for i, path in enumerate(plan.paths):
        window = law.window(cuts[i], cuts[i + 1], s_cut[i], s_cut[i + 1])
        spline = piece_spline(plan.spline, int(knot[i]), int(knot[i + 1]), s_cut[i], s_cut[i + 1])
        out.append(TimedSegment(start_time + cuts[i], cuts[i + 1] - cuts[i], path, spline, window, window))
    return out
