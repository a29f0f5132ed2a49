import cv2
import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import ConfigError
from cvfd.hal.types import CameraIntrinsics, RgbdFrame
from cvfd.cell.panel import load_panel_spec, DEFAULT_PANEL_PATH
from cvfd.perception.captures import depth_to_png16, draw_overlay, png16_to_depth, save_capture
from cvfd.perception.prior import ViewConfig, slot_prior, view_pose_camera, view_pose_tcp

K = CameraIntrinsics(640, 480, 605.0, 605.0, 320.0, 240.0)


def test_prior_and_view_pose_put_the_slot_on_the_optical_axis():
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    for sid in spec.slot_ids():
        prior = slot_prior(spec, sid)
        assert prior.T_base_slot.isApprox(spec.nominal_slot_pose(sid))
        assert prior.slot_diameter_m == spec.tube_of(sid).slot_diameter_m
        T_cam_slot = view_pose_camera(prior, ViewConfig(distance_m=0.3)).inverse() * prior.T_base_slot
        assert np.allclose(T_cam_slot.translation, [0, 0, 0.3])  # mouth centre on the axis, 0.3 m ahead
        assert np.allclose(T_cam_slot.rotation[:, 2], [0, 0, 1])  # looking along the slot axis
        assert np.allclose(K.project(T_cam_slot.translation[None]), [[320, 240]])


def test_view_pose_tcp_is_consistent_with_the_hand_eye():
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    prior = slot_prior(spec, (0, 0))
    T_hand_cam = pin.SE3(pin.utils.rotate("z", -np.pi / 2), np.array([0.06, 0.0, 0.04]))
    T_hand_tcp = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1034]))
    T_tcp = view_pose_tcp(prior, T_hand_cam, T_hand_tcp)
    assert (T_tcp * T_hand_tcp.inverse() * T_hand_cam).isApprox(view_pose_camera(prior))


def test_view_config_is_checked():
    with pytest.raises(ConfigError, match="range"):
        ViewConfig(distance_m=0.05)
    with pytest.raises(ConfigError, match="tilt"):
        ViewConfig(tilt_rad=1.0)


def test_depth_png_is_16_bit_millimetres_and_round_trips(tmp_path):
    depth = np.array([[0.0, 0.2504], [1.0, 70.0]], dtype=np.float32)
    png = depth_to_png16(depth)
    assert png.dtype == np.uint16 and png.tolist() == [[0, 250], [1000, 65535]]
    frame = RgbdFrame(0.0, np.zeros((2, 2, 3), np.uint8), depth, K)
    paths = save_capture(tmp_path, "x", frame, mask=np.array([[True, False], [False, False]]))
    read = cv2.imread(str(paths[1]), cv2.IMREAD_UNCHANGED)
    assert read.dtype == np.uint16 and np.allclose(png16_to_depth(read)[:, 0], [0.0, 1.0])
    assert cv2.imread(str(paths[2]), cv2.IMREAD_UNCHANGED)[0, 0] == 255


def test_overlay_draws_the_axis_where_the_slot_projects():
    frame = RgbdFrame(0.0, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32), K)
    T_base_cam = pin.SE3.Identity()
    T_base_slot = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.3]))
    img = draw_overlay(frame, T_base_cam, prompt_uv=np.array([100.0, 100.0]), T_base_slot=T_base_slot)
    assert img[240, 320].tolist() == [0, 0, 255]  # the axis' start, red, at the slot centre
    assert img[100, 100].tolist() == [255, 0, 255]  # the prompt marker


def test_view_candidates_start_with_the_preferred_view_and_stay_in_range():
    from cvfd.perception.prior import MIN_VIEW_DISTANCE_M, view_candidates

    views = view_candidates(ViewConfig(distance_m=0.2))
    assert views[0] == ViewConfig(distance_m=0.2)
    assert len(set(views)) == len(views) > 3
    assert all(v.distance_m >= MIN_VIEW_DISTANCE_M for v in views)
    assert any(v.tilt_rad != 0 for v in views)


def test_turned_views_come_after_every_upright_one_and_turn_about_the_optical_axis():
    from cvfd.perception.prior import view_candidates, view_pose_camera

    views = view_candidates(ViewConfig(distance_m=0.25))
    rolls = [v.roll_rad for v in views]
    first_turned = next(k for k, r in enumerate(rolls) if r != 0.0)
    assert all(r == 0.0 for r in rolls[:first_turned]) and all(
        abs(r) == pytest.approx(np.pi) for r in rolls[first_turned:]
    )
    assert len(views) == 2 * first_turned
    prior = slot_prior(load_panel_spec(DEFAULT_PANEL_PATH), (1, 2))
    upright, turned = view_pose_camera(prior, views[0]), view_pose_camera(prior, views[first_turned])
    assert np.allclose(upright.translation, turned.translation)  # the same place
    assert np.allclose(upright.rotation[:, 2], turned.rotation[:, 2])  # looking the same way
    assert np.allclose(upright.rotation[:, 0], -turned.rotation[:, 0])  # the image upside down
    with pytest.raises(ConfigError, match="roll"):
        ViewConfig(roll_rad=4.0)
