"""The simulated D415 (sim_backend.camera): exact geometry with noise off, the noise
model's statistics with noise on, reproducibility, faults, scene rebuilds.

Scenes are built in the camera frame (OpenCV: x right, y down, z forward) and placed in
the base frame through a deliberately crooked camera pose and hand-eye transform, so
every test also exercises the extrinsics."""

from __future__ import annotations

import time
from dataclasses import replace

import cv2
import numpy as np
import pinocchio as pin
import pytest
import trimesh
from matplotlib.path import Path as PolygonPath

from cvfd.errors import CameraError, ConfigError
from cvfd.hal.protocols import Camera
from sim_backend.camera import CameraFaults, DepthHole, SimCamera, SimCameraConfig, far_side_edge_band
from sim_backend.world import World, WorldObject

#: A crooked camera pose in the base frame and a hand-eye transform, both arbitrary.
T_BASE_CAM = pin.SE3(pin.rpy.rpyToMatrix(-1.9, 0.2, -1.4), np.array([0.12, -0.21, 0.43]))
T_HAND_CAM = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, 0.3), np.array([0.05, 0.0, 0.04]))
T_BASE_HAND = T_BASE_CAM * T_HAND_CAM.inverse()

WHITE = (0.9, 0.9, 0.9)
GREY = (0.6, 0.6, 0.6)
DARK = (0.05, 0.05, 0.05)
#: Exact-render tolerance on depth (m): Embree intersects in float32.
FLOAT32_DEPTH_TOL_M = 2e-6

EXACT = SimCameraConfig(noise=False)


def _in_camera_frame(x: float, y: float, z: float, R: np.ndarray | None = None) -> pin.SE3:
    """Base-frame pose of an object placed at (x, y, z) (m) in the camera frame."""
    return T_BASE_CAM * pin.SE3(np.eye(3) if R is None else R, np.array([x, y, z]))


def _facing_box(
    name: str,
    z_front_m: float,
    size_m: tuple[float, float] = (4.0, 4.0),
    thickness_m: float = 0.02,
    colour=WHITE,
    centre_xy_m: tuple[float, float] = (0.0, 0.0),
) -> WorldObject:
    """A box whose front face is the plane z = z_front_m of the camera frame."""
    mesh = trimesh.creation.box((size_m[0], size_m[1], thickness_m))
    return WorldObject(name, "wall", mesh, _in_camera_frame(*centre_xy_m, z_front_m + thickness_m / 2), colour)


def _world(*objects: WorldObject) -> World:
    world = World()
    for o in objects:
        world.add(o)
    return world


def _camera(world: World, config: SimCameraConfig = EXACT, **kwargs) -> SimCamera:
    return SimCamera(world, lambda: T_BASE_HAND, T_HAND_CAM, config, **kwargs)


def _pixel_rays(cam: SimCamera) -> np.ndarray:
    """(H, W, 3) ray direction ((u - cx) / fx, (v - cy) / fy, 1) of each pixel, OpenCV."""
    k = cam.intrinsics
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    return np.dstack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)])


# --------------------------------------------------------------------------- protocol


def test_implements_the_camera_protocol_with_d415_intrinsics():
    clock_s = iter([12.5, 13.0])
    cam = _camera(_world(_facing_box("wall", 0.5)), clock=lambda: next(clock_s))
    assert isinstance(cam, Camera)
    k = cam.intrinsics
    assert (k.width, k.height) == (640, 480)
    assert 590 < k.fx < 620 and k.fx == k.fy
    assert abs(k.cx - 319.5) < 5 and abs(k.cy - 239.5) < 5
    assert cam.T_hand_cam.isApprox(T_HAND_CAM)
    assert cam.pose().isApprox(T_BASE_CAM)
    frame = cam.capture()
    assert frame.t_s == 12.5 and cam.capture().t_s == 13.0
    assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    assert frame.intrinsics == k


def test_bad_configuration_is_refused():
    with pytest.raises(ConfigError):
        SimCameraConfig(min_depth_m=1.0, max_depth_m=0.5)
    with pytest.raises(ConfigError):
        SimCameraConfig(edge_dropout_probability=1.5)
    with pytest.raises(ConfigError):
        CameraFaults(drop_probability=-0.1)
    with pytest.raises(ConfigError):
        CameraFaults(depth_holes=(((0.0, 0.0, 0.0), 0.0),))


# --------------------------------------------------------------------------- exact geometry


def test_depth_of_a_facing_plane_is_exact():
    cam = _camera(_world(_facing_box("wall", 0.5)))
    depth = cam.capture().depth_m
    assert np.all(depth > 0)
    np.testing.assert_allclose(depth, 0.5, rtol=0, atol=FLOAT32_DEPTH_TOL_M)


def test_depth_of_a_tilted_plane_follows_the_pixel_centre_convention():
    # A plane tilted 35 degrees about the camera's y axis: depth changes by about 0.4 mm
    # per column, so a half-pixel error in the ray convention would show 500 times over.
    tilt = np.radians(35.0)
    R = pin.utils.rotate("y", tilt)
    wall = WorldObject(
        "wall",
        "wall",
        trimesh.creation.box((3.0, 3.0, 0.02)),
        _in_camera_frame(0.0, 0.0, 0.6, R) * pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.01])),
        WHITE,
    )
    cam = _camera(_world(wall))
    depth = cam.capture().depth_m
    # Front face: normal n (camera frame) through the point (0, 0, 0.6): n . X = n . p.
    n = -R[:, 2]
    c = n @ np.array([0.0, 0.0, 0.6])
    expected = c / (_pixel_rays(cam) @ n)
    assert np.all(depth > 0)
    np.testing.assert_allclose(depth, expected, rtol=2e-6)


def test_box_edges_appear_at_the_pixels_cameraintrinsics_projects_to():
    cam = _camera(_world())
    k = cam.intrinsics
    z = 0.4
    # Edges at fractional pixel positions: .25 and .75 catch a half-pixel shift either way.
    u_left, u_right, v_top, v_bottom = 300.25, 340.75, 220.25, 260.75
    x0, x1 = (u_left - k.cx) * z / k.fx, (u_right - k.cx) * z / k.fx
    y0, y1 = (v_top - k.cy) * z / k.fy, (v_bottom - k.cy) * z / k.fy
    marker = _facing_box(
        "marker",
        z,
        size_m=(x1 - x0, y1 - y0),
        thickness_m=0.05,
        colour=GREY,
        centre_xy_m=((x0 + x1) / 2, (y0 + y1) / 2),
    )
    world = _world(_facing_box("back", 0.7), marker)
    cam = _camera(world)
    # The marker's corner, a base-frame point, projects where the intrinsics say.
    corner_base = T_BASE_CAM.act(np.array([x0, y0, z]))
    uv = k.project(T_BASE_CAM.actInv(corner_base))[0]
    np.testing.assert_allclose(uv, [u_left, v_top], atol=1e-9)

    depth, names = cam.render_truth(cam.pose())
    on_marker = names == "marker"
    rows, cols = np.nonzero(on_marker)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (301, 340, 221, 260)
    assert on_marker.sum() == 40 * 40
    captured = cam.capture().depth_m
    np.testing.assert_allclose(captured[on_marker], z, atol=FLOAT32_DEPTH_TOL_M)
    np.testing.assert_allclose(captured[~on_marker], 0.7, atol=FLOAT32_DEPTH_TOL_M)
    assert set(np.unique(names)) == {"marker", "back"}


def _holed_wall_world(z_front_m: float = 0.3, radius_m: float = 0.015, centre_xy_m=(0.01, -0.005)):
    """A wall facing the camera with a cylindrical hole along the optical axis (a slot),
    and a back wall behind it; returns the world and the hole's polygon (camera x, y)."""
    thickness = 0.01
    slab = trimesh.creation.box((0.8, 0.8, thickness))
    bore = trimesh.creation.cylinder(radius=radius_m, height=3 * thickness, sections=48)
    bore.apply_translation((centre_xy_m[0], centre_xy_m[1], 0.0))
    holed = slab.difference(bore, engine="manifold")
    assert holed.is_watertight
    wall = WorldObject("wall", "tube", holed, _in_camera_frame(0.0, 0.0, z_front_m + thickness / 2), WHITE)
    back = _facing_box("back", z_front_m + 0.15, colour=GREY)
    # The hole's polygon: the bore's rim vertices (not its cap centres), by angle.
    offset = bore.vertices[:, :2] - np.asarray(centre_xy_m)
    rim = np.unique(np.round(offset[np.linalg.norm(offset, axis=1) > radius_m / 2], 12), axis=0)
    polygon = rim[np.argsort(np.arctan2(rim[:, 1], rim[:, 0]))] + np.asarray(centre_xy_m)
    assert len(polygon) == 48
    return _world(wall, back), PolygonPath(polygon)


def _hole_classification(cam: SimCamera, polygon: PolygonPath, z_front_m: float, margin_m: float = 1e-6):
    """(inside, outside) bool (H, W): where each pixel's ray meets the wall's front plane,
    clearly inside / outside the hole's polygon (pixels within ``margin_m`` of the rim
    are in neither)."""
    xy = (_pixel_rays(cam) * z_front_m)[..., :2].reshape(-1, 2)
    shape = (cam.intrinsics.height, cam.intrinsics.width)
    inside = polygon.contains_points(xy, radius=-2 * margin_m).reshape(shape)
    not_outside = polygon.contains_points(xy, radius=2 * margin_m).reshape(shape)
    # contains_points' radius sign depends on orientation: take both and order them.
    inner, outer = (inside, not_outside) if inside.sum() <= not_outside.sum() else (not_outside, inside)
    return inner, ~outer


def test_rim_of_a_hole_is_exactly_where_the_geometry_says():
    z_front = 0.3
    world, polygon = _holed_wall_world(z_front)
    cam = _camera(world)
    inside, outside = _hole_classification(cam, polygon, z_front)
    assert inside.sum() > 1000 and (inside | outside).sum() > 640 * 480 - 200
    depth = cam.capture().depth_m
    np.testing.assert_allclose(depth[outside], z_front, atol=FLOAT32_DEPTH_TOL_M)
    # Inside, a ray passes the rim by at least the margin and meets the bore (whose ray
    # slopes are below 0.1 here, so at least 10 margins deeper) or the back wall.
    assert np.all(depth[inside] > z_front + 5e-6)


def test_rim_of_a_hole_with_noise_stays_within_the_noise_bounds():
    z_front = 0.3
    world, polygon = _holed_wall_world(z_front)
    config = SimCameraConfig()
    cam = _camera(world, config)
    inside, outside = _hole_classification(cam, polygon, z_front)
    depth = cam.capture().depth_m
    bound = 5 * config.depth_noise_std_m(z_front) + config.depth_unit_m
    seen_outside = depth[outside]
    assert np.all(seen_outside > 0)  # the near side of the rim keeps its depth
    assert np.all(np.abs(seen_outside - z_front) <= bound)
    seen_inside = depth[inside]
    assert np.all(seen_inside[seen_inside > 0] > z_front - bound)


# --------------------------------------------------------------------------- noise model


def _depth_errors(z_m: float, config: SimCameraConfig) -> np.ndarray:
    cam = _camera(_world(_facing_box("wall", z_m)), config)
    depth = cam.capture().depth_m
    assert np.all(depth > 0)
    return depth.astype(float) - z_m


def test_depth_noise_std_matches_the_stereo_model_and_grows_with_z_squared():
    config = SimCameraConfig(depth_unit_m=0.0)  # the Gaussian part alone
    stds = {}
    for z in (0.3, 1.0):
        err = _depth_errors(z, config)
        predicted = config.depth_noise_std_m(z)
        assert predicted == pytest.approx(z**2 * 0.08 / (605.0 * 0.055))
        assert abs(err.mean()) < 0.05 * predicted
        assert err.std() == pytest.approx(predicted, rel=0.2)
        stds[z] = err.std()
    assert stds[1.0] / stds[0.3] == pytest.approx((1.0 / 0.3) ** 2, rel=0.2)


def test_depth_is_quantised_like_a_z16_stream():
    config = SimCameraConfig()
    assert config.depth_unit_m == 0.001
    err = _depth_errors(1.0, config)
    depth_mm = (err + 1.0) * 1000.0
    np.testing.assert_allclose(depth_mm, np.rint(depth_mm), atol=1e-3)
    # Rounding adds a uniform error of one unit: variance unit**2 / 12 (Sheppard).
    predicted = np.sqrt(config.depth_noise_std_m(1.0) ** 2 + config.depth_unit_m**2 / 12)
    assert err.std() == pytest.approx(predicted, rel=0.2)


def test_depth_outside_the_sensor_range_is_missing():
    for z in (0.1, 3.5):
        assert np.all(_camera(_world(_facing_box("wall", z, size_m=(12.0, 12.0)))).capture().depth_m == 0)


def test_far_side_of_depth_edges_loses_depth_near_side_keeps_it():
    world, _ = _holed_wall_world()
    config = SimCameraConfig()
    cam = _camera(world, config)
    truth, _ = cam.render_truth(cam.pose())
    band = far_side_edge_band(truth, config.edge_band_px, config.edge_min_jump_m)
    assert band.sum() > 200
    # The band lies on the far side: on the back wall or the bore, none on the wall face.
    assert np.all(truth[band] > 0.3 + 1e-4)
    depth = cam.capture().depth_m
    lost = depth == 0
    assert lost[band].mean() == pytest.approx(config.edge_dropout_probability, abs=0.07)
    assert lost[~band].mean() < 1e-3  # bright, in range: only edges lose depth


def test_dark_surfaces_lose_depth_in_blobs():
    config = SimCameraConfig()
    dark = _facing_box("dark", 0.5, size_m=(0.3, 0.3), colour=DARK)
    world = _world(_facing_box("back", 0.8), dark)
    cam = _camera(world, config)
    truth, names = cam.render_truth(cam.pose())
    near_edges = cv2.dilate(far_side_edge_band(truth, 4, 0.01).astype(np.uint8), np.ones((9, 9), np.uint8))
    away_from_edges = near_edges == 0
    frame = cam.capture()
    lost = frame.depth_m == 0
    on_dark = (names == "dark") & away_from_edges
    on_bright = (names == "back") & away_from_edges
    assert on_dark.sum() > 10000
    assert lost[on_dark].mean() == pytest.approx(config.dark_dropout_probability, abs=0.1)
    assert lost[on_bright].mean() < 1e-3
    # Blobs, not salt and pepper: a lost dark pixel's right neighbour is mostly lost too.
    pairs = on_dark[:, :-1] & on_dark[:, 1:] & lost[:, :-1]
    assert lost[:, 1:][pairs].mean() > 0.85
    assert frame.color[on_dark].mean() < frame.color[on_bright].mean() / 5


def test_colour_is_shaded_albedo_with_gaussian_noise():
    world = _world(_facing_box("wall", 0.5, colour=(0.8, 0.4, 0.2)))
    exact = _camera(world).capture().color.astype(float)
    k = EXACT.intrinsics
    centre = exact[int(round(k.cy)), int(round(k.cx))]
    np.testing.assert_allclose(centre, 255 * np.array([0.8, 0.4, 0.2]), atol=1.0)  # facing the light
    assert exact[0, 0, 0] < centre[0]  # the corner is seen (and lit) obliquely
    noisy = _camera(world, SimCameraConfig()).capture().color.astype(float)
    assert (noisy - exact).std() == pytest.approx(SimCameraConfig().color_noise_std, rel=0.2)


def test_frames_are_reproducible_with_the_same_seed_and_differ_with_another():
    world, _ = _holed_wall_world()
    a = _camera(world, SimCameraConfig(seed=7))
    b = _camera(world, SimCameraConfig(seed=7))
    c = _camera(world, SimCameraConfig(seed=8))
    for _ in range(2):
        fa, fb, fc = a.capture(), b.capture(), c.capture()
        np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
        np.testing.assert_array_equal(fa.color, fb.color)
        assert not np.array_equal(fa.depth_m, fc.depth_m)
        assert not np.array_equal(fa.color, fc.color)
    d = _camera(world, SimCameraConfig(), rng=np.random.default_rng(3))
    e = _camera(world, SimCameraConfig(), rng=np.random.default_rng(3))
    np.testing.assert_array_equal(d.capture().depth_m, e.capture().depth_m)


# --------------------------------------------------------------------------- faults


def test_dropped_frames_raise_camera_error():
    world = _world(_facing_box("wall", 0.5))
    cam = _camera(world, SimCameraConfig(faults=CameraFaults(drop_probability=1.0)))
    with pytest.raises(CameraError, match="timed out"):
        cam.capture()
    cam.set_faults(CameraFaults())
    cam.capture()


def test_dropped_frames_do_not_change_the_noise_of_the_frames_that_arrive():
    world = _world(_facing_box("wall", 0.5))
    flaky = _camera(world, SimCameraConfig(faults=CameraFaults(drop_probability=0.5)))
    steady = _camera(world, SimCameraConfig())
    arrived = dropped = 0
    while arrived < 3:
        try:
            frame = flaky.capture()
        except CameraError:
            dropped += 1
            continue
        arrived += 1
        np.testing.assert_array_equal(frame.depth_m, steady.capture().depth_m)
    assert dropped > 0 or arrived == 3


def test_depth_hole_fault_zeroes_depth_around_a_base_frame_point():
    z = 0.5
    centre_base = T_BASE_CAM.act(np.array([0.02, 0.01, z]))  # a point on the wall
    radius = 0.03
    faults = CameraFaults(depth_holes=((tuple(centre_base), radius),))
    assert isinstance(faults.depth_holes[0], DepthHole)
    cam = _camera(_world(_facing_box("wall", z)), replace(EXACT, faults=faults))
    depth = cam.capture().depth_m
    points_cam = _pixel_rays(cam) * z
    dist = np.linalg.norm(points_cam - np.array([0.02, 0.01, z]), axis=-1)
    assert np.all(depth[dist < radius - 1e-5] == 0)
    assert np.all(depth[dist > radius + 1e-5] > 0)
    assert (depth == 0).sum() > 1000


# --------------------------------------------------------------------------- scene updates


def test_scene_is_rebuilt_only_after_the_world_changed():
    z = 0.4
    world = _world(_facing_box("back", 0.7), _facing_box("marker", z, size_m=(0.05, 0.05), colour=GREY))
    cam = _camera(world)
    before = cam.capture().depth_m
    cam.capture()
    assert cam.scene_builds == 1
    world.move("marker", _in_camera_frame(0.1, 0.0, z + 0.01))  # 10 cm to the right
    after = cam.capture().depth_m
    assert cam.scene_builds == 2
    k = cam.intrinsics
    u_old, u_new = int(round(k.cx)), int(round(k.cx + k.fx * 0.1 / z))
    v = int(round(k.cy))
    assert before[v, u_old] == pytest.approx(z, abs=1e-5) and after[v, u_old] == pytest.approx(0.7, abs=1e-5)
    assert after[v, u_new] == pytest.approx(z, abs=1e-5)


def test_render_time_per_frame(capsys):
    world, _ = _holed_wall_world()
    cam = _camera(world, SimCameraConfig())
    cam.capture()  # builds the scene
    n = 10
    t0 = time.perf_counter()
    for _ in range(n):
        cam.capture()
    per_frame_ms = (time.perf_counter() - t0) / n * 1e3
    t0 = time.perf_counter()
    for _ in range(n):
        cam.render_truth(cam.pose())
    truth_ms = (time.perf_counter() - t0) / n * 1e3
    with capsys.disabled():
        print(f"\nSimCamera 640x480: capture {per_frame_ms:.1f} ms/frame, render_truth {truth_ms:.1f} ms")
