"""The time law of one segment: ``s(tau)``, piecewise constant jerk, rest to rest (or a
window of such a law, where a segment is passed through without stopping).

One type for every law the time scaler plans with or produces: ruckig's 1-DoF profile
under path-rate limits (:meth:`TimeLaw.from_ruckig`), the TOPP-RA law
(:func:`cvfd.planning.topp_law.topp_law`), and the law a planned segment carries
(:attr:`cvfd.planning.trajectory.TimedSegment.time_law`). ``s`` runs from 0 to 1 (the
path parameter, unitless); ``tau`` is seconds since the segment started. A law planned
over several segments at once (:mod:`cvfd.planning.blend`) gives each of them its
:meth:`TimeLaw.window`, which starts and ends in motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import Result
from ruckig import Trajectory as RuckigTrajectory

#: ruckig's results that carry a valid trajectory.
RUCKIG_OK = (Result.Working, Result.Finished)
#: Relative slack when counting whole control periods in a duration (float rounding).
TIME_ROUNDING = 1e-9


@dataclass(frozen=True)
class TimeLaw:
    """``s(tau)`` of one segment, piecewise constant jerk, from ``s = 0`` to ``s = 1``:
    from rest to rest, or (``at_rest`` false) a :meth:`window` of such a law, which may
    start and end in motion.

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
    at_rest : bool
        The law starts and ends at rest (default). False for a window: before its start
        and after its end it holds its end states (``s`` 0 and 1, the speed and
        acceleration of the phase there).
    """

    duration: float
    phase_start: np.ndarray
    s0: np.ndarray
    sd0: np.ndarray
    sdd0: np.ndarray
    jerk: np.ndarray
    at_rest: bool = True

    @staticmethod
    def still() -> TimeLaw:
        """The law of a segment without motion: it is over (``s = 1``) at once."""
        one = np.ones(1)
        zero = np.zeros(1)
        return TimeLaw(0.0, zero, one, zero, zero, zero)

    @staticmethod
    def from_ruckig(trajectory: RuckigTrajectory) -> TimeLaw:
        """Phases of ruckig's 1-DoF profile (its brake phases first, if any)."""
        durations, j, a, v, p = ruckig_phases(trajectory)
        starts = np.r_[0.0, np.cumsum(durations)[:-1]]
        return TimeLaw(float(trajectory.duration), starts, np.array(p), np.array(v), np.array(a), np.array(j))

    def slowed(self, c: float, duration: float) -> TimeLaw:
        """The law ``s(c tau)`` (``c < 1`` slower, ``c > 1`` faster), which lasts
        ``duration`` (= the old duration / c, given to keep it a whole number of control
        periods exactly). Every joint velocity, acceleration and jerk along the path
        scales by ``c``, ``c^2``, ``c^3``."""
        return TimeLaw(
            duration,
            self.phase_start / c,
            self.s0.copy(),
            self.sd0 * c,
            self.sdd0 * c**2,
            self.jerk * c**3,
            self.at_rest,
        )

    def window(self, t0: float, t1: float, s_from: float, s_to: float) -> TimeLaw:
        """The part of this law from ``t0`` to ``t1`` (s, ``0 <= t0 < t1 <= duration``),
        its ``s`` mapped affinely so that ``s_from`` becomes 0 and ``s_to`` 1 (the law's
        ``s`` at ``t0`` and ``t1``): the law of one segment of several planned as one.
        Its times start at 0; its phases are this law's, cut at ``t0``."""
        span = s_to - s_from
        k0 = int(np.searchsorted(self.phase_start, t0, side="right") - 1)
        k1 = int(np.searchsorted(self.phase_start, t1, side="left"))
        starts = np.r_[t0, self.phase_start[k0 + 1 : k1]]
        s, sd, sdd, _ = self._polynomial(starts)
        jerk = self.jerk[np.arange(k0, k0 + len(starts))]
        return TimeLaw(t1 - t0, starts - t0, (s - s_from) / span, sd / span, sdd / span, jerk / span, at_rest=False)

    def compressed(self, k: float) -> TimeLaw:
        """The law ``s(k tau)``, its duration ``duration / k``: the same operation as
        :meth:`~cvfd.planning.path_rates.PathRateLimits.compressed`, for a law that is
        given rather than planned from limits."""
        return self.slowed(k, self.duration / k)

    def capped(self) -> TimeLaw:
        """Itself: the caps of :data:`~cvfd.planning.path_rates.PATH_RATE_CAP` keep ruckig
        away from near-infinite path rates, and a given law needs no ruckig profile."""
        return self

    def _polynomial(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``s, s_d, s_dd, s_ddd`` of the phase polynomials at ``tau`` (K,), unclipped."""
        k = np.clip(np.searchsorted(self.phase_start, tau, side="right") - 1, 0, len(self.phase_start) - 1)
        h = tau - self.phase_start[k]
        jk, ak, vk = self.jerk[k], self.sdd0[k], self.sd0[k]
        return self.s0[k] + h * (vk + h * (ak / 2.0 + h * jk / 6.0)), vk + h * (ak + h * jk / 2.0), ak + h * jk, jk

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
        segment is at ``s = 0``, from ``duration`` on at ``s = 1``: at rest, or for a
        window (``at_rest`` false) with the speed and acceleration of its ends."""
        tau = np.asarray(tau, dtype=float)
        if not self.at_rest:
            s, sd, sdd, sddd = self._polynomial(np.clip(tau, 0.0, self.duration))
            s[tau <= 0.0], s[tau >= self.duration] = 0.0, 1.0
            return np.clip(s, 0.0, 1.0), sd, sdd, sddd
        s, sd, sdd, sddd = self._polynomial(tau)
        sddd = sddd.copy()
        before, after = tau <= 0.0, tau >= self.duration
        for arr, start_value, end_value in ((s, 0.0, 1.0), (sd, 0.0, 0.0), (sdd, 0.0, 0.0), (sddd, 0.0, 0.0)):
            arr[before] = start_value
            arr[after] = end_value
        return np.clip(s, 0.0, 1.0), sd, sdd, sddd


def ruckig_phases(trajectory: RuckigTrajectory) -> tuple[list, list, list, list, list]:
    """Constant-jerk phases of ruckig's 1-DoF profile (its brake phases first, if any):
    lists of durations (s), jerks, and ``s_dd, s_d, s`` at each phase's start."""
    profile = trajectory.profiles[0][0]
    durations: list = []
    j: list = []
    a: list = []
    v: list = []
    p: list = []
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
