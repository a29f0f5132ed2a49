"""The check of the camera's mount on the fixed board (cvfd.calibration.drift): the
thresholds, the configuration, and the measurement on the simulated cell."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cvfd.calibration.drift import MountCheckConfig, check_mount, judge_board_pose
from cvfd.errors import ConfigError
from cvfd.hal.sim_conditions import SimConditions


def test_levels_follow_the_thresholds():
    mc = MountCheckConfig()
    T = mc.T_base_board
    assert judge_board_pose(T, mc).level == "ok"
    assert judge_board_pose(pin.SE3(np.eye(3), np.array([0.0015, 0.0, 0.0])) * T, mc).level == "alert"
    assert judge_board_pose(pin.SE3(pin.utils.rotate("z", np.radians(0.5)), np.zeros(3)) * T, mc).level == "alert"
    assert judge_board_pose(pin.SE3(np.eye(3), np.array([0.0, 0.004, 0.0])) * T, mc).level == "refuse"
    far = judge_board_pose(pin.SE3(pin.utils.rotate("x", np.radians(1.2)), np.zeros(3)) * T, mc)
    assert far.level == "refuse" and abs(far.error_deg - 1.2) < 1e-6 and "cvfd calibrate hand-eye" in far.message(mc)


@pytest.mark.parametrize(
    "bad",
    [
        {"board": "6x5"},
        {"board_centre_m": [0.3, 0.1]},
        {"alert_m": 0.0},
        {"refuse_deg": 0.1},
        {"view_distance_m": 0.1},
        {"board_yaw_deg": 400.0},
    ],
)
def test_config_is_checked(bad):
    with pytest.raises(ConfigError):
        MountCheckConfig(**bad)


def test_the_shipped_board_is_the_simulated_cells():
    from sim_backend.workcell import WorkcellLayout

    mc, layout = MountCheckConfig(), WorkcellLayout()
    assert (mc.board, mc.board_centre_m, mc.board_yaw_deg) == (
        layout.check_board,
        layout.check_board_centre_m,
        layout.check_board_yaw_deg,
    )


@pytest.mark.parametrize(
    "error_m, error_deg, level",
    [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "ok"),
        ((0.0, 0.0, 0.0), (0.0, 0.45, 0.0), "alert"),
        ((0.004, 0.003, 0.0), (0.0, 1.5, 0.0), "refuse"),
    ],
)
def test_a_knocked_camera_is_found_on_the_simulated_cell(error_m, error_deg, level):
    from cvfd.config import load_config
    from sim_backend.session import SimSession

    cfg = load_config()
    s = SimSession.build(
        seed=0, conditions=SimConditions(camera_mount_error_m=error_m, camera_mount_error_deg=error_deg)
    )
    reading = check_mount(s.robot, s.camera, s.model, cfg.mount_check, cfg.planning, cfg.time_scaling)
    assert reading.level == level, reading.to_json()
    assert reading.corners == cfg.mount_check.board_spec.n_corners
    if level == "ok":
        assert reading.error_m < 0.0003 and reading.error_deg < 0.1
