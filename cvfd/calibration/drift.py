"""Has the camera's mount moved since the hand-eye calibration? A check on a fixed board.

A small ChArUco board lies fixed in the cell, its pose commissioned (measured once,
right after the hand-eye calibration: ``cvfd calibrate check`` prints it). At the start
of each panel job the wrist camera looks straight down at it from ``view_distance_m``
and finds it; the board's pose in the robot's base frame follows from the joint state,
the configured hand-eye calibration and the image:
``T_base_board = T_base_hand * T_hand_cam * T_cam_board``. A camera knocked by ``E`` (its
true pose ``T_hand_cam * E``) shows the board moved by ``E`` seen from the hand: the
rotation angle of ``E`` in full, its translation plus the rotation's lever arm over the
view distance (1 deg at 0.25 m is 4.4 mm). The pose error against the commissioned one
is compared with two thresholds: past ``alert_*`` an alert says to re-run ``cvfd
calibrate hand-eye``; past ``refuse_*`` no job starts (a slot estimate would be off by
as much, and pods would be let go beside the bores).

With the simulator's D415 model the board's pose is found to within 0.1 mm and 0.15 deg
at 0.25 m: well inside the alert thresholds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.calibration.target import BoardDetector, BoardSpec
from cvfd.errors import ConfigError, CvfdError, PlanningError, RobotFault
from cvfd.hal.protocols import Camera, Robot
from cvfd.perception.look import HAND_FRAME, plan_camera_move
from cvfd.planning.cell_model import CellModel
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.typed_config import check_number


@dataclass(frozen=True)
class MountCheckConfig:
    """The fixed board and the thresholds (``[mount_check]`` of the configuration).

    Attributes
    ----------
    enabled : bool
        Check at the start of every panel job (a cell without a fixed board: false).
    board : str
        The board, ``"COLSxROWS,SQUARE_M,MARKER_M,DICTIONARY"`` (:meth:`BoardSpec.parse`);
        another dictionary than the calibration board's, so the two are never confused.
    board_centre_m : [x, y, z]
        The centre of the board's printed face, base frame (m), as commissioned.
    board_yaw_deg : float
        The board lies face up; its x axis is turned this much from the base's x (deg).
    view_distance_m : float
        The camera looks straight down at the board's centre from this far (m).
    alert_m, alert_deg, refuse_m, refuse_deg : float
        The board found further from its commissioned pose than ``alert_*`` (position m,
        rotation deg; either) raises an alert; further than ``refuse_*`` refuses the job.
    """

    enabled: bool = True
    board: str = "6x5,0.02,0.015,DICT_5X5_50"
    board_centre_m: tuple = (0.35, 0.16, 0.005)
    board_yaw_deg: float = 90.0
    view_distance_m: float = 0.25
    alert_m: float = 0.001
    alert_deg: float = 0.3
    refuse_m: float = 0.003
    refuse_deg: float = 1.0

    def __post_init__(self) -> None:
        self.board_spec  # parses, or a ConfigError naming the problem
        c = self.board_centre_m
        if not (
            isinstance(c, (list, tuple))
            and len(c) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in c)
        ):
            raise ConfigError(f"mount_check.board_centre_m: expected [x, y, z] in m, got {c!r}")
        object.__setattr__(self, "board_centre_m", tuple(float(v) for v in c))
        check_number("mount_check.board_yaw_deg", self.board_yaw_deg, -180.0, 180.0)
        check_number("mount_check.view_distance_m", self.view_distance_m, 0.16, 0.6)
        for name in ("alert_m", "alert_deg", "refuse_m", "refuse_deg"):
            check_number(f"mount_check.{name}", getattr(self, name), 0.0, 20.0, low_open=True)
        if self.refuse_m < self.alert_m or self.refuse_deg < self.alert_deg:
            raise ConfigError("mount_check: the refuse_* thresholds must not be below the alert_* ones")

    @property
    def board_spec(self) -> BoardSpec:
        return BoardSpec.parse(self.board)

    @property
    def T_base_board(self) -> pin.SE3:
        """The commissioned board frame (OpenCV's: origin at a corner, z into the board,
        so down for a board lying face up)."""
        face_up = pin.utils.rotate("z", math.radians(self.board_yaw_deg)) @ pin.utils.rotate("x", math.pi)
        return pin.SE3(face_up, np.asarray(self.board_centre_m) - face_up @ self.board_spec.centre_board_m)

    @property
    def T_base_cam_view(self) -> pin.SE3:
        """Where the camera looks from: straight down at the board's centre."""
        T_centre = self.T_base_board * pin.SE3(np.eye(3), self.board_spec.centre_board_m)
        return T_centre * pin.SE3(np.eye(3), np.array([0.0, 0.0, -self.view_distance_m]))


@dataclass(frozen=True)
class MountReading:
    """One check: the board's measured pose, its error against the commissioned one
    (position m, rotation deg), the verdict (``ok``, ``alert``, ``refuse``) and the
    detection's numbers (corners, reprojection RMS px)."""

    T_base_board: pin.SE3
    error_m: float
    error_deg: float
    level: str
    corners: int
    reprojection_rms_px: float

    def to_json(self) -> dict:
        return {
            "error_mm": round(self.error_m * 1e3, 3),
            "error_deg": round(self.error_deg, 3),
            "level": self.level,
            "corners": self.corners,
            "reprojection_rms_px": round(self.reprojection_rms_px, 3),
            "board_position_m": [round(float(v), 5) for v in self.T_base_board.translation],
        }

    def message(self, config: MountCheckConfig) -> str:
        words = (
            f"the fixed board is found {self.error_m * 1e3:.1f} mm and {self.error_deg:.2f} deg from where it "
            f"was commissioned"
        )
        if self.level == "ok":
            return f"camera mount checked: {words}"
        limit = (config.refuse_m, config.refuse_deg) if self.level == "refuse" else (config.alert_m, config.alert_deg)
        action = "no job starts until it is recalibrated" if self.level == "refuse" else "slot estimates are off"
        return (
            f"the camera's mount has moved since its calibration: {words} (limit {limit[0] * 1e3:g} mm / "
            f"{limit[1]:g} deg); {action}: re-seat the camera, then re-run `cvfd calibrate hand-eye`"
        )


def judge_board_pose(
    T_base_board_measured: pin.SE3, config: MountCheckConfig, corners: int = 0, rms_px: float = 0.0
) -> MountReading:
    """The error of a measured board pose against the commissioned one, and its level."""
    E = config.T_base_board.inverse() * T_base_board_measured
    error_m = float(np.linalg.norm(E.translation))
    error_deg = float(np.degrees(np.linalg.norm(pin.log3(E.rotation))))
    level = "ok"
    if error_m > config.refuse_m or error_deg > config.refuse_deg:
        level = "refuse"
    elif error_m > config.alert_m or error_deg > config.alert_deg:
        level = "alert"
    return MountReading(T_base_board_measured, error_m, error_deg, level, corners, rms_px)


def check_mount(
    robot: Robot,
    camera: Camera,
    model: PandaModel,
    config: MountCheckConfig,
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
) -> MountReading:
    """Move the camera over the fixed board, find it, judge its pose (see the module
    docstring). Raises :class:`PlanningError` (the view cannot be reached, before
    anything moves), :class:`~cvfd.errors.PerceptionError` (the board is not found), the
    robot's fault or a :class:`~cvfd.errors.CameraError`."""
    stream = plan_camera_move(
        model,
        robot.state().q,
        config.T_base_cam_view,
        camera.T_hand_cam,
        "to the fixed board",
        planning,
        time_scaling,
        cell,
    )
    result = robot.execute(stream)
    if not result.completed:
        if isinstance(result.fault, (RobotFault, CvfdError)):
            raise result.fault
        raise PlanningError("the move to the fixed board was stopped before it ended")
    frame = camera.capture()
    q = robot.state().q
    observation = BoardDetector(config.board_spec, frame.intrinsics).detect(frame.color)
    T_base_board = model.fk_frame(q, HAND_FRAME) * camera.T_hand_cam * observation.T_cam_board
    return judge_board_pose(T_base_board, config, observation.n_corners, observation.reprojection_rms_px)
