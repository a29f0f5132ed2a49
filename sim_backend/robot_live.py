"""A joint stream that arrives one command at a time: the simulated Panda behind the emulated controller.

:meth:`SimRobot.execute` knows a trajectory whole before it starts; libfranka sends one position command per
millisecond and decides the next from the state the arm reports. :class:`LiveStream` runs such a stream on the
same :class:`~sim_backend.robot.SimRobot` (:func:`live_stream`), with the same checks as ``execute`` made command by command: the
start against the arm's position, the Panda's limits on the newest command's position, velocity, acceleration
and jerk (the differences of the last four commands, from rest at the start), collisions at the same cadence
and motion bound as :class:`~sim_backend.robot_stream.StreamFollower`, the injected faults, :meth:`SimRobot.stop`
and the user stop. Each step advances the simulated clock by one control period. :meth:`LiveStream.end` logs
the whole stream as one :class:`~sim_backend.robot.ExecutionRecord` (the judge reads it as it reads any
execution) and tells the execution listeners.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from cvfd.errors import RobotFault
from cvfd.hal.command_stream import newest_violation
from cvfd.hal.types import CONTROL_PERIOD_S, ExecutionResult, FaultKind, RobotMode
from sim_backend.robot_collision import HeldContact, commands_within_bound, step_within_bound
from sim_backend.robot_reflexes import collision_fault, injected_fault, limit_fault, start_mismatch
from sim_backend.robot_stream import FollowOutcome

if TYPE_CHECKING:
    from sim_backend.robot import SimRobot

#: The longest stream whose injected faults are looked for at its start (s): a live stream's length is not
#: known in advance.
MAX_LIVE_STREAM_S = 3600.0


def live_stream(robot: SimRobot) -> LiveStream:
    """A joint stream fed one command at a time from the arm's position on ``robot`` (the emulated
    controller's); raises the fault of a robot that would not start one (not idle, user stop, offline)."""
    refusal = robot._refusal(robot._q)
    if refusal is not None:
        raise refusal
    return LiveStream(robot)


class LiveStream:
    """One joint-position stream on ``robot``, fed by :meth:`step`; made by :func:`live_stream`.

    The arm starts at its position (``robot.state().q``), as the Panda holds it when a motion starts."""

    def __init__(self, robot: SimRobot):
        self._robot = robot
        self.t0_s = robot.clock.now_s
        q0 = robot.state().q
        self._history = np.repeat(q0[None], 4, axis=0)  # at rest before the first command
        self._passed: list[np.ndarray] = [q0]
        self._held_log: list[HeldContact] = []
        self._bodies = robot._collision.bodies(robot.world, robot._attached)
        self._q_checked = q0.copy()
        self._since_check = 0
        self._check_every = max(1, int(round(robot.config.collision_check_period_s / CONTROL_PERIOD_S)))
        self._contacts: list = []
        _, self._radius = robot._check(q0, self.t0_s, self._bodies, self._held_log)
        self._injected = robot.faults.execution_fault(self.t0_s, MAX_LIVE_STREAM_S)
        self.fault: RobotFault | None = None
        self._interrupted = False
        robot._stream.interrupt.clear()
        robot._mode = RobotMode.MOVING

    @property
    def n_commands(self) -> int:
        return len(self._passed) - 1

    def step(self, q_command: np.ndarray, guided: bool = False) -> RobotFault | None:
        """Pass one command (7,) rad: the arm goes there and the clock advances 1 ms, unless the command breaks
        a limit, the way there touches something, an injected fault comes due, or stop() / the user stop
        came; then the arm stays where it was and the fault (None for a stop) ends the stream. ``guided``: a
        person pushes the arm there (torque control): no motion generator, so neither its start nor its
        limits are checked, only collisions, as :meth:`SimRobot.guide_along`. Returns the fault that ended
        the stream, or None (also once ended: further commands are ignored)."""
        robot = self._robot
        if self.fault is not None or self._interrupted:
            return self.fault
        q = np.asarray(q_command, dtype=float).reshape(-1)
        k = self.n_commands + 1
        if k == 1 and not guided:
            mismatch = start_mismatch(q, self._passed[0], robot.config.start_tolerance_rad)
            if mismatch is not None:
                return self._stop(mismatch, RobotMode.REFLEX)
        if robot._stream.interrupt.is_set():
            self._interrupted = True
            fault = robot._interrupted_fault()
            robot._mode = RobotMode.USER_STOP if robot._user_stop_engaged else RobotMode.IDLE
            self.fault = fault
            return fault
        injected = self._injected
        if injected is not None and k >= int(math.floor(injected.after_s / CONTROL_PERIOD_S + 1e-9)) + 1:
            self._injected = None
            offline = injected.kind is FaultKind.COMMUNICATION
            fault = injected_fault(injected, self.t0_s, k - 1)
            return self._stop(fault, RobotMode.OFFLINE if offline else RobotMode.REFLEX)
        history = np.vstack([self._history[1:], q[None]])
        violation = None if guided else newest_violation(history, robot.config.limits, 1.0 / CONTROL_PERIOD_S, k)
        if violation is not None:
            return self._stop(limit_fault(violation, k + 1, 1.0 / CONTROL_PERIOD_S), RobotMode.REFLEX)
        contacts = self._check_on_the_way(q, robot.clock.now_s + CONTROL_PERIOD_S)
        if contacts:
            self._contacts = contacts
            return self._stop(collision_fault(contacts, self.t0_s), RobotMode.REFLEX)
        self._history = history
        self._passed.append(q.copy())
        robot._q = q.copy()
        robot._move_attached(robot._placements(robot._q)[1])
        robot.clock.advance(CONTROL_PERIOD_S)
        return None

    def _check_on_the_way(self, q: np.ndarray, t_s: float) -> list:
        """The contacts on the way to ``q``, checked as the stream follower checks (none: free)."""
        robot = self._robot
        bound = float(robot.config.max_motion_per_check_m)
        travel = np.abs(q - self._q_checked)[None]
        self._since_check += 1
        if self._since_check < self._check_every and commands_within_bound(travel, self._radius, bound):
            return []
        q_at, reached = self._q_checked, False
        while not reached:
            q_at, reached = step_within_bound(q_at, q, self._radius, bound)
            contacts, self._radius = robot._check(q_at, t_s, self._bodies, self._held_log)
            if contacts:
                return contacts
        self._q_checked, self._since_check = q.copy(), 0
        return []

    def _stop(self, fault: RobotFault, mode: RobotMode) -> RobotFault:
        self.fault = fault
        self._robot._mode = mode
        return fault

    def end(self, completed: bool, reflex: RobotFault | None = None) -> ExecutionResult:
        """Log the stream (``completed``: it ran to the client's end) and report it as ``execute`` would.
        ``reflex``: a fault the controller raised itself (commands that came too late), the arm's reflex unless
        a fault or a stop ended the stream before."""
        robot = self._robot
        if reflex is not None and self.fault is None and robot._mode in (RobotMode.MOVING, RobotMode.IDLE):
            self._stop(reflex, RobotMode.REFLEX)
        if self._injected is not None:
            robot.faults.not_reached(self._injected)  # a one-shot event stays armed
            self._injected = None
        if self.fault is None and not self._interrupted and robot._mode is RobotMode.MOVING:
            robot._mode = RobotMode.IDLE
        ran = completed and self.fault is None and not self._interrupted
        robot._dq = np.zeros(len(robot._q))
        outcome = FollowOutcome(self.n_commands, self._contacts, self._interrupted, self._held_log)
        result = robot._finish("execute", self.t0_s, np.array(self._passed), outcome, ran, self.fault, True)
        for listener in robot.execution_listeners:
            listener(robot.executions[-1], self.n_commands * CONTROL_PERIOD_S)
        return result
