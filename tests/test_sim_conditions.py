"""What goes wrong in a real cell, set in ``[hal.sim]``: the options, and what the simulated
cell does with them (camera mount, pods in the tray, dropped and slipping pods), and where a
released pod comes to rest (seated, on the rim, fallen). Sessions are driven through the
robot and gripper directly: no daemon."""

from dataclasses import fields
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin
import pytest

from cvfd.config import load_config
from cvfd.errors import ConfigError
from cvfd.wiring import build_devices
from cvfd.hal.factory import HalConfig
from cvfd.hal.sim_conditions import MAX_POD_POSITION_SIGMA_M, SimConditions
from cvfd.hal.types import JointTrajectory
from cvfd.planning.robot_model import Q_READY
from sim_backend.conditions import SLIP_CLIP_SIGMAS, mount_error_pose, panel_arrival
from sim_backend.judge import Failure, judge_transplant
from sim_backend.objects import (
    COLLECTION_TRAY_WALL_M,
    POCKET_CLEARANCE_M,
    POCKET_WALL_GAP_M,
    POD_BOTTOM_WIDTH_M,
    POD_HEIGHT_M,
    T_slot_pod_seated,
)
from sim_backend.panel_world import PanelArrival
from sim_backend.session import DEFAULT_T_HAND_CAM, SimSession
from sim_backend.workcell import Workcell

ROOT = Path(__file__).resolve().parents[1]
#: A pod held as the farmer holds it: hand pointing down, its top 8 mm above the TCP
#: (the TCP is 103.4 mm along the hand's z), its axis against the hand's z.
T_HAND_POD = pin.SE3(pin.utils.rotate("x", np.pi), np.array([0.0, 0.0, 0.1034 - 0.008]))
SLOT = (1, 2)  # 30 mm bore at 45 deg


def _hold(session: SimSession, pod: str, T_base_pod: pin.SE3 | None = None) -> None:
    """Put ``pod`` between the open fingers and grasp it; with ``T_base_pod``, then move it
    in the hand to there (a test's way of letting go of a pod at a chosen pose)."""
    T_base_hand = session.robot.T_base_hand()
    session.workcell.world.move(pod, T_base_hand * T_HAND_POD)
    assert session.gripper.grasp(0.015, 0.05, 20.0, 0.005, 0.005).held
    if T_base_pod is not None:
        session.robot.attach(pod, T_base_hand.inverse() * T_base_pod)


def _let_go(session: SimSession) -> None:
    session.gripper.move(session.gripper.max_width_m)


def _turn_base(session: SimSession, angle_rad: float = 0.3, duration_s: float = 1.0) -> JointTrajectory:
    """A minimum-jerk turn of joint 1 from where the arm is (well within the limits)."""
    n = int(round(duration_s / 1e-3)) + 1
    tau = np.linspace(0.0, 1.0, n)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    ds = 30 * tau**2 * (1 - tau) ** 2 / duration_s
    q0 = session.robot.state().q
    q = np.repeat(q0[None], n, axis=0)
    dq = np.zeros_like(q)
    q[:, 0] += angle_rad * s
    dq[:, 0] = angle_rad * ds
    return JointTrajectory(np.arange(n) * 1e-3, q, dq)


@pytest.fixture(scope="module")
def session() -> SimSession:
    """A cell with the default conditions (for the rest positions of released pods)."""
    return SimSession.build(seed=0)


# --- the options ------------------------------------------------------------------------------
BAD_VALUES = [
    ("conveyor_position_error_m", "-0.001"),
    ("conveyor_position_error_m", "0.2"),
    ("conveyor_position_error_m", "nan"),
    ("conveyor_yaw_error_deg", "11.0"),
    ("conveyor_yaw_error_deg", "'2'"),
    ("tube_spacing_sigma_m", "0.01"),
    ("slot_height_sigma_m", "-0.001"),
    ("slot_angle_sigma_deg", "4.0"),
    ("slot_azimuth_sigma_deg", "inf"),
    ("camera_mount_error_m", "[0.03, 0.0, 0.0]"),
    ("camera_mount_error_m", "[0.001, 0.0]"),
    ("camera_mount_error_m", "['a', 0.0, 0.0]"),
    ("camera_mount_error_m", "0.001"),
    ("camera_mount_error_deg", "[8.0, 8.0, 0.0]"),
    ("camera_mount_error_deg", "[nan, 0.0, 0.0]"),
    ("camera_mount_error_after_grasps", "-1"),
    ("camera_mount_error_after_grasps", "1.5"),
    ("camera_mount_error_after_grasps", "true"),
    ("pod_position_sigma_m", "0.003"),
    ("pod_drop_probability", "1.5"),
    ("pod_drop_probability", "-0.1"),
    ("grasp_slip_sigma_m", "0.01"),
    ("grasp_slip_sigma_m", "-1e-4"),
]


@pytest.mark.parametrize("key, value", BAD_VALUES)
def test_a_bad_hal_sim_option_is_a_config_error_naming_the_key(tmp_path, key, value):
    f = tmp_path / "c.toml"
    f.write_text(f"[hal.sim]\n{key} = {value}\n")
    with pytest.raises(ConfigError, match=rf"hal.*sim.*{key}") as e:
        load_config(f)
    assert str(f) in str(e.value)


def test_every_hal_sim_option_is_checked_and_an_unknown_one_refused(tmp_path):
    assert {f.name for f in fields(SimConditions)} == {k for k, _ in BAD_VALUES}  # each has a bad value above
    bad = tmp_path / "c.toml"
    bad.write_text("[hal.sim]\npod_drop_chance = 0.1\n")
    with pytest.raises(ConfigError, match="unknown option"):
        load_config(bad)
    good = tmp_path / "g.toml"
    good.write_text(
        "[hal.sim]\ncamera_mount_error_m = [0.01, 0, -0.005]\ncamera_mount_error_deg = [0, 3, 0]\n"
        "camera_mount_error_after_grasps = 4\npod_drop_probability = 1\ngrasp_slip_sigma_m = 0.002\n"
    )
    c = load_config(good).hal.sim
    assert c.camera_mount_error_m == (0.01, 0.0, -0.005) and c.camera_mount_error_after_grasps == 4
    assert c.pod_drop_probability == 1.0 and c.has_mount_error


def test_defaults_are_todays_panel_arrival_and_the_shipped_file():
    assert panel_arrival(SimConditions()) == PanelArrival()
    assert load_config(ROOT / "config" / "cvfd.toml").hal.sim == SimConditions() == HalConfig().sim
    assert not SimConditions().has_mount_error
    assert MAX_POD_POSITION_SIGMA_M == POCKET_CLEARANCE_M
    # The world a session builds is the one it built before [hal.sim] existed: the same
    # arrival for a seed (the pods' scatter draws from a stream of its own).
    exact = Workcell.build(seed=5)
    scattered = Workcell.build(seed=5, arrival=panel_arrival(SimConditions()), pod_position_sigma_m=0.0005)
    for sid in exact.slot_ids():
        assert exact.slot_pose(sid).isApprox(scattered.slot_pose(sid), 1e-12)


def test_conditions_map_onto_the_arrival_in_radians():
    c = SimConditions(conveyor_position_error_m=0.02, conveyor_yaw_error_deg=5.0, slot_angle_sigma_deg=3.0)
    a = panel_arrival(c)
    assert a.position_error_m == 0.02 and a.yaw_error_rad == pytest.approx(np.radians(5.0))
    assert a.slot_angle_sigma_rad == pytest.approx(np.radians(3.0))


# --- the camera's mount ------------------------------------------------------------------------
def test_the_camera_renders_from_its_true_pose_and_reports_the_calibrated_one():
    c = SimConditions(camera_mount_error_m=(0.004, -0.002, 0.003), camera_mount_error_deg=(1.0, 0.0, -2.0))
    hal = HalConfig(sim=c, sim_camera_noise=False)
    devices = build_devices(hal)
    camera = devices.camera
    T_error = mount_error_pose(c)
    assert np.allclose(T_error.translation, [0.004, -0.002, 0.003])
    assert np.degrees(np.linalg.norm(pin.log3(T_error.rotation))) == pytest.approx(np.hypot(1.0, 2.0))
    assert camera.T_hand_cam.isApprox(hal.T_hand_cam, 1e-12)  # what cvfd reads: the calibration
    assert camera.T_hand_cam_true.isApprox(hal.T_hand_cam * T_error, 1e-12)
    frame = camera.capture()
    T_base_hand = devices.sim.robot.T_base_hand()
    true_depth, _ = camera.render_truth(T_base_hand * hal.T_hand_cam * T_error)
    calibrated_depth, _ = camera.render_truth(T_base_hand * hal.T_hand_cam)
    seen = frame.depth_m > 0
    assert seen.mean() > 0.5
    assert np.abs(frame.depth_m[seen] - true_depth[seen]).max() < 1e-6
    assert np.abs(frame.depth_m[seen] - calibrated_depth[seen]).max() > 0.002


def test_a_mount_knocked_after_the_nth_held_grasp():
    c = SimConditions(camera_mount_error_m=(0.0, 0.005, 0.0), camera_mount_error_after_grasps=2)
    s = SimSession.build(seed=0, conditions=c)
    assert s.camera.T_hand_cam_true.isApprox(DEFAULT_T_HAND_CAM, 1e-12)
    assert not s.gripper.grasp(0.015).held  # nothing between the fingers: does not count
    _let_go(s)
    _hold(s, s.pod_name(0))
    _let_go(s)
    assert s.conditions.held_grasps == 1 and s.camera.mount_error.isIdentity()
    _hold(s, s.pod_name(1))
    assert s.conditions.held_grasps == 2 and s.conditions.mount_knocked_at_s is not None
    assert s.camera.T_hand_cam_true.isApprox(DEFAULT_T_HAND_CAM * mount_error_pose(c), 1e-12)
    assert s.camera.T_hand_cam.isApprox(DEFAULT_T_HAND_CAM, 1e-12)


# --- pods in the sapling tray ------------------------------------------------------------------
@pytest.mark.parametrize("sigma_m", [0.0005, MAX_POD_POSITION_SIGMA_M])
def test_pods_are_scattered_inside_their_pockets(sigma_m):
    wc = Workcell.build(seed=2, pod_position_sigma_m=sigma_m)
    tray, tray_obj = wc.sapling_tray, wc.world.objects["sapling_tray"]
    offsets = np.array([tray.pod_offsets_m[i] for i in range(tray.n_cells)])
    assert np.all(np.abs(offsets) < POCKET_CLEARANCE_M) and np.std(offsets) > sigma_m / 3
    if sigma_m < POCKET_CLEARANCE_M / 3:
        assert len(np.unique(offsets)) == offsets.size  # Gaussian, not clipped
    else:  # clipped at the pocket's wall (less a hair, so that the pod does not touch it)
        assert np.abs(offsets).max() == pytest.approx(POCKET_CLEARANCE_M - POCKET_WALL_GAP_M)
    req = coal.CollisionRequest()
    for i in range(tray.n_cells):
        T = wc.world.objects[tray.pod_name(i)].T_base_obj
        nominal = tray.cell_pose(i)
        assert np.allclose((nominal.inverse() * T).translation, [*offsets[i], 0.0])
        res = coal.CollisionResult()
        coal.collide(
            wc.world.objects[tray.pod_name(i)].coal_geometry(),
            coal.Transform3s(T.rotation, T.translation),
            tray_obj.coal_geometry(),
            coal.Transform3s(tray_obj.T_base_obj.rotation, tray_obj.T_base_obj.translation),
            req,
            res,
        )
        assert not res.isCollision(), i
    again = Workcell.build(seed=2, pod_position_sigma_m=sigma_m)
    assert np.array_equal(offsets, np.array(again.sapling_tray.pod_offsets_m))


# --- pods that fall out of the fingers, or slip in them ----------------------------------------
def test_a_dropped_pod_falls_to_the_table_and_the_fingers_close():
    s = SimSession.build(seed=0, conditions=SimConditions(pod_drop_probability=1.0))
    pod = s.pod_name(3)
    _hold(s, pod)
    assert s.gripper.width() == pytest.approx(0.015, abs=1e-3)
    n0 = len(s.robot.executions)
    traj = _turn_base(s)
    result = s.robot.execute(traj)
    assert result.completed  # the arm does not notice
    record = s.robot.executions[-1]
    assert s.gripper.held_objects() == () and s.workcell.world.objects[pod].attached_to is None
    assert s.gripper.width() == pytest.approx(0.0, abs=1e-6)  # what cvfd can see
    ((t_drop, name),) = s.conditions.drops
    assert name == pod and record.t_start_s <= t_drop <= record.t_end_s
    T = s.workcell.world.objects[pod].T_base_obj
    assert s.physics.pod_checks[pod]["rest"] == "fell"
    assert T.translation[2] == pytest.approx(s.workcell.layout.table_top_z_m + POD_HEIGHT_M)
    assert np.allclose(T.rotation[:, 2], [0.0, 0.0, 1.0])  # upright
    # below where it was when it slipped out: on the hand's path
    centres = np.array(
        [(s.robot.hand_pose_at(q) * T_HAND_POD).act(np.array([0.0, 0.0, -POD_HEIGHT_M / 2])) for q in record.q[::10]]
    )
    assert np.min(np.linalg.norm(centres[:, :2] - T.translation[:2], axis=1)) < 0.003
    verdict = judge_transplant(s.physics, SLOT, pod, s.robot.executions[n0:])
    assert Failure.POD_NOT_INSERTED in verdict.failures
    # the next grasp's pod is lost only in the first execution after it; opening is harmless
    _let_go(s)


def test_grasp_slip_shifts_the_pod_along_the_hand_z_and_it_rides_through_an_execution():
    s = SimSession.build(seed=0, conditions=SimConditions(grasp_slip_sigma_m=0.003))
    pod = s.pod_name(4)
    slips = []
    for _ in range(8):
        _hold(s, pod)
        slip = s.conditions.slips_m[pod]
        slips.append(slip)
        T_hand_pod = s.robot.attached_objects()[pod]
        # along the hand's z only, relative to where the fingers closed on it
        assert np.allclose(T_hand_pod.rotation, T_HAND_POD.rotation)
        assert np.allclose(T_hand_pod.translation - T_HAND_POD.translation, [0.0, 0.0, slip], atol=1e-9)
        assert abs(slip) <= SLIP_CLIP_SIGMAS * 0.003 + 1e-12
        # the pads still hold it
        z = np.asarray(s.workcell.world.objects[pod].mesh.vertices) @ T_hand_pod.rotation[2] + T_hand_pod.translation[2]
        lo, hi = s.robot.config.fingers.pad_z_range_m
        assert min(z.max(), hi) - max(z.min(), lo) >= 0.005 - 1e-9
        _let_go(s)
    assert np.std(slips) > 0.001 and len(set(slips)) == len(slips)
    _hold(s, pod)
    assert s.robot.execute(_turn_base(s)).completed
    assert s.gripper.held_objects() == (pod,) and not s.conditions.drops
    assert s.gripper.width() == pytest.approx(0.015, abs=1e-3)


# --- where a released pod comes to rest --------------------------------------------------------
def _pod_at_slot(session, sid, bottom_in_slot, tilt_rad: float = 0.0) -> pin.SE3:
    """``T_base_pod`` of a pod whose lower face's centre is at ``bottom_in_slot`` (slot
    frame), axis along the slot's (tilted by ``tilt_rad`` about the slot's x)."""
    R = pin.utils.rotate("x", tilt_rad) @ T_slot_pod_seated().rotation
    top = np.asarray(bottom_in_slot, dtype=float) - R @ np.array([0.0, 0.0, -POD_HEIGHT_M])
    return session.workcell.slot_pose(sid) * pin.SE3(R, top)


@pytest.mark.parametrize(
    "name, bottom, tilt_deg",
    [
        ("off centre, just in", (0.009, 0.0, 0.003), 0.0),
        ("off centre, in front of the mouth", (0.0, -0.010, -0.020), 0.0),
        ("on the axis, not deep enough", (0.0, 0.0, 0.004), 0.0),
        ("deep but tilted", (0.002, 0.0, 0.015), 15.0),
    ],
)
def test_a_pod_let_go_at_a_slot_mouth_but_not_seated_rests_on_the_rim(session, name, bottom, tilt_deg):
    pod = session.pod_name(5)
    n0 = len(session.robot.executions)
    _hold(session, pod, _pod_at_slot(session, SLOT, bottom, np.radians(tilt_deg)))
    _let_go(session)
    check = session.physics.pod_checks[pod]
    assert check["rest"] == "on_rim" and check["slot"] == SLOT, check
    assert pod not in session.physics.seated
    T_slot_pod = session.workcell.slot_pose(SLOT).inverse() * session.workcell.world.objects[pod].T_base_obj
    lower = T_slot_pod.act(np.array([0.0, 0.0, -POD_HEIGHT_M]))
    assert lower[2] == pytest.approx(0.0, abs=1e-9)  # on the mouth plane
    assert np.allclose(T_slot_pod.rotation @ [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])  # along the axis, top out
    assert T_slot_pod.translation[2] == pytest.approx(-POD_HEIGHT_M)  # it sticks out by its height
    # Its radial offset is kept, but its lower end bears on the collar's face (no closer
    # in than the bore's radius less its half-diagonal: it would drop in).
    lip = session.workcell.spec.tube_of(SLOT).slot_diameter_m / 2 - POD_BOTTOM_WIDTH_M / np.sqrt(2)
    given, radial = np.hypot(*bottom[:2]), np.hypot(lower[0], lower[1])
    assert radial == pytest.approx(max(given, lip))
    if given > 0:
        assert np.allclose(lower[:2] / radial, np.asarray(bottom[:2]) / given)
    else:  # dead on the axis: towards the lower lip
        down = session.workcell.slot_pose(SLOT).rotation.T @ [0.0, 0.0, -1.0]
        assert lower[:2] @ down[:2] > 0.99 * radial * np.hypot(*down[:2])
    verdict = judge_transplant(session.physics, SLOT, pod, session.robot.executions[n0:])
    assert verdict.failures == (Failure.POD_NOT_INSERTED,), verdict.reason


def test_a_pod_let_go_in_the_bore_still_slides_into_its_seat(session):
    pod = session.pod_name(6)
    _hold(session, pod, _pod_at_slot(session, SLOT, (0.002, 0.001, 0.015)))
    _let_go(session)
    assert session.physics.pod_checks[pod]["rest"] == "seated" and session.physics.seated[pod] == SLOT
    T = session.workcell.world.objects[pod].T_base_obj
    assert T.isApprox(session.workcell.slot_pose(SLOT) * T_slot_pod_seated(), 1e-9)
    assert judge_transplant(session.physics, SLOT, pod, []).success
    # taken out and let go in the air, it is no longer seated
    session.robot.teleport(Q_READY)
    _hold(session, pod)
    _let_go(session)
    assert pod not in session.physics.seated and session.physics.pod_checks[pod]["rest"] == "fell"


def test_a_pod_let_go_in_the_air_falls_upright_to_the_table(session):
    pod = session.pod_name(7)
    tilted = session.robot.T_base_hand() * T_HAND_POD * pin.SE3(pin.utils.rotate("y", 0.4), np.zeros(3))
    _hold(session, pod, tilted)
    centre = tilted.act(np.array([0.0, 0.0, -POD_HEIGHT_M / 2]))
    _let_go(session)
    assert session.physics.pod_checks[pod]["rest"] == "fell"
    T = session.workcell.world.objects[pod].T_base_obj
    assert np.allclose(T.rotation[:, 2], [0.0, 0.0, 1.0])
    assert np.allclose(T.translation, [centre[0], centre[1], session.workcell.layout.table_top_z_m + POD_HEIGHT_M])
    judged = judge_transplant(session.physics, SLOT, pod, [])
    assert judged.failures == (Failure.POD_NOT_INSERTED,)


def test_a_pod_let_go_over_the_trays_lands_in_or_on_them(session):
    wc = session.workcell
    above = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.15]))
    pod = session.pod_name(8)
    _hold(session, pod, wc.T_base_collection_tray * above)
    _let_go(session)
    floor = wc.T_base_collection_tray.translation[2] - wc.layout.collection_tray_extents_m[2] + COLLECTION_TRAY_WALL_M
    assert wc.world.objects[pod].T_base_obj.translation[2] == pytest.approx(floor + POD_HEIGHT_M)
    pod = session.pod_name(9)
    between_cells = [wc.sapling_tray.pitch_x_m / 2, wc.sapling_tray.pitch_y_m / 2, 0.10]
    T_over_tray = wc.sapling_tray.T_base_tray * pin.SE3(np.eye(3), np.array(between_cells))
    _hold(session, pod, T_over_tray)
    _let_go(session)
    top = wc.sapling_tray.T_base_tray.translation[2] - 0.025  # POD_PROTRUSION_M below the pods' tops
    assert wc.world.objects[pod].T_base_obj.translation[2] == pytest.approx(top + POD_HEIGHT_M)
    assert session.physics.pod_checks[pod]["rest"] == "fell"


# --- cvfd sim --panel ----------------------------------------------------------------------------
SINGLE_TUBE = ROOT / "config" / "panels" / "single_tube_35mm.toml"


def test_sim_panel_puts_the_world_and_the_daemon_on_the_files_spec(tmp_path):
    from cvfd.cli import build_parser
    from cvfd.config import CvfdConfig
    from cvfd.cell.panel import load_panel_spec
    from cvfd.cli.sim import TEACH_SLOT, _panel_spec, _teach_slot

    assert build_parser().parse_args(["sim", "--panel", str(SINGLE_TUBE)]).panel == str(SINGLE_TUBE)
    config, name = _panel_spec(CvfdConfig(), SINGLE_TUBE)
    assert name == "single_tube_35mm" and Path(config.hal.sim_panel_spec) == SINGLE_TUBE
    assert config.daemon.panel_spec_path(name) == SINGLE_TUBE  # what the daemon loads for that name
    assert _panel_spec(CvfdConfig(), None) == (CvfdConfig(), "default")
    assert _teach_slot(load_panel_spec(SINGLE_TUBE)) == (0, 2)  # the middle of its one tube
    assert _teach_slot(load_panel_spec(ROOT / "config" / "panels" / "default.toml")) == TEACH_SLOT
    odd = tmp_path / "my panel.toml"
    odd.write_text(SINGLE_TUBE.read_text())
    with pytest.raises(ConfigError, match="file name"):
        _panel_spec(CvfdConfig(), odd)
    with pytest.raises(ConfigError, match="does not exist"):
        _panel_spec(CvfdConfig(), tmp_path / "none.toml")


@pytest.mark.slow
def test_sim_on_a_single_tube_panel_end_to_end(tmp_path, capsys):
    """``cvfd sim --panel config/panels/single_tube_35mm.toml``, one slot a job: the farmer
    teaches on the middle slot (the default panel's (1, 2) is not on this spec), the
    daemon transplants and harvests another (about 15 s)."""
    import json

    from cvfd.cli.sim import run_sim

    code = run_sim(tmp_path, seed=0, max_slots=1, panel=SINGLE_TUBE)
    out = capsys.readouterr().out
    assert code == 0, out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["spec"] == "single_tube_35mm"
    assert "taught a transplant on slot (0, 2)" in out
    for job in ("transplant", "harvest"):
        tasks = summary["jobs"][job]["tasks"]
        assert [t["slot"] for t in tasks] == [[0, 0]], job
        assert all(t["judge"] == "success" and t["daemon_succeeded"] for t in tasks), tasks
