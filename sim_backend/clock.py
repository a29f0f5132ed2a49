"""Simulated time shared by the simulated devices.

The robot steps at 1 kHz, the gripper's fingers take ``width / speed`` to move, the
camera stamps its frames: all on one :class:`SimClock`. Advancing it never sleeps: a
simulation runs as fast as the CPU allows (benchmarks simulate whole panels), and a
run is reproducible because no device ever reads the wall clock.

Time is kept in integer nanoseconds, so that a million 1 ms steps add up to exactly
1000 s (a float sum of 0.001 drifts by rounding).
"""

from __future__ import annotations

#: Nanoseconds per second.
_NS_PER_S = 1_000_000_000


class SimClock:
    """Simulated time in seconds, starting at ``start_s``; only moves forward."""

    def __init__(self, start_s: float = 0.0):
        if start_s < 0.0:
            raise ValueError(f"a simulated clock starts at t >= 0, got {start_s} s")
        self._t_ns = _to_ns(start_s)

    @property
    def now_s(self) -> float:
        """Current simulated time (s)."""
        return self._t_ns / _NS_PER_S

    def advance(self, dt_s: float) -> float:
        """Let ``dt_s`` (s, >= 0) pass; returns the new time (s). Does not sleep."""
        if dt_s < 0.0:
            raise ValueError(f"simulated time cannot go back (dt = {dt_s} s)")
        self._t_ns += _to_ns(dt_s)
        return self.now_s

    def advance_to(self, t_s: float) -> float:
        """Let time pass until ``t_s`` (s); a time in the past is an error."""
        target = _to_ns(t_s)
        if target < self._t_ns:
            raise ValueError(f"simulated time cannot go back from {self.now_s} s to {t_s} s")
        self._t_ns = target
        return self.now_s

    def __repr__(self) -> str:
        return f"SimClock(now_s={self.now_s:.6f})"


def _to_ns(t_s: float) -> int:
    return int(round(t_s * _NS_PER_S))
