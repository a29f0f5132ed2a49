import pytest

from cvfd.config import DEFAULT_CONFIG_PATH, load_config
from cvfd.errors import ConfigError


def test_shipped_default_config_loads():
    cfg = load_config(DEFAULT_CONFIG_PATH)
    assert cfg.skill.segmentation.position_tolerance_m == 0.010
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
        ("[daemon]\nmax_retakes = 11\n", "max_retakes"),
        ("[daemon]\nwatchdog_period_s = 0\n", "watchdog_period_s"),
        ("[daemon]\nstore = 'x'\n", "unknown option"),
        ("[cell]\nsapling_tray_position_m = [0.4, 0.1]\n", "sapling_tray_position_m"),
        ("[cell]\nsapling_rows = 0\n", "sapling_rows"),
        ("[zenoh]\nprefix = 'cvf/*/ws0'\n", "prefix"),
        ("[zenoh]\nmode = 'client'\n", "router_endpoints"),
        ("[zenoh]\nheartbeat_s = 'often'\n", "heartbeat_s"),
        ("[gripper]\ngrasp_speed_m_s = 0.5\n", "grasp_speed_m_s"),
        ("[gripper]\nrelease_clearance_m = -0.01\n", "release_clearance_m"),
        ("[hal]\nsim_real_time_factor = -1.0\n", "sim_real_time_factor"),
        ("[planning]\ngoal_self_motion_rad = -0.5\n", "goal_self_motion_rad"),
        ("[daemon]\nlook_self_motion_rad = 4.0\n", "look_self_motion_rad"),
    ],
)
def test_bad_config_is_a_config_error_naming_the_key(tmp_path, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message) as e:
        load_config(f)
    assert str(f) in str(e.value)


def _defaults_differing_from(cls, table: dict, where: str) -> list[str]:
    """Keys of the TOML ``table`` whose value is not the default of ``cls``'s field."""
    import dataclasses

    out = []
    for f in dataclasses.fields(cls):
        if f.name not in table:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        value = table[f.name]
        if dataclasses.is_dataclass(default):
            out += _defaults_differing_from(type(default), value, f"{where}.{f.name}")
            continue
        same = list(default) == value if isinstance(default, (tuple, list)) else default == value
        if not same:
            out.append(f"{where}.{f.name}: the file says {value!r}, the code's default is {default!r}")
    return out


def test_shipped_file_and_code_defaults_agree_key_by_key():
    """Issue 14.6: one source for defaults. A key the file sets is the code's default, so
    a file that leaves a section out gets what config/cvfd.toml documents."""
    from cvfd.config import CvfdConfig, _SECTIONS
    from cvfd.typed_config import read_toml

    doc = read_toml(DEFAULT_CONFIG_PATH, "configuration")
    differing = [
        line
        for section, (_, cls) in _SECTIONS.items()
        for line in _defaults_differing_from(cls, doc.get(section, {}), f"[{section}]")
    ]
    assert not differing, "\n".join(differing)
    assert load_config(DEFAULT_CONFIG_PATH) == CvfdConfig()


def test_a_file_without_time_scaling_runs_at_the_documented_speed(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[segmentation]\nposition_tolerance_m = 0.012\n")
    shipped = load_config(DEFAULT_CONFIG_PATH).time_scaling.speed_factor
    assert load_config(f).time_scaling.speed_factor == shipped == 0.5


def test_cell_geometry_agrees_with_the_simulated_workcell():
    """What cvfd is commissioned with (the [cell] section) is where the simulator puts
    the trays: the daemon's pod poses are the simulated tray's cells."""
    import numpy as np

    from cvfd.daemon.settings import CellConfig
    from sim_backend.workcell import Workcell

    wc, cell = Workcell.build(seed=0), CellConfig()
    assert cell.n_pod_cells == wc.sapling_tray.n_cells
    for k in range(cell.n_pod_cells):
        assert np.allclose(cell.T_base_pod(k).homogeneous, wc.sapling_tray.cell_pose(k).homogeneous)
    assert np.allclose(cell.T_base_collection_tray.homogeneous, wc.T_base_collection_tray.homogeneous)
    from sim_backend.objects import POD_HEIGHT_M, POD_SEATED_DEPTH_M, POD_TOP_WIDTH_M

    assert cell.pod_seated_depth_m == POD_SEATED_DEPTH_M  # where the camera looks for a seated pod
    assert cell.pod_size_m == (POD_TOP_WIDTH_M, POD_HEIGHT_M)  # what the tray's pods and the held one are
    with pytest.raises(Exception, match="cells 0"):
        cell.T_base_pod(cell.n_pod_cells)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_hal_section_builds_simulated_devices(tmp_path):
    from cvfd.hal import Camera, Gripper, Robot
    from cvfd.wiring import build_devices

    cfg = load_config(DEFAULT_CONFIG_PATH)
    devices = build_devices(cfg.hal)
    assert isinstance(devices.robot, Robot) and isinstance(devices.gripper, Gripper)
    assert isinstance(devices.camera, Camera)
    assert devices.camera.T_hand_cam.isApprox(cfg.hal.T_hand_cam)
    frame = devices.camera.capture()
    assert frame.depth_m.shape == (frame.intrinsics.height, frame.intrinsics.width)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[hal]\nrobot = 'kuka'\n", "no such backend"),
        ("[hal]\nhand_eye_quaternion = [0, 0, 0, 2]\n", "unit norm"),
        ("[hal]\nrobot = 'franka'\n", "mix the simulator and the real cell"),
        ("[hal]\nrobot = 'franka'\ngripper = 'franka'\ncamera = 'realsense'\n", "robot_ip"),
        ("[hal]\nfranka = 3\n", r"\[hal\]\.franka: expected a table"),
        ("[hal.franka]\nrobot_adress = '172.16.0.2'\n", "unknown option.*robot_adress"),
        ("[hal.realsense]\nfps = 60\n", "fps"),
        ("[hal]\nrobot = 'franka'\ngripper = 'franka'\ncamera = 'sim-link'\n", "robot_ip"),
        (
            "[hal]\nrobot = 'franka'\ngripper = 'franka'\ncamera = 'sim-link'\nsim_link_address = '127.0.0.1'\n"
            "[hal.franka]\nrobot_ip = '127.0.0.1'\n",
            "host:port",
        ),
        (
            "[hal]\nrobot = 'franka'\ngripper = 'franka'\ncamera = 'realsense'\n[hal.franka]\nrobot_ip = '172.16.0.2'\n"
            "max_speed_factor = 0.3\n[hal.realsense]\nserial = '012345678901'\n[time_scaling]\nspeed_factor = 0.5\n",
            r"speed_factor = 0.5 is above \[hal.franka\] max_speed_factor = 0.3",
        ),
    ],
)
def test_bad_hal_config(tmp_path, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(f)


def test_real_cell_config_reads_its_device_tables_without_the_drivers(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        "[hal]\nrobot = 'franka'\ngripper = 'franka'\ncamera = 'realsense'\n"
        "[hal.franka]\nrobot_ip = '172.16.0.2'\n[hal.realsense]\nserial = '012345678901'\n"
    )
    hal = load_config(f).hal
    assert hal.cell == "real"
    assert hal.franka.robot_ip == "172.16.0.2" and hal.realsense.serial == "012345678901"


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


def test_real_cell_without_a_robot_is_a_typed_error_naming_what_to_do(tmp_path):
    """Nothing listens on this machine's FCI port: the factory says so (no traceback)."""
    pytest.importorskip("panda_py")
    from cvfd.errors import CommunicationError
    from cvfd.wiring import build_devices

    f = tmp_path / "c.toml"
    f.write_text(
        "[hal]\nrobot = 'franka'\ngripper = 'franka'\ncamera = 'realsense'\n[hal.franka]\nrobot_ip = '127.0.0.1'\n"
    )
    with pytest.raises(CommunicationError, match="FCI"):
        build_devices(load_config(f).hal)
