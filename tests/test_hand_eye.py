"""Hand-eye calibration: on the simulated cell it recovers the simulator's true
``T_hand_cam`` (whatever the configuration claims), refuses too few views and
degenerate rotations, and writes its result into a configuration file safely."""

import json
import math

import numpy as np
import pinocchio as pin
import pytest

from cvfd.calibration.config_file import write_hand_eye, write_result
from cvfd.calibration.hand_eye import (
    HandEyeConfig,
    HandEyeSample,
    calibrate_from_samples,
    calibrate_hand_eye,
    pose_difference,
)
from cvfd.calibration.target import BoardObservation, BoardSpec, project_points
from cvfd.cli import main
from cvfd.config import DEFAULT_CONFIG_PATH, load_config
from cvfd.daemon.settings import CellConfig
from cvfd.errors import ConfigError, DataError, PerceptionError
from cvfd.planning.cell_model import CellModel, panel_obstacles
from sim_backend.calibration_board import PRINT_BLACK, PRINT_WHITE, add_calibration_board, board_texture
from sim_backend.camera import SimCameraConfig
from sim_backend.session import DEFAULT_T_HAND_CAM, SimSession

#: The target: the simulator's hand-eye within these.
TOLERANCE_M = 0.001
TOLERANCE_RAD = math.radians(0.5)
#: A configured hand-eye 5 mm and 2 degrees off the simulator's truth.
_SKEW = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)
WRONG_BY = pin.SE3(pin.exp3(math.radians(2.0) * _SKEW), 0.005 * _SKEW)
BOARD = BoardSpec()
SIM = HandEyeConfig(settle_s=0.0)
#: The methods that must solve these views (OpenCV's Andreff may fail on them).
RELIABLE = ("tsai", "park", "horaud", "daniilidis")
#: The simulated D415's colour intrinsics (also those of the synthetic views).
CAMERA = SimCameraConfig().intrinsics


class CameraWithoutHandEye:
    """The simulated camera with its hand-eye hidden: the calibration must not read it."""

    def __init__(self, camera):
        self._camera = camera

    @property
    def intrinsics(self):
        return self._camera.intrinsics

    def capture(self):
        return self._camera.capture()

    @property
    def T_hand_cam(self):
        raise AssertionError("the calibration read the camera's (true) hand-eye")


def _calibrate(T_hand_cam_true: pin.SE3, T_hand_cam_configured: pin.SE3, board_known: bool):
    """Calibrate in a simulated cell whose camera is mounted at ``T_hand_cam_true``;
    ``board_known``: cvfd is told where the board lies (as on the simulator), else it
    finds it from the ready pose (as on the real cell)."""
    session = SimSession.build(seed=3, T_hand_cam=T_hand_cam_true)
    T_board = add_calibration_board(session.workcell.world, BOARD)
    cell = CellModel(session.model, panel_obstacles(session.workcell.spec) + CellConfig().obstacles())
    return calibrate_hand_eye(
        session.robot,
        CameraWithoutHandEye(session.camera),
        session.model,
        BOARD,
        T_hand_cam_configured,
        SIM,
        cell=cell,
        T_base_board_expected=T_board if board_known else None,
    )


@pytest.fixture(scope="module")
def right_config():
    return _calibrate(DEFAULT_T_HAND_CAM, DEFAULT_T_HAND_CAM, board_known=False)


@pytest.fixture(scope="module")
def wrong_config():
    return _calibrate(DEFAULT_T_HAND_CAM, DEFAULT_T_HAND_CAM * WRONG_BY, board_known=True)


def _assert_recovers(result, truth):
    dt, dr = pose_difference(result.T_hand_cam, truth)
    assert dt < TOLERANCE_M and dr < TOLERANCE_RAD, f"{dt * 1e3:.3f} mm, {math.degrees(dr):.3f} deg off"
    for m in result.methods:
        if m.method in RELIABLE:
            dt, dr = pose_difference(m.T_hand_cam, truth)
            assert dt < TOLERANCE_M and dr < TOLERANCE_RAD, m.method


def test_recovers_the_simulators_hand_eye_without_knowing_where_the_board_is(right_config):
    r = right_config
    assert r.n_poses == SIM.n_poses and r.method == SIM.method
    _assert_recovers(r, DEFAULT_T_HAND_CAM)
    assert r.problems(SIM) == []  # good enough to write
    assert r.rotation_spread_rad[1] > SIM.min_rotation_spread_rad


def test_recovers_the_truth_when_the_configured_hand_eye_is_wrong(wrong_config):
    r = wrong_config
    _assert_recovers(r, DEFAULT_T_HAND_CAM)
    dt, dr = r.change_from_configured()
    off_t, off_r = pose_difference(DEFAULT_T_HAND_CAM * WRONG_BY, DEFAULT_T_HAND_CAM)
    assert abs(dt - off_t) < TOLERANCE_M and abs(dr - off_r) < TOLERANCE_RAD
    # The configured value's error shows in the board's spread: it does not survive the solution.
    assert r.residuals.translation_rms_m < 0.2 * off_t


def test_residuals_expose_a_wrong_hand_eye(wrong_config):
    from cvfd.calibration.hand_eye import residuals

    samples = list(wrong_config.samples)
    good = residuals(samples, wrong_config.T_hand_cam, CAMERA, BOARD)
    bad = residuals(samples, wrong_config.T_hand_cam_configured, CAMERA, BOARD)
    assert bad.translation_rms_m > 5 * good.translation_rms_m
    assert bad.reprojection_rms_px > 5 * good.reprojection_rms_px


def test_too_few_views_with_a_board_are_refused(wrong_config):
    few = list(wrong_config.samples[: SIM.min_poses - 1])
    with pytest.raises(PerceptionError, match="at least 10"):
        calibrate_from_samples(few, CAMERA, BOARD, SIM)


def test_no_board_in_view_is_refused_before_anything_moves(panda):
    session = SimSession.build(seed=3)  # no board in this cell
    q0 = session.robot.state().q.copy()
    with pytest.raises(PerceptionError, match="not in view"):
        calibrate_hand_eye(session.robot, session.camera, panda, BOARD, DEFAULT_T_HAND_CAM, SIM)
    assert np.array_equal(session.robot.state().q, q0)


# --------------------------------------------------------------------------- synthetic views

T_BASE_BOARD = pin.SE3(pin.utils.rotate("x", math.pi), np.array([0.3, -0.1, 0.15]))
X_TRUE = pin.SE3(pin.utils.rotate("z", -math.pi / 2) @ pin.utils.rotate("x", 0.05), np.array([0.06, 0.01, 0.04]))


def _synthetic_samples(rotations: list[np.ndarray]) -> list[HandEyeSample]:
    """Exact views of the board: cameras 0.35 m in front of it, turned by ``rotations``."""
    points = np.asarray(BOARD.cv_board().getChessboardCorners(), dtype=float)
    centre = T_BASE_BOARD * pin.SE3(np.eye(3), BOARD.centre_board_m)
    out = []
    for R in rotations:
        T_base_cam = centre * pin.SE3(R, np.zeros(3)) * pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.35]))
        T_cam_board = T_base_cam.inverse() * T_BASE_BOARD
        obs = BoardObservation(T_cam_board, project_points(CAMERA, T_cam_board, points), points, 0.0)
        out.append(HandEyeSample(np.zeros(7), T_base_cam * X_TRUE.inverse(), obs))
    return out


def test_synthetic_views_give_the_exact_hand_eye():
    rng = np.random.default_rng(0)
    rotations = [pin.exp3(rng.normal(0.0, 0.3, 3)) for _ in range(12)]
    result = calibrate_from_samples(_synthetic_samples(rotations), CAMERA, BOARD, SIM)
    dt, dr = pose_difference(result.T_hand_cam, X_TRUE)
    assert dt < 1e-6 and dr < 1e-6
    assert result.residuals.reprojection_rms_px < 1e-3
    assert pose_difference(result.residuals.T_base_board, T_BASE_BOARD)[0] < 1e-6


def test_rotations_about_one_axis_are_refused():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rotations = [pin.exp3(a * axis) for a in np.radians(np.linspace(-30.0, 30.0, 12))]
    with pytest.raises(DataError, match="degenerate"):
        calibrate_from_samples(_synthetic_samples(rotations), CAMERA, BOARD, SIM)


def test_board_spec_parsing():
    assert BoardSpec.parse("9x7,0.025,0.018,DICT_5X5_100") == BoardSpec(9, 7, 0.025, 0.018, "DICT_5X5_100")
    assert BoardSpec.parse(str(BOARD)) == BOARD
    for bad in ("7x5", "7x5,0.03,0.04", "7x5,0.03,0.02,DICT_NOPE", "2x5,0.03,0.02", "15x15,0.03,0.02,DICT_4X4_50"):
        with pytest.raises(ConfigError):
            BoardSpec.parse(bad)


def test_board_texture_is_the_print():
    tex = board_texture(BOARD)
    s = BOARD.square_m
    # OpenCV's pattern: the first square (top left) black, its right neighbour white with
    # a marker, whose white border ring lies just inside the square's edge.
    on, rgb = tex.albedo_at(
        np.array(
            [
                [s / 2, s / 2, 0.0],
                [1.5 * s, 0.06 * s, 0.0],
                [-0.5 * s, s, 0.0],
                [s / 2, s / 2, 0.003],
                [-5 * s, 0.0, 0.0],
            ]
        )
    )
    assert on.tolist() == [True, True, True, False, False]
    assert rgb[0, 0] == pytest.approx(PRINT_BLACK, abs=0.01)
    assert rgb[1, 0] == pytest.approx(PRINT_WHITE, abs=0.01) and rgb[2, 0] == pytest.approx(PRINT_WHITE, abs=0.01)


# --------------------------------------------------------------------------- writing


@pytest.fixture
def config_file(tmp_path):
    path = tmp_path / "cvfd.toml"
    path.write_text(DEFAULT_CONFIG_PATH.read_text())
    return path


def test_write_replaces_the_hand_eye_and_keeps_a_backup(config_file, right_config):
    old = config_file.read_text()
    backup = write_result(config_file, right_config, SIM, validate=load_config)
    assert backup.parent == config_file.parent and backup.read_text() == old
    cfg = load_config(config_file)
    dt, dr = pose_difference(cfg.hal.T_hand_cam, right_config.T_hand_cam)
    assert dt < 1e-6 and dr < 1e-6
    # Every other setting as before; one comment line more, with the residual.
    before = load_config(DEFAULT_CONFIG_PATH)
    assert cfg.planning == before.planning and cfg.cell == before.cell and cfg.hal.robot == before.hal.robot
    new_lines, old_lines = config_file.read_text().splitlines(), old.splitlines()
    assert len(new_lines) == len(old_lines) + 1
    stamp = [line for line in new_lines if line.startswith("# hand-eye calibrated")]
    assert len(stamp) == 1 and "park, 12 views" in stamp[0]
    # A second calibration replaces the stamp and keeps the first file as another backup.
    backup2 = write_result(config_file, right_config, SIM)
    assert backup2 != backup and backup.read_text() == old
    assert len(config_file.read_text().splitlines()) == len(new_lines)


def test_write_refuses_a_residual_above_the_threshold(config_file, right_config):
    strict = HandEyeConfig(max_translation_spread_m=1e-9)
    old = config_file.read_text()
    with pytest.raises(DataError, match="not good enough"):
        write_result(config_file, right_config, strict)
    assert config_file.read_text() == old and list(config_file.parent.iterdir()) == [config_file]
    write_result(config_file, right_config, strict, force=True)
    assert config_file.read_text() != old


def test_write_refuses_a_hal_table_without_the_keys(tmp_path):
    path = tmp_path / "partial.toml"
    text = '[hal]\nrobot = "sim"\nhand_eye_position_m = [0.06, 0.0, 0.04]\n'
    path.write_text(text)
    with pytest.raises(ConfigError, match="hand_eye_quaternion"):
        write_hand_eye(path, DEFAULT_T_HAND_CAM, "test")
    assert path.read_text() == text and list(tmp_path.iterdir()) == [path]


def test_failed_validation_leaves_the_file(config_file):
    old = config_file.read_text()

    def refuse(_):
        raise ConfigError("no")

    with pytest.raises(ConfigError):
        write_hand_eye(config_file, DEFAULT_T_HAND_CAM * WRONG_BY, "test", validate=refuse)
    assert config_file.read_text() == old
    assert sorted(p.name for p in config_file.parent.iterdir()) == ["cvfd.toml"]


def test_cli_on_the_simulator_finds_a_mounting_error_and_writes_it(config_file, capsys):
    assert (
        main(["calibrate", "hand-eye", "--config", str(config_file), "--sim-mount-error", "5,2", "--json", "--write"])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert doc["acceptable"] and doc["n_poses"] == 12 and set(doc["methods"]) >= set(RELIABLE)
    assert doc["change_from_configured"]["translation_mm"] == pytest.approx(5.0, abs=1.0)
    assert doc["change_from_configured"]["rotation_deg"] == pytest.approx(2.0, abs=0.5)
    written = load_config(config_file).hal.T_hand_cam
    assert pose_difference(written, load_config(DEFAULT_CONFIG_PATH).hal.T_hand_cam)[0] > 0.004


def test_cli_refuses_write_without_a_file_and_too_few_poses(capsys):
    assert main(["calibrate", "hand-eye", "--write"]) == 3
    assert "--write needs --config" in capsys.readouterr().err
    assert main(["calibrate", "hand-eye", "--poses", "4"]) == 3
    assert "at least 10" in capsys.readouterr().err
