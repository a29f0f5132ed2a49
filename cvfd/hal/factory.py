"""The HAL's configuration (``[hal]``) and the real cell's backends.

Two cells: ``sim`` everywhere (the simulated workstation), or the real one: ``franka``
for the Panda and its hand, ``realsense`` for the wrist D415. Switching is a
configuration change only (:func:`cvfd.wiring.build_devices` builds either); the
drivers are imported when a real device is built, so a real cell's configuration can
be checked on any machine. The HAL never imports the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pinocchio as pin

from cvfd.errors import ConfigError, DataError
from cvfd.hal.franka_config import FrankaConfig
from cvfd.hal.protocols import Camera, Gripper, Robot
from cvfd.hal.realsense_config import RealSenseConfig
from cvfd.hal.sim_conditions import SimConditions
from cvfd.screw.se3 import pose_from_xyz_quat

#: The backends of each role.
BACKENDS = {"robot": ("sim", "franka"), "gripper": ("sim", "franka"), "camera": ("sim", "realsense", "sim-link")}
#: The cells a configuration may name (robot, gripper, camera): the simulator, the real one, and the rehearsal
#: (the real driver stack against the emulated controller, the simulated camera over its link; docs/real-cell.md).
CELLS = {
    "sim": ("sim", "sim", "sim"),
    "real": ("franka", "franka", "realsense"),
    "rehearsal": ("franka", "franka", "sim-link"),
}


@dataclass(frozen=True)
class HalConfig:
    """Which devices cvfd drives, and the hand-eye calibration.

    Attributes
    ----------
    robot, gripper, camera : str
        Backend names: all ``"sim"`` (the simulated workstation), or ``"franka"``,
        ``"franka"``, ``"realsense"`` (the real cell), or ``"franka"``, ``"franka"``,
        ``"sim-link"`` (the rehearsal: libfranka against the emulated controller, the
        simulated camera through ``sim_link_address``). Other mixes are refused.
    hand_eye_position_m : list of 3 floats
        Camera origin in the ``panda_hand`` frame (m).
    hand_eye_quaternion : list of 4 floats
        Camera orientation in the ``panda_hand`` frame ``[qx, qy, qz, qw]``; the camera
        frame is OpenCV's (x right, y down, z forward).
    sim_panel_spec : str
        Simulator only: the panel spec the simulated conveyor brings ("" = default).
    sim_seed : int
        Simulator only: seed of the panel arrivals, noise and faults.
    sim_camera_noise : bool
        Simulator only: the D415 noise model on or off.
    sim_real_time_factor : float
        Simulator only: 0 runs the arm as fast as the computer can; r > 0 paces it to
        the wall clock, r times real speed (1.0: as the real robot would move).
    franka : FrankaConfig
        Real cell only: the arm's address and driver options (``[hal.franka]``).
    realsense : RealSenseConfig
        Real cell only: the camera's serial number and streams (``[hal.realsense]``).
    sim_link_address : str
        Rehearsal only: ``host:port`` of the emulated cell's camera and farmer
        (:mod:`cvfd.hal.sim_link`).
    sim : SimConditions
        Simulator only: what goes wrong in the simulated cell (``[hal.sim]``): the
        conveyor's and the panels' errors, the camera's mount against the hand-eye
        above (which cvfd keeps using), pods scattered in the tray, dropped or slipping
        in the fingers.
    """

    robot: str = "sim"
    gripper: str = "sim"
    camera: str = "sim"
    hand_eye_position_m: tuple = (0.06, 0.0, 0.04)
    hand_eye_quaternion: tuple = (0.0, 0.0, -0.7071067811865476, 0.7071067811865476)
    sim_panel_spec: str = ""
    sim_seed: int = 0
    sim_camera_noise: bool = True
    sim_real_time_factor: float = 0.0
    franka: FrankaConfig = field(default_factory=FrankaConfig)
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)
    sim_link_address: str = "127.0.0.1:1339"
    sim: SimConditions = field(default_factory=SimConditions)

    def __post_init__(self) -> None:
        for role, names in BACKENDS.items():
            name = getattr(self, role)
            if name not in names:
                raise ConfigError(f"hal.{role} = {name!r}: no such backend; available: {list(names)}")
        if self.cell is None:
            raise ConfigError(
                f"hal: robot {self.robot!r}, gripper {self.gripper!r}, camera {self.camera!r} mix the simulator and "
                f"the real cell; use {CELLS['sim']}, {CELLS['real']} or the rehearsal's {CELLS['rehearsal']}"
            )
        if self.cell in ("real", "rehearsal") and not self.franka.robot_ip:
            raise ConfigError("hal.franka.robot_ip: the real cell needs the arm's FCI address (e.g. 172.16.0.2)")
        if self.cell == "rehearsal":
            from cvfd.hal.sim_link import parse_address

            parse_address(self.sim_link_address)
        r = self.sim_real_time_factor
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r <= 1000.0:
            raise ConfigError(
                f"hal.sim_real_time_factor: expected 0 (as fast as possible) or a factor in (0, 1000], got {r!r}"
            )
        try:
            object.__setattr__(self, "hand_eye_position_m", tuple(float(v) for v in self.hand_eye_position_m))
            object.__setattr__(self, "hand_eye_quaternion", tuple(float(v) for v in self.hand_eye_quaternion))
            self.T_hand_cam
        except (TypeError, ValueError, DataError) as e:
            raise ConfigError(f"hal: hand-eye calibration: {e}") from e

    @property
    def cell(self) -> str | None:
        """``"sim"``, ``"real"``, ``"rehearsal"``, or None for another mix."""
        roles = (self.robot, self.gripper, self.camera)
        return next((name for name, backends in CELLS.items() if backends == roles), None)

    @property
    def T_hand_cam(self) -> pin.SE3:
        return pose_from_xyz_quat([*self.hand_eye_position_m, *self.hand_eye_quaternion], "hand-eye")


@dataclass
class Devices:
    """The backends, and for the simulator its session (ground truth: entry points only); ``teacher``: who
    guides the arm in teach mode where no person does (the rehearsal's simulated farmer)."""

    robot: Robot
    gripper: Gripper
    camera: Camera
    sim: Any = None
    teacher: Any = None


def connect_real_devices(config: HalConfig) -> Devices:
    """The real cell's Panda, Franka Hand and wrist D415 that ``config`` names,
    connected and ready; a device that cannot be reached raises a
    :class:`~cvfd.errors.CvfdError` saying which and why. (Both cells are built by
    :func:`cvfd.wiring.build_devices`.)"""
    from cvfd.hal.franka import connect_franka
    from cvfd.hal.realsense import open_realsense

    robot, gripper = connect_franka(config.franka)
    return Devices(robot, gripper, open_realsense(config.realsense, config.T_hand_cam))


def connect_rehearsal_devices(config: HalConfig) -> Devices:
    """The rehearsal's devices (``config.cell == "rehearsal"``): the Panda and its hand through libfranka at
    ``hal.franka.robot_ip`` (the emulated controller), the simulated camera over the link at
    ``hal.sim_link_address``, and the simulated farmer there as the teacher."""
    from cvfd.hal.franka import connect_franka
    from cvfd.hal.sim_link import SimLink, SimLinkCamera, SimLinkTeacher

    robot, gripper = connect_franka(config.franka)
    link = SimLink(config.sim_link_address)
    return Devices(robot, gripper, SimLinkCamera(link), teacher=SimLinkTeacher(link))
