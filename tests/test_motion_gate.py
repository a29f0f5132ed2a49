"""The e-stop gate in front of the robot, and what the daemon takes the hand to hold."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np

from cvfd.daemon.motion_gate import MotionGate
from cvfd.planning.execute import may_be_holding
from cvfd.errors import UserStopError
from cvfd.hal.types import ExecutionResult, GraspResult
from cvfd.planning.execute import ExecutionReport
from cvfd.skill.gripper_events import GripperAction


class FakeRobot:
    def __init__(self, executing: threading.Event):
        self.started = 0
        self.executing_when_started: list[bool] = []
        self._executing = executing
        self.mode = "idle"

    def state(self):
        return SimpleNamespace(q=np.zeros(7))

    def execute(self, trajectory):
        self.started += 1
        self.executing_when_started.append(self._executing.is_set())
        return ExecutionResult(True, 1.0, np.zeros(7))


def test_gate_refuses_every_motion_once_estopped_and_flags_the_running_one():
    estopped, executing = threading.Event(), threading.Event()
    robot = FakeRobot(executing)
    gate = MotionGate(robot, estopped, executing)
    assert gate.execute(None).completed and robot.executing_when_started == [True]
    assert not executing.is_set()  # cleared when the stream returned
    assert gate.mode == "idle"  # everything else is the robot's
    estopped.set()
    result = gate.execute(None)
    assert not result.completed and isinstance(result.fault, UserStopError) and "e-stop" in str(result.fault)
    assert robot.started == 1 and not executing.is_set()


def _motion(*actions):
    return SimpleNamespace(steps=[SimpleNamespace(action=a) for a in actions])


def test_holding_follows_the_last_gripper_action_that_ran():
    motion = _motion(None, GripperAction.GRASP, None, GripperAction.RELEASE, None)
    held = (GraspResult(True, 0.02),)
    # stopped on the way to the pod: nothing grasped yet
    assert not may_be_holding(motion, ExecutionReport(False, 1, 1.0, None, ()))
    # stopped between grasp and release: the pod is in the hand
    assert may_be_holding(motion, ExecutionReport(False, 2, 2.0, None, held))
    # stopped after the release, on the way back: the hand is empty
    assert not may_be_holding(motion, ExecutionReport(False, 4, 3.0, None, held))
    # a grasp that held nothing
    assert not may_be_holding(motion, ExecutionReport(False, 2, 2.0, None, (GraspResult(False, 0.0),)))
