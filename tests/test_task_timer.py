"""The task timer: the computing phases count the wall time in which the arm did not
move; robot phases count the robot's clock."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from cvfd.daemon.slot_work import TaskTimer


class _Robot:
    """A robot whose clock and wall-clock motion time the test sets."""

    def __init__(self):
        self.t_s = 0.0
        self.busy_wall_s = 0.0

    def state(self):
        return SimpleNamespace(t_s=self.t_s)

    def move(self, robot_s: float, wall_s: float) -> None:
        time.sleep(wall_s)
        self.t_s += robot_s
        self.busy_wall_s += wall_s


def test_a_computing_phase_leaves_out_the_arm_moving_inside_it():
    robot = _Robot()
    timer = TaskTimer(robot)
    with timer.robot("observe_motion"), timer.wall("observe"):
        robot.move(robot_s=0.8, wall_s=0.05)  # the move (simulated faster than real time)
        time.sleep(0.02)  # the look at the image: the arm stands still
    assert timer.seconds["observe_motion"] == pytest.approx(0.8)
    assert 0.015 <= timer.seconds["observe"] <= 0.045, "only the time the arm stood still"
    m = timer.metrics()
    assert m["cycle_s"] == pytest.approx(0.8 + timer.seconds["observe"], abs=1e-5)


def test_without_a_motion_counter_the_whole_block_counts():
    robot = SimpleNamespace(state=lambda: SimpleNamespace(t_s=0.0))
    timer = TaskTimer(robot)
    with timer.wall("planning"):
        time.sleep(0.02)
    assert timer.seconds["planning"] >= 0.015


def test_a_measured_part_of_a_block_is_recharged_to_its_own_phase():
    robot = _Robot()
    timer = TaskTimer(robot)
    with timer.wall("observe"):
        time.sleep(0.03)
    held = timer.seconds["observe"]
    timer.recharge(0.01, "observe", "observe_capture")
    assert timer.seconds["observe_capture"] == pytest.approx(0.01)
    assert timer.seconds["observe"] == pytest.approx(held - 0.01)
    cycle = timer.metrics()["cycle_s"]
    timer.recharge(10.0, "observe", "observe_capture")  # never more than the block held
    assert timer.seconds["observe"] == 0.0 and timer.seconds["observe_capture"] == pytest.approx(held)
    assert timer.metrics()["cycle_s"] == pytest.approx(cycle, abs=1e-5), "both phases count in the cycle"
