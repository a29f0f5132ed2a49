"""The wrist RealSense D415 through pyrealsense2: :class:`RealSenseCamera` implements
:class:`cvfd.hal.protocols.Camera`.

:func:`open_realsense` picks the camera by serial number (refusing, with the serials attached, when the named one is
missing or none is named and several are attached) and streams colour (RGB8) and depth (Z16) as configured by
:class:`~cvfd.hal.realsense_config.RealSenseConfig` (units and defaults there). :meth:`RealSenseCamera.capture`
takes frames after the call, post-processes depth on its own grid (a fresh temporal filter per capture), then
aligns it to colour: colour (H, W, 3) uint8 RGB, depth float32 metres from the device's depth scale (0 = no depth,
never a surface), ``t_s`` the colour frame's timestamp in seconds, the colour intrinsics (pixel centres at integer
coordinates, Brown-Conrady ``[k1, k2, p1, p2, k3]`` as they are). A failed wait reconnects up to
``reconnect_attempts`` times, then raises :class:`~cvfd.errors.CameraError`: worst case a capture blocks
``(1 + reconnect_attempts) * frame_timeout_s`` plus, per attempt, ``reconnect_wait_s`` and the settling frames.
Tests and replays pass ``list_devices`` or ``playback_path`` (a recording that runs out of frames raises CameraError).

Design notes: docs/design/realsense-backend.md
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pinocchio as pin
import pyrealsense2 as rs

from cvfd.errors import CameraError
from cvfd.hal.realsense_config import HOLE_FILLING_MODES, RealSenseConfig
from cvfd.hal.types import CameraIntrinsics, RgbdFrame

#: librealsense timestamps and timeouts are in milliseconds.
MS_PER_S = 1000.0
#: Distortion models whose coefficients are Brown-Conrady's ``[k1, k2, p1, p2, k3]``.
BROWN_CONRADY_MODELS = (
    rs.distortion.none,
    rs.distortion.brown_conrady,
    rs.distortion.inverse_brown_conrady,
    rs.distortion.modified_brown_conrady,
)
#: Bound on the queued frame sets one capture drops (librealsense's queues are shorter).
MAX_STALE_FRAMESETS = 64
#: What a person checks when the camera gives no frames.
USB_ADVICE = (
    "check the camera's USB cable and that it is plugged into a USB 3 port (on USB 2 a D415 cannot "
    "stream colour and depth at this resolution and rate)"
)

#: Returns the RealSense devices attached now.
DeviceLister = Callable[[], Sequence["rs.device"]]


def device_serial(device: rs.device) -> str:
    """The serial number a device reports."""
    return device.get_info(rs.camera_info.serial_number)


def select_device(serial: str, devices: Sequence[rs.device]) -> rs.device:
    """The device with serial number ``serial`` among ``devices``, or the only one if
    ``serial`` is ""; CameraError naming the attached serials otherwise."""
    attached = [device_serial(d) for d in devices]
    if serial:
        if serial in attached:
            return devices[attached.index(serial)]
        raise CameraError(
            f"RealSense {serial} (hal.realsense.serial) is not attached (attached: {attached or 'none'}); "
            f"plug it in, or set hal.realsense.serial to one of those; {USB_ADVICE}"
        )
    if not attached:
        raise CameraError(f"no RealSense camera is attached; {USB_ADVICE}, and that its udev rule is installed")
    if len(attached) > 1:
        raise CameraError(
            f"{len(attached)} RealSense cameras are attached ({attached}); set hal.realsense.serial "
            "to the wrist camera's serial number"
        )
    return devices[0]


def intrinsics_from_profile(profile: rs.video_stream_profile) -> CameraIntrinsics:
    """:class:`CameraIntrinsics` of a video stream profile (pixels; distortion
    coefficients as reported)."""
    i = profile.get_intrinsics()
    if i.model not in BROWN_CONRADY_MODELS:
        raise CameraError(
            f"the {profile.stream_type()} stream reports a {i.model} lens model, which cvfd does not "
            "handle (it expects a Brown-Conrady one, as D415s have)"
        )
    return CameraIntrinsics(
        width=i.width,
        height=i.height,
        fx=i.fx,
        fy=i.fy,
        cx=i.ppx,
        cy=i.ppy,
        distortion=tuple(float(c) for c in i.coeffs),
    )


@dataclass
class _Stream:
    """A started pipeline and what was read from its device."""

    pipeline: rs.pipeline
    depth_scale_m: float  # metres per Z16 count
    intrinsics: CameraIntrinsics  # of the colour stream

    def stop(self) -> None:
        _stop_quietly(self.pipeline)


def _stop_quietly(pipeline: rs.pipeline) -> None:
    try:
        pipeline.stop()
    except RuntimeError:
        pass  # already stopped, or the device is gone: nothing left to release


def _stream_request(config: RealSenseConfig) -> rs.config:
    request = rs.config()
    request.enable_stream(rs.stream.depth, config.width, config.height, rs.format.z16, config.fps)
    request.enable_stream(rs.stream.color, config.width, config.height, rs.format.rgb8, config.fps)
    return request


def _start(pipeline: rs.pipeline, request: rs.config, config: RealSenseConfig, what: str) -> _Stream:
    try:
        profile = pipeline.start(request)
    except RuntimeError as e:
        raise CameraError(
            f"{what}: cannot stream colour and depth at {config.width}x{config.height} {config.fps} Hz "
            f"({e}); check hal.realsense.width/height/fps, and {USB_ADVICE}"
        ) from e
    try:
        depth_scale_m = profile.get_device().first_depth_sensor().get_depth_scale()
        intrinsics = intrinsics_from_profile(profile.get_stream(rs.stream.color).as_video_stream_profile())
    except (RuntimeError, CameraError) as e:
        _stop_quietly(pipeline)
        raise CameraError(f"{what}: cannot read the depth scale and colour intrinsics: {e}") from e
    if not depth_scale_m > 0.0:
        _stop_quietly(pipeline)
        raise CameraError(f"{what}: the depth sensor reports depth scale {depth_scale_m!r} m per count")
    return _Stream(pipeline, float(depth_scale_m), intrinsics)


class _DeviceSource:
    """A camera attached now, found by serial number each time it is started; with no
    serial named, the one found first is the one looked for after that."""

    live = True
    reconnectable = True

    def __init__(self, serial: str, list_devices: DeviceLister, context: rs.context | None = None):
        self._serial = serial
        self._list_devices = list_devices
        self._context = context

    @property
    def what(self) -> str:
        return f"RealSense {self._serial}" if self._serial else "RealSense camera"

    def start(self, config: RealSenseConfig) -> _Stream:
        device = select_device(self._serial, list(self._list_devices()))
        self._serial = device_serial(device)
        request = _stream_request(config)
        request.enable_device(self._serial)
        pipeline = rs.pipeline(self._context) if self._context is not None else rs.pipeline()
        # stream from this very device (a software device too), not from whatever the
        # pipeline's context would pick
        pipeline.set_device(device)
        return _start(pipeline, request, config, self.what)


class _PlaybackSource:
    """A recording, played back once, as fast as it is read."""

    live = False
    reconnectable = False

    def __init__(self, path: Path):
        self._path = path

    @property
    def what(self) -> str:
        return f"recording {self._path}"

    def start(self, config: RealSenseConfig) -> _Stream:
        if not self._path.is_file():
            raise CameraError(f"RealSense recording {self._path} does not exist")
        request = _stream_request(config)
        request.enable_device_from_file(str(self._path), repeat_playback=False)
        stream = _start(rs.pipeline(), request, config, self.what)
        # real time would drop frames whenever processing is slower than the recording
        stream.pipeline.get_active_profile().get_device().as_playback().set_real_time(False)
        return stream


def _first_clause(error: Exception) -> str:
    """An error's message without its advice (which the final message repeats once)."""
    return str(error).split("; ")[0]


class RealSenseCamera:
    """A started D415 (or recording); see the module docstring for what a capture does.

    A camera whose reconnect attempts all failed stays usable: the next capture tries
    again (someone may have re-plugged the cable). :meth:`close` (or ``with``) stops it
    for good. Use :func:`open_realsense` to make one; not thread-safe."""

    def __init__(self, config: RealSenseConfig, T_hand_cam: pin.SE3, source, sleep: Callable[[float], None]):
        self._config = config
        self._T_hand_cam = pin.SE3(T_hand_cam)
        self._source = source
        self._sleep = sleep
        self._align = rs.align(rs.stream.color)
        self._depth_filters = self._build_depth_filters()
        self._closed = False
        self._stream: _Stream | None = None  # None while closed or lost
        self._start_stream()
        try:
            if not self._drop_settle_frames():
                self._reconnect()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ Camera protocol

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def T_hand_cam(self) -> pin.SE3:
        return pin.SE3(self._T_hand_cam)

    @property
    def depth_scale_m(self) -> float:
        """Metres per Z16 count, as the depth sensor reports it."""
        return self._depth_scale_m

    def capture(self) -> RgbdFrame:
        """One colour frame and the depth aligned to it (see the module docstring);
        CameraError if no frame comes (after the reconnect attempts)."""
        if self._closed:
            raise CameraError(f"{self._source.what} was closed; open it again (open_realsense)")
        if self._stream is not None and self._source.live:
            self._drop_stale_framesets(self._stream)
        temporal = self._new_temporal_filter()
        for _ in range(self._config.temporal_frames if temporal is not None else 1):
            processed = self._filter_depth(self._next_frameset(), temporal)
        return self._to_rgbd(self._align.process(processed))

    def close(self) -> None:
        """Stop streaming for good (idempotent)."""
        self._closed = True
        self._stop_stream()

    def __enter__(self) -> "RealSenseCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ frames

    def _start_stream(self) -> None:
        self._stream = self._source.start(self._config)
        self._intrinsics = self._stream.intrinsics
        self._depth_scale_m = self._stream.depth_scale_m

    def _stop_stream(self) -> None:
        if self._stream is not None:
            self._stream.stop()
            self._stream = None

    def _wait(self) -> rs.composite_frame | None:
        """The next frame set holding colour and depth, or None after ``frame_timeout_s``."""
        stream = self._stream
        assert stream is not None, "called only on a started stream (after _start_stream, or checked)"
        deadline = time.monotonic() + self._config.frame_timeout_s
        while True:
            remaining_ms = max(1, round((deadline - time.monotonic()) * MS_PER_S))
            try:
                ok, frames = stream.pipeline.try_wait_for_frames(remaining_ms)
            except RuntimeError:
                return None  # the device went away during the wait
            if not ok:
                return None
            if frames.get_depth_frame() and frames.get_color_frame():
                return frames
            if time.monotonic() >= deadline:
                return None

    def _next_frameset(self) -> rs.composite_frame:
        frames = self._wait() if self._stream is not None else None
        return frames if frames is not None else self._reconnect()

    def _drop_settle_frames(self) -> bool:
        return all(self._wait() is not None for _ in range(self._config.settle_frames))

    @staticmethod
    def _drop_stale_framesets(stream: _Stream) -> None:
        for _ in range(MAX_STALE_FRAMESETS):
            if not stream.pipeline.poll_for_frames():
                return

    def _reconnect(self) -> rs.composite_frame:
        """Restart the pipeline until a frame set comes, or raise CameraError."""
        what, timeout_s = self._source.what, self._config.frame_timeout_s
        attempts = self._config.reconnect_attempts if self._source.reconnectable else 0
        if attempts == 0:
            if not self._source.reconnectable:
                raise CameraError(f"{what}: no frame within {timeout_s:g} s: the recording has no more frames")
            raise CameraError(
                f"{what}: no frame within {timeout_s:g} s (hal.realsense.frame_timeout_s) and "
                f"reconnecting is off (hal.realsense.reconnect_attempts = 0); {USB_ADVICE}"
            )
        failures = []
        for attempt in range(1, attempts + 1):
            self._stop_stream()
            self._sleep(self._config.reconnect_wait_s)
            try:
                self._start_stream()
            except CameraError as e:
                failures.append(f"attempt {attempt}: {_first_clause(e)}")
                continue
            frames = self._wait() if self._drop_settle_frames() else None
            if frames is not None:
                return frames
            failures.append(f"attempt {attempt}: restarted, but no frame within {timeout_s:g} s")
        self._stop_stream()
        raise CameraError(
            f"{what}: no frame within {timeout_s:g} s, and {attempts} reconnect attempt(s) "
            f"{self._config.reconnect_wait_s:g} s apart failed ({'; '.join(failures)}); {USB_ADVICE}; "
            "the next capture tries again"
        )

    def _to_rgbd(self, aligned: rs.composite_frame) -> RgbdFrame:
        depth_frame, color_frame = aligned.get_depth_frame(), aligned.get_color_frame()
        counts = np.asanyarray(depth_frame.get_data())
        color = np.array(color_frame.get_data(), dtype=np.uint8, copy=True)
        size = (self._intrinsics.height, self._intrinsics.width)
        if counts.shape != size or color.shape != (*size, 3):
            raise CameraError(
                f"{self._source.what}: frames of shape {color.shape} (colour) and {counts.shape} "
                f"(depth), expected {(*size, 3)} and {size}"
            )
        depth_m = counts.astype(np.float32) * np.float32(self._depth_scale_m)
        return RgbdFrame(
            t_s=color_frame.get_timestamp() / MS_PER_S, color=color, depth_m=depth_m, intrinsics=self._intrinsics
        )

    # ------------------------------------------------------------------ depth filters

    def _build_depth_filters(self) -> dict[str, rs.filter]:
        c = self._config
        filters = {}
        if c.filter_in_disparity and (c.spatial_filter or c.temporal_filter):
            filters["to_disparity"] = rs.disparity_transform(True)
            filters["to_depth"] = rs.disparity_transform(False)
        if c.spatial_filter:
            filters["spatial"] = rs.spatial_filter(
                c.spatial_smooth_alpha, c.spatial_smooth_delta, c.spatial_magnitude, c.spatial_holes_fill
            )
        if c.hole_filling:
            filters["hole_filling"] = rs.hole_filling_filter(HOLE_FILLING_MODES.index(c.hole_filling_mode))
        return filters

    def _new_temporal_filter(self) -> rs.temporal_filter | None:
        c = self._config
        if not c.temporal_filter:
            return None
        return rs.temporal_filter(c.temporal_smooth_alpha, c.temporal_smooth_delta, c.temporal_persistence)

    def _filter_depth(self, frames: rs.composite_frame, temporal: rs.temporal_filter | None) -> rs.composite_frame:
        """The frame set with its depth frame run through the enabled filters in
        Intel's order (colour untouched)."""
        f = self._depth_filters
        chain = [f.get("to_disparity"), f.get("spatial"), temporal, f.get("to_depth"), f.get("hole_filling")]
        frame = frames
        for block in chain:
            if block is not None:
                frame = block.process(frame)
        return frame.as_frameset()


def open_realsense(
    config: RealSenseConfig,
    T_hand_cam: pin.SE3,
    *,
    list_devices: DeviceLister | None = None,
    playback_path: str | Path | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> RealSenseCamera:
    """The D415 ``config`` names, streaming and settled, with the hand-eye calibration
    ``T_hand_cam`` (camera pose in ``panda_hand``, OpenCV camera frame).

    ``list_devices``: what is attached (default: librealsense's context, i.e. USB);
    ``playback_path``: stream a recording instead (serial selection and reconnecting do
    not apply); ``sleep``: the pause between reconnect attempts (s). CameraError, saying
    what to check, if the camera is missing, ambiguous, or gives no frames."""
    if playback_path is not None:
        source: _PlaybackSource | _DeviceSource = _PlaybackSource(Path(playback_path))
    else:
        context = None
        if list_devices is None:
            context = rs.context()
            list_devices = lambda: list(context.query_devices())  # noqa: E731
        source = _DeviceSource(config.serial, list_devices, context)
    return RealSenseCamera(config, T_hand_cam, source, sleep)
