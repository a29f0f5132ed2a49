"""An emulated Franka controller: libfranka 0.9.2 talks to the simulated Panda and Franka Hand over loopback.

The real driver stack (cvfd's :mod:`cvfd.hal.franka` → panda-python → libfranka → sockets) runs against
:class:`FrankaEmulator` as it would against the arm's controller at its FCI address; behind the sockets are the
simulator's own :class:`~sim_backend.robot.SimRobot` and :class:`~sim_backend.gripper.SimGripper` (the same 1 kHz
checks, reflexes, collisions, world and judge as the direct backend). The robot's side is
:mod:`~sim_backend.franka_emulator.robot_service`, the hand's :mod:`~sim_backend.franka_emulator.gripper_service`,
the messages :mod:`~sim_backend.franka_emulator.wire`. Start one from a shell with
``python -m sim_backend.franka_emulator``.

Loopback only: libfranka loads a shared library the controller sends
(:mod:`~sim_backend.franka_emulator.model_library`). One emulator per address (libfranka's ports are fixed:
1337 and 1338); parallel tests use other loopback addresses (127.0.0.2, ...).
"""

from __future__ import annotations

import threading

from sim_backend.franka_emulator.gripper_service import GripperService
from sim_backend.franka_emulator.robot_service import EmulatorConfig, RobotService
from sim_backend.gripper import SimGripper
from sim_backend.robot import SimRobot

__all__ = ["EmulatorConfig", "FrankaEmulator", "GripperService", "RobotService"]


class FrankaEmulator:
    """The robot's and the hand's services on ``config.host``, in front of ``robot`` and ``gripper`` (None: no
    hand). ``start()`` / ``close()``, or use it as a context manager."""

    def __init__(self, robot: SimRobot, gripper: SimGripper | None, config: EmulatorConfig = EmulatorConfig()):
        self.config = config
        lock = threading.RLock()  # the arm and the hand share a world
        self.robot = RobotService(robot, config, lock)
        self.gripper = GripperService(gripper, config, lock) if gripper is not None else None

    @property
    def host(self) -> str:
        return self.config.host

    def start(self) -> FrankaEmulator:
        self.robot.start()
        if self.gripper is not None:
            try:
                self.gripper.start()
            except OSError:
                self.robot.close()
                raise
        return self

    def close(self) -> None:
        if self.gripper is not None:
            self.gripper.close()
        self.robot.close()

    def __enter__(self) -> FrankaEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
