"""What goes wrong in a real cell, as the simulator's options (``[hal.sim]`` in the config).

Plain numbers only: this module must not import ``sim_backend`` (``hal`` holds protocols
and real backends; the simulator reads these options, not the other way round), so a
configuration is checked the same way on any machine. :mod:`sim_backend.conditions`
turns them into the simulated world's behaviour.

Units are in the names: m, deg (converted to rad by the simulator), counts. Every field
is checked here and a bad value raises :class:`~cvfd.errors.ConfigError` naming its key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cvfd.errors import ConfigError
from cvfd.typed_config import check_int, check_number

#: Largest conveyor stopping error accepted (m): a panel further off than this would not
#: be on the workstation's locating pins at all.
MAX_CONVEYOR_POSITION_ERROR_M = 0.05
#: Largest angle any option may give (deg): the conveyor's yaw error bound, and
#: 3 sigma of the manufacturing angle scatter (draws are clipped at 3 sigma).
MAX_ANGLE_DEG = 10.0
#: Draws of the panel's manufacturing scatter are clipped at this many sigmas
#: (sim_backend.panel_world.PanelArrival.clip_sigmas).
SCATTER_CLIP_SIGMAS = 3.0
#: Largest manufacturing scatter of tube and slot positions (sigma, m): at 3 sigma two
#: neighbouring tubes (75 mm on a 100 mm pitch) still do not touch.
MAX_SCATTER_SIGMA_M = 0.003
#: Largest error of the camera's mount against its calibration (m, deg; norms).
MAX_MOUNT_ERROR_M = 0.020
MAX_MOUNT_ERROR_DEG = MAX_ANGLE_DEG
#: Largest scatter of a pod in its sapling-tray pocket (sigma, m): the pocket's
#: clearance around the pod (sim_backend.objects.POCKET_CLEARANCE_M); the draws are
#: clipped to it anyway.
MAX_POD_POSITION_SIGMA_M = 0.002
#: Largest slip of a grasped pod along the fingers (sigma, m): about a quarter of the
#: pads' 18.5 mm length; the draws are clipped at 2 sigma and to the pads.
MAX_GRASP_SLIP_SIGMA_M = 0.005
#: A grasp count beyond this is a typo (a panel is a few dozen grasps).
MAX_AFTER_GRASPS = 1_000_000


def _key(name: str) -> str:
    return f"hal.sim.{name}"


def _vector3(name: str, value, norm_max: float, unit: str) -> tuple[float, float, float]:
    """``value`` as 3 finite floats whose Euclidean norm is at most ``norm_max``."""
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 3
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    )
    if not ok:
        raise ConfigError(f"{_key(name)}: expected 3 finite numbers [x, y, z] ({unit}), got {value!r}")
    out = (float(value[0]), float(value[1]), float(value[2]))
    if math.hypot(*out) > norm_max:
        raise ConfigError(
            f"{_key(name)}: {list(out)} is {math.hypot(*out):g} {unit} long; at most "
            f"{norm_max:g} {unit} (a camera knocked further is off its mount, not miscalibrated)"
        )
    return out


@dataclass(frozen=True)
class SimConditions:
    """The simulated cell's imperfections (``[hal.sim]``). Simulator only: the real cell
    ignores the table. cvfd's pipeline is never told any of these: it meets them as a
    real workstation would, through images, joint states and gripper widths.

    Attributes
    ----------
    conveyor_position_error_m : float
        The conveyor's stopping error: each arriving panel's centre lands within
        +-this of its nominal place, in the base's x and in y (uniform; m, 0 to 0.05).
    conveyor_yaw_error_deg : float
        The same for its turn about the vertical through its centre (uniform, +-deg;
        0 to 10).
    tube_spacing_sigma_m : float
        Manufacturing: each tube's position along the panel's row, sigma (m, 0 to 0.003;
        Gaussian clipped at 3 sigma, as the three scatters below).
    slot_height_sigma_m : float
        Manufacturing: each slot's height on its tube, sigma (m, 0 to 0.003).
    slot_angle_sigma_deg : float
        Manufacturing: each slot axis's angle below the horizontal, sigma (deg, 0 to
        10/3: clipped at 3 sigma, no slot is more than 10 deg off its spec).
    slot_azimuth_sigma_deg : float
        Manufacturing: each slot's turn about its tube's axis, sigma (deg, 0 to 10/3).
    camera_mount_error_m : tuple of 3 floats
        The camera's TRUE pose on the hand differs from the configured hand-eye
        calibration (``hal.hand_eye_*``): ``T_hand_cam_true = T_hand_cam_configured *
        T_error``; this is ``T_error``'s translation, in the (configured) camera frame
        (OpenCV: x right, y down, z forward), m; norm at most 0.020. cvfd keeps using
        the configured hand-eye; only the simulated camera renders from the true pose.
    camera_mount_error_deg : tuple of 3 floats
        ``T_error``'s rotation as a rotation vector (axis times angle) in the camera
        frame, deg; norm at most 10.
    camera_mount_error_after_grasps : int
        0: the mount error is there from the start. N > 0: the camera sits where it was
        calibrated until the N-th grasp that held something (in the simulated gripper,
        teaching included) knocks it by the error above.
    pod_position_sigma_m : float
        Scatter of each pod in its sapling-tray pocket, x and y of the tray, sigma (m,
        0 to 0.002); Gaussian, clipped so that the pod stays inside its pocket (2 mm of
        clearance around it). Drawn, seeded, when the tray is filled.
    pod_drop_probability : float
        Chance (0 to 1), per grasped pod, that it falls out of the fingers during the
        carry: at a uniformly drawn instant of the first robot execution after the
        grasp; the hand's fingers then close fully (the Franka Hand keeps squeezing when
        the object is gone), so the gripper's width reads about 0.
    grasp_slip_sigma_m : float
        At each pod grasp the pod ends up shifted along the fingers (the hand's z axis,
        the approach direction) against where the fingers closed on it: Gaussian with
        this sigma (m, 0 to 0.005), clipped at 2 sigma and to what the pads allow.
    """

    conveyor_position_error_m: float = 0.010
    conveyor_yaw_error_deg: float = 2.0
    tube_spacing_sigma_m: float = 0.001
    slot_height_sigma_m: float = 0.001
    slot_angle_sigma_deg: float = 1.0
    slot_azimuth_sigma_deg: float = 0.5
    camera_mount_error_m: tuple = (0.0, 0.0, 0.0)
    camera_mount_error_deg: tuple = (0.0, 0.0, 0.0)
    camera_mount_error_after_grasps: int = 0
    pod_position_sigma_m: float = 0.0005
    pod_drop_probability: float = 0.0
    grasp_slip_sigma_m: float = 0.0

    def __post_init__(self) -> None:
        check_number(
            _key("conveyor_position_error_m"), self.conveyor_position_error_m, 0.0, MAX_CONVEYOR_POSITION_ERROR_M
        )
        check_number(_key("conveyor_yaw_error_deg"), self.conveyor_yaw_error_deg, 0.0, MAX_ANGLE_DEG)
        for name in ("tube_spacing_sigma_m", "slot_height_sigma_m"):
            check_number(_key(name), getattr(self, name), 0.0, MAX_SCATTER_SIGMA_M)
        for name in ("slot_angle_sigma_deg", "slot_azimuth_sigma_deg"):
            check_number(_key(name), getattr(self, name), 0.0, MAX_ANGLE_DEG / SCATTER_CLIP_SIGMAS)
        object.__setattr__(
            self,
            "camera_mount_error_m",
            _vector3("camera_mount_error_m", self.camera_mount_error_m, MAX_MOUNT_ERROR_M, "m"),
        )
        object.__setattr__(
            self,
            "camera_mount_error_deg",
            _vector3("camera_mount_error_deg", self.camera_mount_error_deg, MAX_MOUNT_ERROR_DEG, "deg"),
        )
        check_int(_key("camera_mount_error_after_grasps"), self.camera_mount_error_after_grasps, 0, MAX_AFTER_GRASPS)
        check_number(_key("pod_position_sigma_m"), self.pod_position_sigma_m, 0.0, MAX_POD_POSITION_SIGMA_M)
        check_number(_key("pod_drop_probability"), self.pod_drop_probability, 0.0, 1.0)
        check_number(_key("grasp_slip_sigma_m"), self.grasp_slip_sigma_m, 0.0, MAX_GRASP_SLIP_SIGMA_M)

    @property
    def has_mount_error(self) -> bool:
        """Whether the camera's true pose differs from its calibration at some point."""
        return any(self.camera_mount_error_m) or any(self.camera_mount_error_deg)
