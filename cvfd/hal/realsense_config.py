"""Options of the RealSense D415 backend (``[hal.realsense]`` in the config).

Kept apart from :mod:`cvfd.hal.realsense` so that the configuration can be read
without touching librealsense.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from cvfd.errors import ConfigError
from cvfd.typed_config import check_int, check_number

#: Colour + depth modes of the D415 that cvfd uses (width, height in pixels).
D415_MODES_PX = ((640, 480), (848, 480), (1280, 720))
#: Frame rates at which the D415 streams colour and depth together (Hz).
D415_RATES_HZ = (6, 15, 30)

#: librealsense's ranges of the post-processing filters' parameters (rs2 option ranges).
SPATIAL_MAGNITUDE_RANGE = (1, 5)
SPATIAL_ALPHA_RANGE = (0.25, 1.0)
SPATIAL_DELTA_RANGE = (1.0, 50.0)
SPATIAL_HOLES_FILL_RANGE = (0, 5)
TEMPORAL_ALPHA_RANGE = (0.0, 1.0)
TEMPORAL_DELTA_RANGE = (1.0, 100.0)
TEMPORAL_PERSISTENCE_RANGE = (0, 8)

#: Hole-filling modes, in librealsense's order (option value 0, 1, 2).
HoleFillingMode = Literal["fill_from_left", "farthest_from_around", "nearest_from_around"]
HOLE_FILLING_MODES = typing.get_args(HoleFillingMode)


@dataclass(frozen=True)
class RealSenseConfig:
    """Which camera and how it streams; the depth post-processing; how it recovers.

    Attributes
    ----------
    serial : str
        Serial number of the camera to open ("" = the only one attached; with several
        attached, opening is refused and names them).
    width, height : int
        Colour and depth resolution (pixels); depth is aligned to colour.
    fps : int
        Frame rate of both streams (Hz).
    frame_timeout_s : float
        How long one wait for a frame set may take (s) before it counts as failed.
    settle_frames : int
        Frame sets dropped after each (re)start, while auto-exposure settles
        (0 = none; about 1 s of frames is what Intel's examples drop).
    reconnect_attempts : int
        After a failed wait, how many times the pipeline is restarted (device looked up
        again by serial, so a camera that re-enumerated after a USB drop is found) before
        :class:`~cvfd.errors.CameraError` is raised (0 = raise at once).
    reconnect_wait_s : float
        Pause before each restart (s): a D415 takes a few seconds to re-enumerate.
    filter_in_disparity : bool
        Run the spatial and temporal filters on disparity (1/depth) instead of depth,
        as Intel recommends: stereo error grows with depth squared but is about
        constant in disparity, so one edge threshold fits every range. (Measured with
        librealsense 2.59 on a noisy plane at 1 m: the spatial filter on depth moved it
        by +4 mm, on disparity by less than 0.1 mm.)
    spatial_filter : bool
        Edge-preserving spatial smoothing on or off.
    spatial_magnitude : int
        Its number of iterations, 1 to 5.
    spatial_smooth_alpha : float
        Its smoothing weight, 0.25 to 1 (1 = no smoothing).
    spatial_smooth_delta : float
        Its edge threshold, 1 to 50, in the filter's units (disparity or depth counts):
        a step larger than this is an edge and is not smoothed across.
    spatial_holes_fill : int
        Its own hole filling, 0 (off) to 5 (unlimited): pixels filled along a scan line.
    temporal_filter : bool
        Temporal smoothing over ``temporal_frames`` consecutive frame sets of one capture
        (the camera is at rest while it captures) on or off. Its history is reset at each
        capture, so that views from different poses are never blended.
    temporal_frames : int
        Frame sets that one capture runs through the temporal filter (>= 1); the last
        one is returned. Used only with ``temporal_filter``.
    temporal_smooth_alpha : float
        Weight of the newest frame, 0 to 1 (1 = no smoothing).
    temporal_smooth_delta : float
        Edge threshold, 1 to 100, in the filter's units: a larger change is motion.
    temporal_persistence : int
        librealsense's persistence mode 0 to 8: when a pixel without depth keeps the last
        valid value (0 = never, 3 = valid in 2 of the last 4 frames, 8 = always).
    hole_filling : bool
        Fill the pixels left without depth from their neighbours. Off by default: it
        invents depth, e.g. across a dark slot mouth.
    hole_filling_mode : str
        ``"fill_from_left"``, ``"farthest_from_around"`` (the safe one: the hole gets
        the background's depth) or ``"nearest_from_around"``.
    """

    serial: str = ""
    width: int = 640
    height: int = 480
    fps: int = 30
    frame_timeout_s: float = 1.0
    settle_frames: int = 30
    reconnect_attempts: int = 3
    reconnect_wait_s: float = 2.0
    filter_in_disparity: bool = True
    spatial_filter: bool = True
    spatial_magnitude: int = 2
    spatial_smooth_alpha: float = 0.5
    spatial_smooth_delta: float = 20.0
    spatial_holes_fill: int = 0
    temporal_filter: bool = True
    temporal_frames: int = 5
    temporal_smooth_alpha: float = 0.4
    temporal_smooth_delta: float = 20.0
    temporal_persistence: int = 3
    hole_filling: bool = False
    hole_filling_mode: HoleFillingMode = "farthest_from_around"

    def __post_init__(self) -> None:
        if not isinstance(self.serial, str):
            raise ConfigError(
                f"hal.realsense.serial: expected the camera's serial number as a string, got {self.serial!r}"
            )
        if (self.width, self.height) not in D415_MODES_PX:
            raise ConfigError(
                f"hal.realsense: {self.width}x{self.height} is not a D415 mode cvfd uses; "
                "choose 640x480, 848x480 or 1280x720"
            )
        if self.fps not in D415_RATES_HZ:
            raise ConfigError(
                f"hal.realsense.fps: {self.fps} Hz; the D415 streams colour and depth together at 6, 15 or 30 Hz"
            )
        check_number(_key("frame_timeout_s"), self.frame_timeout_s, 0.0, low_open=True)
        check_number(_key("reconnect_wait_s"), self.reconnect_wait_s, 0.0)
        for key, low_count in (("settle_frames", 0), ("reconnect_attempts", 0), ("temporal_frames", 1)):
            check_int(_key(key), getattr(self, key), low_count)
        check_int(_key("spatial_magnitude"), self.spatial_magnitude, *SPATIAL_MAGNITUDE_RANGE)
        check_int(_key("spatial_holes_fill"), self.spatial_holes_fill, *SPATIAL_HOLES_FILL_RANGE)
        check_int(_key("temporal_persistence"), self.temporal_persistence, *TEMPORAL_PERSISTENCE_RANGE)
        for key, (low, high) in (
            ("spatial_smooth_alpha", SPATIAL_ALPHA_RANGE),
            ("spatial_smooth_delta", SPATIAL_DELTA_RANGE),
            ("temporal_smooth_alpha", TEMPORAL_ALPHA_RANGE),
            ("temporal_smooth_delta", TEMPORAL_DELTA_RANGE),
        ):
            check_number(_key(key), getattr(self, key), low, high)
        if self.hole_filling_mode not in HOLE_FILLING_MODES:
            raise ConfigError(
                f"hal.realsense.hole_filling_mode: {self.hole_filling_mode!r}; choose one of {list(HOLE_FILLING_MODES)}"
            )


def _key(name: str) -> str:
    return f"hal.realsense.{name}"
