"""A time-scaled joint trajectory: paths with their time laws, back to back.

What :func:`cvfd.planning.timescale.time_scale` returns and what every consumer of a
plan reads (the 1 kHz check, the executor, the HAL's command stream, the bench). Times
are seconds from the start of the first segment; joint arrays are (7,) for one time and
(K, 7) for K times, joint order 1..7, rad, rad/s, rad/s^2 (rad/s^3 for jerk).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from cvfd.errors import PlanningError
from cvfd.planning.limits import CONTROL_PERIOD_S
from cvfd.planning.path import JointPath
from cvfd.planning.path_rates import PathRateLimits
from cvfd.planning.time_law import TIME_ROUNDING, TimeLaw

#: What a segment's time law is planned from: path-rate limits, or the law itself
#: (TOPP-RA's, smoothed).
LawSpec = PathRateLimits | TimeLaw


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
    rates : PathRateLimits or TimeLaw
        The limits the time law was planned under, or the law itself (TOPP-RA's,
        smoothed) before it was rounded to whole control periods.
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
            for k, value in enumerate(joint_derivatives(seg.spline, *seg.time_law.evaluate(tau[which]), order)):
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
        n = math.ceil(self.duration / dt - TIME_ROUNDING)
        return np.minimum(np.arange(n + 1) * dt, self.duration)

    def sample_uniform(self, dt: float = CONTROL_PERIOD_S) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The command stream of a controller at period ``dt``: times (K,), joint
        angles, velocities, accelerations (K, 7) each."""
        times = self.uniform_times(dt)
        q, dq, ddq = self.sample_many(times)
        return times, q, dq, ddq


def joint_derivatives(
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
