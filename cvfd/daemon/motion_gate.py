"""The e-stop gate in front of the robot: once an e-stop is accepted, nothing starts.

The daemon's e-stop hook (any thread) sets ``estopped`` and stops the robot, then
keeps stopping it while ``executing`` is set. :class:`MotionGate` is the robot as the
worker sees it: each :meth:`execute` sets ``executing`` *before* it looks at
``estopped``, so an e-stop either is seen here (nothing starts) or finds ``executing``
set (the hook's repeated stops reach the stream that is starting). No window is left
in which an e-stop could miss a motion.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from cvfd.daemon.task_log import MotionRecorder
from cvfd.errors import UserStopError
from cvfd.hal.protocols import Robot
from cvfd.hal.types import ExecutionResult, FaultKind, GuidingRecording, JointState, JointTrajectory, RobotMode


class MotionGate:
    """Wraps a :class:`~cvfd.hal.protocols.Robot`; every other attribute is the robot's."""

    def __init__(
        self,
        robot: Robot,
        estopped: threading.Event,
        executing: threading.Event,
        recorder: MotionRecorder | None = None,
    ):
        self._robot = robot
        self._estopped = estopped
        self._executing = executing
        #: every motion sent, for the task logs (None: not kept)
        self.recorder = recorder
        #: Wall-clock seconds spent in :meth:`execute` so far: what a timer of the
        #: computing phases leaves out (the arm moved, nobody waited for the CPU).
        self.busy_wall_s = 0.0

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        t0 = time.perf_counter()
        self._executing.set()
        try:
            if self._estopped.is_set():
                return ExecutionResult(
                    False,
                    0.0,
                    self._robot.state().q,
                    UserStopError(
                        "e-stop engaged: the motion was not started; send reset to continue",
                        kind=FaultKind.USER_STOP.value,
                    ),
                )
            if self.recorder is None:
                return self._robot.execute(trajectory)
            started_at, robot_t0_s = self.recorder.started(), self._robot.state().t_s
            result = self._robot.execute(trajectory)
            self.recorder.record(started_at, robot_t0_s, trajectory, result.executed_s)
            return result
        finally:
            self._executing.clear()
            self.busy_wall_s += time.perf_counter() - t0

    # The rest of the Robot protocol, spelled out so that a MotionGate is a Robot to the type checker.
    def state(self) -> JointState:
        return self._robot.state()

    @property
    def mode(self) -> RobotMode:
        return self._robot.mode

    def start_guiding(self) -> None:
        self._robot.start_guiding()

    def stop_guiding(self) -> GuidingRecording:
        return self._robot.stop_guiding()

    def stop(self) -> None:
        self._robot.stop()

    def recover(self) -> None:
        self._robot.recover()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)
