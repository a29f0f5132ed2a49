"""An emulated Franka controller: libfranka 0.9.2 talks to the simulated Panda and Franka Hand over loopback.

The real driver stack (cvfd's :mod:`cvfd.hal.franka` → panda-python → libfranka → sockets) runs against
:class:`FrankaEmulator` as it would against the arm's controller at its FCI address; behind the sockets are the
simulator's own :class:`~sim_backend.robot.SimRobot` and :class:`~sim_backend.gripper.SimGripper` (the same 1 kHz
checks, reflexes, collisions, world and judge as the direct backend). The robot's side is
:mod:`~sim_backend.franka_emulator.robot_service`, the hand's :mod:`~sim_backend.franka_emulator.gripper_service`,
the messages :mod:`~sim_backend.franka_emulator.wire`; a daemon in another process reaches the camera and the
simulated farmer through :mod:`~sim_backend.franka_emulator.cell_service`. Start one from a shell with
``python -m sim_backend.franka_emulator``.

Loopback only: libfranka loads a shared library the controller sends
(:mod:`~sim_backend.franka_emulator.model_library`). One emulator per address (libfranka's ports are fixed:
1337 and 1338); parallel tests use other loopback addresses (127.0.0.2, ...).
"""

from __future__ import annotations

import threading

from sim_backend.franka_emulator.cell_service import CellService
from sim_backend.franka_emulator.gripper_service import GripperService
from sim_backend.franka_emulator.robot_service import EmulatorConfig, RobotService
from sim_backend.gripper import SimGripper
from sim_backend.robot import SimRobot
from sim_backend.session import SimSession

__all__ = ["CellService", "EmulatorConfig", "FrankaEmulator", "GripperService", "RobotService"]


class FrankaEmulator:
    """The robot's and the hand's services on ``config.host``, in front of ``robot`` and ``gripper`` (None: no
    hand), and with a ``session`` its camera's and farmer's (``farmer_seed``). ``start()`` / ``close()``, or use
    it as a context manager."""

    def __init__(
        self,
        robot: SimRobot,
        gripper: SimGripper | None,
        config: EmulatorConfig = EmulatorConfig(),
        session: SimSession | None = None,
        farmer_seed: int = 0,
    ):
        self.config = config
        self.lock = threading.RLock()  # the arm, the hand and the camera share a world
        self.robot = RobotService(robot, config, self.lock)
        self.gripper = GripperService(gripper, config, self.lock) if gripper is not None else None
        self.cell = (
            CellService(session, self.robot, config.host, config.cell_port, self.lock, farmer_seed)
            if session is not None
            else None
        )

    @classmethod
    def of_session(
        cls, session: SimSession, config: EmulatorConfig = EmulatorConfig(), farmer_seed: int = 0
    ) -> FrankaEmulator:
        """The whole simulated cell behind the emulator: its arm and hand through libfranka, its camera and
        farmer through the cell service."""
        return cls(session.robot, session.gripper, config, session, farmer_seed)

    @property
    def host(self) -> str:
        return self.config.host

    def _services(self) -> list:
        return [s for s in (self.robot, self.gripper, self.cell) if s is not None]

    def start(self) -> FrankaEmulator:
        started = []
        try:
            for service in self._services():
                service.start()
                started.append(service)
        except OSError:
            for service in started:
                service.close()
            raise
        return self

    def close(self) -> None:
        for service in reversed(self._services()):
            service.close()

    def __enter__(self) -> FrankaEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
