"""The RealSense backend on librealsense's own code path, fed synthetic frames.

A librealsense *software device* shaped like a D415 (a "Stereo Module" with a Z16 depth
stream and an "RGB Camera" with an RGB8 colour stream, chosen intrinsics, depth units
and depth-to-colour extrinsics) is what the backend streams from: the real pipeline,
syncer, post-processing filters and ``rs.align`` run on it. A feeder thread injects
frame sets as a camera would. Recordings for the playback tests are made in
``tmp_path`` with ``rs.recorder`` from such a device.
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pinocchio as pin
import pytest

rs = pytest.importorskip("pyrealsense2")

from cvfd.errors import CameraError, ConfigError  # noqa: E402
from cvfd.hal.protocols import Camera  # noqa: E402
from cvfd.hal.realsense import open_realsense  # noqa: E402
from cvfd.hal.realsense_config import RealSenseConfig  # noqa: E402
from cvfd.typed_config import build_section  # noqa: E402

W, H, FPS = 640, 480, 30
#: Pause between two injected frame sets (s): faster than 30 Hz keeps the tests short.
FEED_PERIOD_S = 0.004
#: A D415's stereo baseline (mm): the disparity transform reads it from the depth sensor.
D415_BASELINE_MM = 55.0
#: Pinhole intrinsics used unless a test chooses others (px).
FX, FY, CX, CY = 600.0, 600.0, 320.0, 240.0
NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)
#: Stream-profile ids must be unique in the process.
_UIDS = itertools.count(100)

#: Every filter off, one settle frame, no reconnecting: what a test switches on, it names.
PLAIN = dict(
    settle_frames=1,
    spatial_filter=False,
    temporal_filter=False,
    hole_filling=False,
    reconnect_attempts=0,
    frame_timeout_s=0.5,
)


def _rs_intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, coeffs=NO_DISTORTION):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, fx, fy, cx, cy
    i.model = rs.distortion.brown_conrady
    i.coeffs = list(coeffs)
    return i


def _video_stream(kind, fmt, bpp, intrinsics):
    s = rs.video_stream()
    s.type, s.index, s.uid = kind, 0, next(_UIDS)
    s.width, s.height, s.fps, s.bpp, s.fmt, s.intrinsics = W, H, FPS, bpp, fmt, intrinsics
    return s


class SyntheticD415:
    """A software device streaming ``depth_counts(n)`` (H, W) uint16 and ``color(n)``
    (H, W, 3) uint8 RGB for frame set ``n``; timestamps ``n / FPS`` s."""

    def __init__(
        self,
        serial="000000000001",
        depth_units_m=0.001,
        color_intrinsics=None,
        depth_intrinsics=None,
        translation_color_depth_m=(0.0, 0.0, 0.0),
    ):
        self.serial = serial
        self.depth_units_m = depth_units_m
        dev = self.device = rs.software_device()
        dev.register_info(rs.camera_info.serial_number, serial)
        dev.register_info(rs.camera_info.name, "Intel RealSense D415 (software)")
        self.depth_sensor = dev.add_sensor("Stereo Module")
        self.color_sensor = dev.add_sensor("RGB Camera")
        self.depth_profile = self.depth_sensor.add_video_stream(
            _video_stream(rs.stream.depth, rs.format.z16, 2, depth_intrinsics or _rs_intrinsics())
        )
        self.color_profile = self.color_sensor.add_video_stream(
            _video_stream(rs.stream.color, rs.format.rgb8, 3, color_intrinsics or _rs_intrinsics())
        )
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
        self.depth_sensor.add_read_only_option(rs.option.stereo_baseline, D415_BASELINE_MM)
        extrinsics = rs.extrinsics()
        extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        extrinsics.translation = list(translation_color_depth_m)
        self.depth_profile.register_extrinsics_to(self.color_profile, extrinsics)
        dev.create_matcher(rs.matchers.default)
        self.plane(1000)
        self.color = lambda n: _color_pattern()
        self.n = 0
        self._feeding = threading.Event()
        self._running = True
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._feed, daemon=True)
        self._thread.start()

    def plane(self, counts: int) -> None:
        image = np.full((H, W), counts, np.uint16)
        self.depth_counts = lambda n: image

    def inject(self) -> None:
        """One frame set, now."""
        with self._lock:
            n, self.n = self.n, self.n + 1
            for sensor, profile, pixels, bpp in (
                (self.depth_sensor, self.depth_profile, self.depth_counts(n), 2),
                (self.color_sensor, self.color_profile, self.color(n), 3),
            ):
                f = rs.software_video_frame()
                f.pixels, f.bpp, f.stride = np.ascontiguousarray(pixels), bpp, W * bpp
                f.timestamp, f.frame_number = n * 1000.0 / FPS, n
                f.domain = rs.timestamp_domain.hardware_clock
                f.profile = profile.as_video_stream_profile()
                if sensor is self.depth_sensor:
                    f.depth_units = self.depth_units_m
                sensor.on_video_frame(f)

    def resume(self) -> None:
        self._feeding.set()

    def pause(self) -> None:
        self._feeding.clear()
        time.sleep(5 * FEED_PERIOD_S)  # let a frame set being injected land

    def shutdown(self) -> None:
        self._running = False
        self._feeding.set()
        self._thread.join()

    def _feed(self) -> None:
        while self._running:
            if self._feeding.wait(0.1) and self._running:
                self.inject()
                time.sleep(FEED_PERIOD_S)


def _color_pattern() -> np.ndarray:
    """Red ramp along columns, green along rows, blue constant: channel order and
    orientation both show."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([u % 256, v % 256, np.full_like(u, 77)], axis=-1).astype(np.uint8)


@pytest.fixture
def make_device():
    made = []

    def make(**kwargs) -> SyntheticD415:
        d = SyntheticD415(**kwargs)
        made.append(d)
        return d

    yield make
    for d in made:
        d.shutdown()


@pytest.fixture
def open_camera():
    opened = []

    def open_(devices, sleep=lambda s: None, **options):
        devices = devices if isinstance(devices, list) else [devices]
        for d in devices:
            d.resume()
        cam = open_realsense(
            RealSenseConfig(**{**PLAIN, **options}),
            pin.SE3.Identity(),
            list_devices=lambda: [d.device for d in devices],
            sleep=sleep,
        )
        opened.append(cam)
        return cam

    yield open_
    for cam in opened:
        cam.close()


# ---------------------------------------------------------------------- intrinsics, units


def test_intrinsics_depth_scale_and_hand_eye_come_through(make_device):
    coeffs = (0.12, -0.25, 0.001, -0.002, 0.09)
    d = make_device(
        depth_units_m=0.0001,
        color_intrinsics=_rs_intrinsics(612.5, 611.25, 318.5, 241.75, coeffs),
        depth_intrinsics=_rs_intrinsics(430.0, 430.0, 322.0, 236.0),
    )
    d.resume()
    T_hand_cam = pin.SE3(pin.utils.rpyToMatrix(0.1, -0.2, 0.3), np.array([0.06, 0.01, 0.04]))
    with open_realsense(RealSenseConfig(**PLAIN), T_hand_cam, list_devices=lambda: [d.device]) as cam:
        assert isinstance(cam, Camera)
        i = cam.intrinsics  # the colour stream's, not the depth stream's
        assert (i.width, i.height) == (W, H)
        assert (i.fx, i.fy, i.cx, i.cy) == pytest.approx((612.5, 611.25, 318.5, 241.75))
        assert i.distortion == pytest.approx(coeffs)
        assert cam.depth_scale_m == pytest.approx(0.0001)
        T = cam.T_hand_cam
        assert T.isApprox(T_hand_cam)
        T.translation = np.zeros(3)
        assert cam.T_hand_cam.isApprox(T_hand_cam), "T_hand_cam must be a copy"
    with pytest.raises(CameraError, match="RealSense 000000000001 was closed"):
        cam.capture()


#: librealsense's align leaves thin lines of pixels without depth even where depth and
#: colour share intrinsics and pose (float rounding when it maps pixel corners; about 1 to
#: 5 % of the pixels here, depending on the depth): what a region may lose to them.
ALIGN_LINE_LOSS = 0.08


def _covered(depth_m: np.ndarray) -> float:
    """Fraction of pixels with depth."""
    return float(np.count_nonzero(depth_m)) / depth_m.size


@pytest.mark.parametrize("depth_units_m", [0.001, 0.0001])
def test_identity_alignment_returns_depth_in_metres_colour_and_time(make_device, open_camera, depth_units_m):
    d = make_device(depth_units_m=depth_units_m)
    counts = np.full((H, W), 5000, np.uint16)
    counts[:, W // 2 :] = 8000
    counts[100:110, 200:220] = 0  # no depth there
    d.depth_counts = lambda n: counts
    cam = open_camera(d)
    frame = cam.capture()
    depth = frame.depth_m
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    expected = counts * np.float32(depth_units_m)
    seen = depth > 0
    np.testing.assert_allclose(depth[seen], expected[seen], rtol=1e-6)  # counts x the device's scale, same pixel
    assert np.all(depth[100:110, 200:220] == 0.0)
    assert _covered(depth) > 1.0 - ALIGN_LINE_LOSS
    assert frame.color.dtype == np.uint8
    np.testing.assert_array_equal(frame.color, _color_pattern())
    assert frame.intrinsics == cam.intrinsics
    later = cam.capture()
    frames_apart = (later.t_s - frame.t_s) * FPS  # the synthetic clock: frame n at n / FPS s
    assert frames_apart >= 1 and frames_apart == pytest.approx(round(frames_apart), abs=1e-6)


# ---------------------------------------------------------------------- alignment


@pytest.mark.parametrize("tx_m", [0.02, -0.02])
def test_alignment_moves_a_depth_edge_by_the_extrinsic_shift(make_device, open_camera, tx_m):
    """Near plane (0.5 m) left of column 320, far plane (1 m) right of it; the colour
    camera ``tx`` to the side: a point at depth z moves by fx * tx / z pixels."""
    z_near, z_far = 0.5, 1.0
    d = make_device(translation_color_depth_m=(tx_m, 0.0, 0.0))
    counts = np.full((H, W), round(z_near / 0.001), np.uint16)
    counts[:, W // 2 :] = round(z_far / 0.001)
    d.depth_counts = lambda n: counts
    band = open_camera(d).capture().depth_m[H // 2 - 40 : H // 2 + 40]
    shift_near, shift_far = FX * tx_m / z_near, FX * tx_m / z_far
    edge_near = W / 2 + shift_near  # where the near plane's right border lands
    edge_far = W / 2 + shift_far  # where the far plane's left border lands
    margin = 1.5

    def columns(lo, hi):
        return band[:, int(np.ceil(lo + margin)) : int(np.floor(hi - margin)) + 1]

    def assert_region(lo, hi, z):
        region = columns(lo, hi)
        assert region.shape[1] > 5
        if z == 0.0:
            assert np.all(region == 0.0)
        else:
            assert np.all(region[region > 0] == pytest.approx(z)) and _covered(region) > 1.0 - ALIGN_LINE_LOSS

    if tx_m > 0:  # the near plane hides the far one's start: the edge moves with the near plane
        assert_region(0, shift_near, 0.0)  # left of what the depth camera sees
        assert_region(shift_near, edge_near, z_near)
        assert_region(edge_near, W, z_far)
    else:  # between the two borders the colour camera sees what the depth camera cannot: no depth
        assert_region(0, edge_near, z_near)
        assert_region(edge_near, edge_far, 0.0)
        assert_region(edge_far, W + shift_far, z_far)
        assert_region(W + shift_far, W, 0.0)


# ---------------------------------------------------------------------- filters


def _capture_once(open_camera, device, **options) -> np.ndarray:
    """Depth (m) of one capture by a camera opened with ``options``, closed after."""
    cam = open_camera(device, **options)
    try:
        return cam.capture().depth_m
    finally:
        cam.close()  # a device streams to one pipeline at a time


def test_hole_filling_fills_pixels_without_depth_only_when_on(make_device, open_camera):
    d = make_device()
    counts = np.full((H, W), 900, np.uint16)
    hole = np.s_[200:210, 300:310]
    counts[hole] = 0
    d.depth_counts = lambda n: counts
    off = _capture_once(open_camera, d)
    assert np.all(off[hole] == 0.0)
    on = _capture_once(open_camera, d, hole_filling=True, hole_filling_mode="farthest_from_around")
    _assert_plane(on[hole], 0.9)
    np.testing.assert_array_equal(on[counts > 0], off[counts > 0])


def _assert_plane(depth_m: np.ndarray, z_m: float) -> None:
    """Every pixel with depth at ``z_m``, and all but align's lines have depth."""
    assert np.all(depth_m[depth_m > 0] == pytest.approx(z_m)) and _covered(depth_m) > 1.0 - ALIGN_LINE_LOSS


def _seen(depth_m: np.ndarray) -> np.ndarray:
    return depth_m[depth_m > 0]


def _noisy_step(rng, std_counts=4.0):
    """1000 counts left of column 320, 1200 right of it, Gaussian noise."""
    step = np.where(np.arange(W) < W // 2, 1000.0, 1200.0)[None, :].repeat(H, axis=0)
    return lambda n: np.round(step + rng.normal(0.0, std_counts, (H, W))).astype(np.uint16)


#: librealsense's spatial filter run on depth (not disparity) moved this plane at 1 m by
#: +4 mm in this test; on disparity it stays within 0.1 mm (why disparity is the default).
@pytest.mark.parametrize("in_disparity, mean_tolerance_m", [(True, 0.001), (False, 0.006)])
def test_spatial_filter_smooths_a_plane_and_keeps_its_edge(make_device, open_camera, in_disparity, mean_tolerance_m):
    d = make_device()
    d.depth_counts = _noisy_step(np.random.default_rng(1))
    off = _capture_once(open_camera, d)
    on = _capture_once(open_camera, d, spatial_filter=True, filter_in_disparity=in_disparity)
    patch = np.s_[100:380, 40:280]
    assert np.std(_seen(on[patch])) < 0.5 * np.std(_seen(off[patch]))
    assert np.mean(_seen(on[patch])) == pytest.approx(1.0, abs=mean_tolerance_m)
    band = on[H // 2 - 20 : H // 2 + 20]  # the 0.2 m step stays a step: no smoothing across it
    assert np.all(np.abs(_seen(band[:, 300:318]) - 1.0) < 0.01) and np.all(np.abs(_seen(band[:, 322:340]) - 1.2) < 0.01)


def test_temporal_filter_averages_the_frames_of_one_capture(make_device, open_camera):
    d = make_device()
    d.depth_counts = _noisy_step(np.random.default_rng(2))
    off = _capture_once(open_camera, d)
    on = _capture_once(open_camera, d, temporal_filter=True, temporal_frames=8)
    patch = np.s_[100:380, 40:280]
    assert np.std(_seen(on[patch])) < 0.75 * np.std(_seen(off[patch]))
    assert np.mean(_seen(on[patch])) == pytest.approx(1.0, abs=0.001)


# ---------------------------------------------------------------------- timeouts, reconnects


def test_a_capture_never_returns_a_frame_queued_before_the_call(make_device, open_camera):
    d = make_device()
    cam = open_camera(d, frame_timeout_s=0.1)
    d.pause()
    d.inject()  # queued now, before the capture: stale by the time it is asked for
    time.sleep(0.05)
    with pytest.raises(CameraError, match="no frame within 0.1 s"):
        cam.capture()


def test_no_frame_within_the_timeout_raises_camera_error(make_device, open_camera):
    d = make_device()
    cam = open_camera(d, frame_timeout_s=0.05)
    d.pause()
    t0 = time.monotonic()
    with pytest.raises(CameraError, match=r"no frame within 0.05 s.*reconnect_attempts = 0.*USB 3"):
        cam.capture()
    assert time.monotonic() - t0 < 0.5


def test_after_a_usb_drop_the_pipeline_restarts_and_the_next_frame_arrives(make_device, open_camera):
    d, other = make_device(serial="111111111111"), make_device(serial="999999999999")
    waits, listings = [], []

    def list_devices():
        listings.append(1)
        if len(listings) == 1:  # opening
            d.resume()
            return [d.device]
        if len(listings) == 2:  # the first look after the drop: not re-enumerated yet
            return []
        d.resume()  # back, now beside another camera: the one first opened is the one taken
        return [other.device, d.device]

    cam = open_realsense(
        RealSenseConfig(**{**PLAIN, "reconnect_attempts": 3, "reconnect_wait_s": 1.5, "frame_timeout_s": 0.3}),
        pin.SE3.Identity(),
        list_devices=list_devices,
        sleep=waits.append,
    )
    try:
        d.pause()
        frame = cam.capture()
        assert waits == [1.5, 1.5] and len(listings) == 3
        _assert_plane(frame.depth_m, 1.0)
        assert cam.capture().t_s > frame.t_s
    finally:
        cam.close()


def test_when_every_reconnect_fails_camera_error_names_the_attempts(make_device, open_camera):
    d = make_device()
    waits = []
    cam = open_camera(d, sleep=waits.append, reconnect_attempts=2, reconnect_wait_s=0.5, frame_timeout_s=0.2)
    d.pause()
    with pytest.raises(CameraError, match=r"2 reconnect attempt\(s\).*attempt 2: restarted, but no frame.*USB 3"):
        cam.capture()
    assert waits == [0.5, 0.5]
    d.resume()  # someone re-plugged the cable: the next capture reconnects
    assert cam.capture().depth_m.shape == (H, W)
    assert waits == [0.5, 0.5, 0.5]
    cam.close()
    with pytest.raises(CameraError, match="was closed"):
        cam.capture()


# ---------------------------------------------------------------------- device selection


def test_the_serial_picks_the_camera_among_several(make_device, open_camera):
    a, b = make_device(serial="111111111111"), make_device(serial="222222222222")
    b.plane(1234)
    frame = open_camera([a, b], serial="222222222222").capture()
    _assert_plane(frame.depth_m, 1.234)


@pytest.mark.parametrize(
    "serial, message",
    [
        ("333333333333", r"RealSense 333333333333 .* is not attached \(attached: \['111111111111', '222222222222'\]\)"),
        ("", r"2 RealSense cameras are attached \(\['111111111111', '222222222222'\]\); set hal.realsense.serial"),
    ],
)
def test_a_missing_or_ambiguous_camera_is_refused(make_device, open_camera, serial, message):
    devices = [make_device(serial="111111111111"), make_device(serial="222222222222")]
    with pytest.raises(CameraError, match=message):
        open_camera(devices, serial=serial)


def test_no_camera_attached_is_refused():
    with pytest.raises(CameraError, match="no RealSense camera is attached.*USB"):
        open_realsense(RealSenseConfig(), pin.SE3.Identity(), list_devices=lambda: [])


def test_a_mode_the_device_does_not_offer_is_refused(make_device, open_camera):
    with pytest.raises(CameraError, match="cannot stream colour and depth at 1280x720 30 Hz"):
        open_camera(make_device(), width=1280, height=720)


# ---------------------------------------------------------------------- playback


def _record(device: SyntheticD415, path, framesets: int) -> None:
    recorder = rs.recorder(str(path), device.device)
    pipeline = rs.pipeline()
    pipeline.set_device(recorder)
    request = rs.config()
    request.enable_stream(rs.stream.depth, W, H, rs.format.z16, FPS)
    request.enable_stream(rs.stream.color, W, H, rs.format.rgb8, FPS)
    pipeline.start(request)
    for _ in range(framesets):
        device.inject()
        time.sleep(FEED_PERIOD_S)
    time.sleep(0.05)
    pipeline.stop()
    del pipeline, recorder  # the recorder writes the file out when it is destroyed


def test_a_recording_plays_back_through_the_same_processing(make_device, tmp_path):
    d = make_device(depth_units_m=0.0005, translation_color_depth_m=(0.0, 0.0, 0.0))
    d.depth_counts = lambda n: np.full((H, W), 1000 + 10 * n, np.uint16)
    path = tmp_path / "synthetic.db3"
    _record(d, path, framesets=6)
    config = RealSenseConfig(**{**PLAIN, "settle_frames": 0})
    with open_realsense(config, pin.SE3.Identity(), playback_path=path) as cam:
        assert cam.depth_scale_m == pytest.approx(0.0005)
        frames = []
        with pytest.raises(CameraError, match="recording .* has no more frames"):
            for _ in range(10):
                frames.append(cam.capture())
    counts = [round(float(np.median(f.depth_m)) / 0.0005) for f in frames]
    assert counts == sorted(counts) and len(counts) >= 4 and set(np.diff(counts)) == {10}
    np.testing.assert_array_equal(frames[0].color, _color_pattern())


def test_a_missing_recording_is_refused(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        open_realsense(RealSenseConfig(), pin.SE3.Identity(), playback_path=tmp_path / "none.db3")


# ---------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "table, key",
    [
        ({"frame_timeout_s": 0.0}, "frame_timeout_s"),
        ({"temporal_frames": 0}, "temporal_frames"),
        ({"spatial_smooth_alpha": 2.0}, "spatial_smooth_alpha"),
        ({"temporal_persistence": 9}, "temporal_persistence"),
        ({"hole_filling_mode": "nearest"}, "hole_filling_mode"),
        ({"reconnect_attempts": -1}, "reconnect_attempts"),
    ],
)
def test_bad_realsense_options_are_refused_by_name(table, key):
    with pytest.raises(ConfigError, match=key):
        build_section(RealSenseConfig, table, "hal.realsense")
