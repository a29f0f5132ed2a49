"""Following a 1 kHz joint stream for :class:`sim_backend.robot.SimRobot`: the collision-check cadence, pacing to
the wall clock, and a stop within one control cycle.

:class:`StreamFollower` walks the stream one control period (1 ms) per command, checks at the start and then at most
every ``collision_check_period_s`` and whenever the arm may have moved ``max_motion_per_check_m``
(:mod:`sim_backend.robot_collision` bounds the motion), and says where the arm stopped: the end, the last
configuration checked free before a contact, or at most one command past the index reached when
:meth:`StreamFollower.request_stop` was called (from any thread). Placing the arm and the clock are the robot's.

Design notes: docs/design/simulated-robot.md
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cvfd.hal.types import CONTROL_PERIOD_S
from sim_backend.robot_collision import Contact, HeldContact, commands_within_bound, joint_travel, step_within_bound

#: ``check(q, t_s, held_log) -> (contacts, radius)``: the collision check of the arm at
#: ``q`` (7,) at simulated time ``t_s`` (:meth:`sim_backend.robot_collision.ArmCollision.check`).
CollisionCheck = Callable[[np.ndarray, float, list[HeldContact]], tuple[list[Contact], np.ndarray]]


@dataclass
class FollowOutcome:
    """Where :meth:`StreamFollower.follow` left the arm: index ``at`` of the stream,
    the contacts that stopped it (empty: none), whether stop() or a user stop
    interrupted it, the held-object contacts seen, the index reached when a stop was
    requested (None: none was)."""

    at: int
    contacts: list[Contact]
    interrupted: bool
    held_contacts: list[HeldContact]
    stop_requested_at: int | None = None


class StreamFollower:
    """Runs one stream at a time; :meth:`request_stop` may be called from any thread
    while :meth:`follow` runs in another."""

    def __init__(self) -> None:
        self.interrupt = threading.Event()  # set by request_stop() from any thread
        # Stop bookkeeping, shared with request_stop() callers' threads. progress: the
        # stream index the arm has passed (written by _follow only; an int, read without
        # a lock). The lock makes a stop request and the start / end of a stream atomic
        # to each other, so a request is booked on the stream it interrupts.
        self._stop_lock = threading.Lock()
        self._following = False
        self.progress = 0
        self._stop_requested_at: int | None = None

    def request_stop(self) -> None:
        """Book the index reached by the running stream (the first request counts) and
        raise the interrupt flag that :meth:`_follow` checks."""
        with self._stop_lock:
            if self._following and self._stop_requested_at is None:
                self._stop_requested_at = self.progress
            self.interrupt.set()

    def follow(
        self,
        stream: np.ndarray,
        t0_s: float,
        check: CollisionCheck,
        check_period_s: float,
        max_motion_m: float,
        real_time_factor: float | None,
    ) -> FollowOutcome:
        """:meth:`_follow` with the stop bookkeeping: a stop requested before this
        point is forgotten (the interrupt is cleared), one requested while the stream
        runs is booked on it (``FollowOutcome.stop_requested_at``)."""
        with self._stop_lock:
            self.interrupt.clear()
            self._stop_requested_at = None
            self.progress = 0
            self._following = True
        try:
            outcome = self._follow(stream, t0_s, check, check_period_s, max_motion_m, real_time_factor)
        finally:
            with self._stop_lock:
                self._following = False
        outcome.stop_requested_at = self._stop_requested_at
        return outcome

    def _follow(
        self,
        stream: np.ndarray,
        t0_s: float,
        check: CollisionCheck,
        check_period_s: float,
        max_motion_m: float,
        real_time_factor: float | None,
    ) -> FollowOutcome:
        """Move the arm through ``stream`` (n, 7), one sample per control period from
        its first (the arm is there), checked by ``check`` at the start, then at most
        every ``check_period_s`` and before any point may have moved ``max_motion_m``
        (the bound of :mod:`sim_backend.robot_collision`); a command that may move more
        is checked at configurations inside it, ``max_motion_m`` apart.

        Pacing (``real_time_factor`` r): before each step the loop waits until the next
        command is due (``t0_wall + k * 1 ms / r``) and the step covers only the
        commands due by then, so when on time it passes one command per step and sees
        the interrupt before each command. Stop: the interrupt is checked before each
        step; ``progress`` is published after each step. A stop booked at index p
        leaves the arm at ``min(reached, p + 1)``: a step in flight when stop() came may
        have checked commands beyond p + 1 (unpaced, or paced but behind the clock),
        but those were computed ahead of the controller's time, not passed; they were
        found free, so stopping at p + 1 is stopping on a checked-free path.
        """
        dt = CONTROL_PERIOD_S
        n = len(stream)
        b = max_motion_m
        period = max(1, int(round(check_period_s / dt)))
        travel = joint_travel(stream)  # (n, 7)
        held_log: list[HeldContact] = []
        paced = real_time_factor is not None
        wall_period_s = dt / real_time_factor if real_time_factor is not None else 0.0
        t0_wall = time.perf_counter()

        def stop(at: int, contacts: list[Contact], interrupted: bool = False) -> FollowOutcome:
            return FollowOutcome(at, contacts, interrupted, held_log)

        def halt(reached: int) -> FollowOutcome:
            """The interrupt was seen with the arm checked up to ``reached``."""
            requested = self._stop_requested_at  # booked before the flag was raised
            at = reached if requested is None else min(reached, requested + 1)
            if at < reached:  # contacts logged ahead of the stop were never reached
                held_log[:] = [c for c in held_log if c.t_s <= t0_s + at * dt]
            return stop(at, [], True)

        contacts, radius = check(stream[0], t0_s, held_log)
        if contacts:
            return stop(0, contacts)
        last = 0
        while last < n - 1:
            if paced:
                # Event.wait returns at once on stop(): the latency is not the wait's.
                self._wait_until(t0_wall + (last + 1) * wall_period_s)
            if self.interrupt.is_set():
                return halt(last)
            end = min(last + period, n - 1)
            if paced:  # only the commands whose time has come (at least the next one)
                end = min(end, max(last + 1, int((time.perf_counter() - t0_wall) / wall_period_s)))
            fitting = commands_within_bound(travel[last + 1 : end + 1] - travel[last], radius, b)
            if fitting:
                k = last + fitting
                contacts, radius = check(stream[k], t0_s + k * dt, held_log)
                if contacts:
                    return stop(last, contacts)
                last = self.progress = k
                continue
            # One command moves more than b: check at configurations inside the step,
            # each at most b further, measured afresh at every check.
            k = last + 1
            q_at = stream[last]
            reached = False
            while not reached:
                q_at, reached = step_within_bound(q_at, stream[k], radius, b)
                contacts, radius = check(q_at, t0_s + k * dt, held_log)
                if contacts:
                    return stop(last, contacts)
            last = self.progress = k
        # A stop that came during the last step, more than one command before the end,
        # still stops the arm (the last step ran ahead of it).
        requested = self._stop_requested_at
        if self.interrupt.is_set() and requested is not None and requested + 1 < n - 1:
            return halt(n - 1)
        return stop(n - 1, [])

    def _wait_until(self, t_wall_s: float) -> None:
        """Sleep until ``time.perf_counter()`` reaches ``t_wall_s`` or the interrupt is
        raised, whichever comes first (no busy wait)."""
        while True:
            ahead = t_wall_s - time.perf_counter()
            if ahead <= 0.0 or self.interrupt.wait(ahead):
                return
