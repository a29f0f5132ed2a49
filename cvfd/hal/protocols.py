"""The HAL protocols. Blocking calls; a fault is reported, never hidden.

The control-loop contract, in ten lines::

    robot.recover()                                   # if robot.state().mode is REFLEX
    traj = JointTrajectory.from_trajectory(plan.trajectory)
    result = robot.execute(traj)                      # blocks until done or stopped
    if not result.completed:
        handle(result.fault)                          # RobotFault with .kind (FaultKind)
    grasp = gripper.grasp(width_m=0.015, speed_m_s=0.05, force_n=20.0)
    frame = camera.capture()                          # RgbdFrame, depth aligned to colour
    T_base_cam = robot_fk(robot.state().q) * T_hand_cam   # where the camera was
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import pinocchio as pin

from cvfd.hal.types import (
    CameraIntrinsics,
    ExecutionResult,
    GraspResult,
    GuidingRecording,
    JointState,
    JointTrajectory,
    RgbdFrame,
    RobotMode,
)


@runtime_checkable
class Robot(Protocol):
    """A 7-DoF arm executing joint trajectories at its control rate."""

    def state(self) -> JointState:
        """Current joint state and mode."""
        ...

    @property
    def mode(self) -> RobotMode: ...

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        """Run the command stream; returns when it completed or a fault stopped it.
        A trajectory that breaks a limit is refused or stopped by the robot's reflexes
        (``result.fault.kind``); the arm is left at rest."""
        ...

    def start_guiding(self) -> None:
        """Zero-gravity mode: a person moves the arm by hand; the joint stream is recorded."""
        ...

    def stop_guiding(self) -> GuidingRecording:
        """Leave guiding mode and return what was recorded since :meth:`start_guiding`."""
        ...

    def stop(self) -> None:
        """Stop any motion now (the arm brakes to rest)."""
        ...

    def recover(self) -> None:
        """Clear a reflex so that the arm accepts commands again; raises
        :class:`~cvfd.errors.RobotFault` if it cannot (user stop still engaged)."""
        ...


@runtime_checkable
class Gripper(Protocol):
    """A parallel-jaw gripper (Franka Hand: 0 to 80 mm)."""

    @property
    def max_width_m(self) -> float: ...

    def width(self) -> float:
        """Current opening (m)."""
        ...

    def move(self, width_m: float, speed_m_s: float = 0.1) -> None:
        """Open or close to ``width_m`` without force control."""
        ...

    def open_while_moving(self, width_m: float, speed_m_s: float = 0.1) -> Callable[[], None]:
        """Start opening to ``width_m`` (wider than now) and return at once: the fingers
        open while the arm runs its next command stream (the hand is a device of its own).
        The returned call waits until they are there (raising as :meth:`move` would)."""
        ...

    def close_while_moving(self, width_m: float, speed_m_s: float = 0.05, after_s: float = 0.0) -> Callable[[], None]:
        """Start closing to ``width_m`` (narrower than now, without force control) and
        return at once: the fingers start ``after_s`` (s) into the arm's next command
        stream and close while it runs. The returned call waits until they are there
        (raising as :meth:`move` would: an object between the fingers stops them)."""
        ...

    def grasp(
        self,
        width_m: float,
        speed_m_s: float = 0.05,
        force_n: float = 20.0,
        epsilon_inner_m: float = 0.005,
        epsilon_outer_m: float = 0.005,
    ) -> GraspResult:
        """Close on an object expected ``width_m`` wide; ``held`` if the fingers stop
        within ``[width - epsilon_inner, width + epsilon_outer]``."""
        ...

    def homing(self) -> None:
        """Calibrate the finger positions (opens fully)."""
        ...


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera on the hand; depth aligned to colour."""

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    @property
    def T_hand_cam(self) -> pin.SE3:
        """The camera's pose in the ``panda_hand`` frame (hand-eye calibration)."""
        ...

    def capture(self) -> RgbdFrame:
        """Take one aligned colour + depth frame."""
        ...
