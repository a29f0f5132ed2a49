import pytest

from cvfd.config import DEFAULT_CONFIG_PATH, load_config
from cvfd.errors import ConfigError


def test_shipped_default_config_loads():
    cfg = load_config(DEFAULT_CONFIG_PATH)
    assert cfg.skill.segmentation.position_tolerance_m == 0.015
    assert cfg.skill.roi.radius_m == 0.30
    assert 0 < cfg.time_scaling.speed_factor <= 1


@pytest.mark.parametrize(
    "text, message",
    [
        ("[segmentation]\nposition_tolerance_m = 'big'\n", "position_tolerance_m"),
        ("[segmentation]\nboundary = 'middle'\n", "boundary"),
        ("[roi]\nradius = 0.3\n", "unknown option"),
        ("[planing]\n", "unknown section"),
        ("[roi]\nradius_m = -1.0\n", "must be > 0"),
        ("[time_scaling]\nspeed_factor = 2.0\n", "speed_factor"),
        ("[roi\n", "not valid TOML"),
    ],
)
def test_bad_config_is_a_config_error_naming_the_key(tmp_path, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message) as e:
        load_config(f)
    assert str(f) in str(e.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_hal_section_builds_simulated_devices(tmp_path):
    from cvfd.hal import Camera, Gripper, Robot
    from cvfd.hal.factory import build_devices

    cfg = load_config(DEFAULT_CONFIG_PATH)
    devices = build_devices(cfg.hal)
    assert isinstance(devices.robot, Robot) and isinstance(devices.gripper, Gripper)
    assert isinstance(devices.camera, Camera)
    assert devices.camera.T_hand_cam.isApprox(cfg.hal.T_hand_cam)
    frame = devices.camera.capture()
    assert frame.depth_m.shape == (frame.intrinsics.height, frame.intrinsics.width)


@pytest.mark.parametrize("text, message", [
    ("[hal]\nrobot = 'kuka'\n", "no such backend"),
    ("[hal]\nhand_eye_quaternion = [0, 0, 0, 2]\n", "unit norm"),
])
def test_bad_hal_config(tmp_path, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(f)


def test_perception_section_picks_the_segmenter(tmp_path):
    from cvfd.perception.classical import ClassicalSegmenter
    from cvfd.perception.segmenters import build_segmenter

    assert isinstance(build_segmenter(load_config(DEFAULT_CONFIG_PATH).perception), ClassicalSegmenter)
    f = tmp_path / "c.toml"
    f.write_text("[perception]\nsegmenter = 'sam'\n")
    with pytest.raises(ConfigError, match="sam_checkpoint"):
        load_config(f)
    f.write_text(f"[perception]\nsegmenter = 'sam'\nsam_checkpoint = '{tmp_path / 'missing.pth'}'\n")
    with pytest.raises(ConfigError, match="missing.pth"):
        build_segmenter(load_config(f).perception)
