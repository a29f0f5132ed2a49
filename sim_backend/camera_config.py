"""The simulated D415's configuration (:class:`SimCameraConfig`) and injected faults (:class:`CameraFaults`).

Plain frozen dataclasses, checked on construction (a :class:`~cvfd.errors.ConfigError` says which field is
wrong), that :class:`sim_backend.camera.SimCamera` renders with: the colour stream's intrinsics (px), the
depth range (m), the stereo noise, dropout and colour model, the seed, and the faults (dropped frames, depth
holes: base-frame spheres in metres). Units are SI, pixel quantities in px.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cvfd.errors import ConfigError
from cvfd.hal.types import CameraIntrinsics

#: The z16 depth stream's unit (RealSense "depth scale"): 1 mm per count.
Z16_DEPTH_SCALE_M = 0.001
#: Largest value of a z16 count.
Z16_MAX_COUNT = 65535


@dataclass(frozen=True)
class DepthHole:
    """A region where the depth sensor sees nothing: every pixel whose surface point lies
    within ``radius_m`` of ``center_base_m`` (``[x, y, z]``, m, robot base frame) gets
    depth 0 (colour is unaffected), e.g. a black or wet slot mouth."""

    center_base_m: tuple[float, float, float]
    radius_m: float

    def __post_init__(self) -> None:
        c = tuple(float(x) for x in self.center_base_m)
        if len(c) != 3 or not np.all(np.isfinite(c)):
            raise ConfigError(f"depth hole: centre must be [x, y, z] in metres, got {self.center_base_m!r}")
        if not (np.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise ConfigError(f"depth hole: radius must be > 0 m, got {self.radius_m!r}")
        object.__setattr__(self, "center_base_m", c)


@dataclass(frozen=True)
class CameraFaults:
    """Faults the simulated camera injects (all off by default).

    Attributes
    ----------
    drop_probability : float
        Probability in [0, 1] that a capture gets no frame: :meth:`~sim_backend.camera.SimCamera.capture`
        raises :class:`~cvfd.errors.CameraError` saying the frame timed out, as
        pyrealsense2's ``wait_for_frames`` does when the camera stalls.
    depth_holes : tuple of DepthHole
        Regions (base-frame spheres) whose surfaces return no depth in every frame.
        ``(center_base_m, radius_m)`` pairs are accepted and converted.
    """

    drop_probability: float = 0.0
    depth_holes: tuple[DepthHole, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_probability <= 1.0:
            raise ConfigError(f"camera faults: drop probability must be in [0, 1], got {self.drop_probability!r}")
        holes = tuple(h if isinstance(h, DepthHole) else DepthHole(*h) for h in self.depth_holes)
        object.__setattr__(self, "depth_holes", holes)

    @property
    def any(self) -> bool:
        """Whether any fault is switched on."""
        return self.drop_probability > 0.0 or bool(self.depth_holes)


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated D415's streams and noise model (SI units; pixel quantities in px).

    Intrinsics: a D415 colour stream at 640x480 (4:3 crop of its 69x42 degree sensor):
    fx = fy = 605 px, i.e. 55.7 x 43.3 degrees field of view; the principal point a pixel
    or two off centre, as on a real unit. Depth is aligned to colour, so it shares them.

    Depth noise (``noise=True``): per pixel, independent, Gaussian with the stereo RMS
    error of Intel's D400 tuning guide, ``sigma_z = z**2 * subpixel_px /
    (stereo_focal_px * stereo_baseline_m)``: 0.22 mm at 0.3 m, 2.4 mm at 1 m with the
    defaults (55 mm baseline, 0.08 px subpixel, depth stream at 640x480, focal about the
    colour one). Then quantised to ``depth_unit_m`` (the z16 stream's depth scale
    0.001 m: whole millimetres; 0 disables quantisation); so at short range the
    quantisation (std 0.29 mm) dominates, as on the real sensor.

    Missing depth (``noise=True``): outside ``[min_depth_m, max_depth_m]``; on the far
    side of a depth discontinuity (a pixel whose depth exceeds that of a pixel within
    ``edge_band_px`` (Chebyshev distance) by more than ``edge_min_jump_m``), with
    probability ``edge_dropout_probability``: the stereo shadow and the matching window's
    ragged edges; on surfaces whose albedo (Rec. 709 luma of the object's colour) is below
    ``dark_albedo_threshold``, in blobs of about ``dark_blob_sigma_px`` covering a
    fraction ``dark_dropout_probability`` of them (dark surfaces return too little of the
    projector's pattern).

    Colour: ``albedo * (ambient + (1 - ambient) * cos(incidence))`` (light at the camera),
    ``background_rgb`` where a ray hits nothing, plus (``noise=True``) Gaussian noise of
    ``color_noise_std`` 8-bit levels per channel.

    ``noise=False`` gives the exact render: the ray-cast z-depth (float32) and the shaded
    colour, no noise, no quantisation, no dropouts; the depth range still applies.
    Faults (``faults``) are independent of ``noise``.
    """

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 605.0
    fy_px: float = 605.0
    cx_px: float = 321.3
    cy_px: float = 238.6

    min_depth_m: float = 0.16
    max_depth_m: float = 3.0

    noise: bool = True
    stereo_baseline_m: float = 0.055
    stereo_focal_px: float = 605.0
    subpixel_px: float = 0.08
    depth_unit_m: float = Z16_DEPTH_SCALE_M

    edge_band_px: int = 2
    edge_min_jump_m: float = 0.01
    edge_dropout_probability: float = 0.9

    dark_albedo_threshold: float = 0.12
    dark_dropout_probability: float = 0.6
    dark_blob_sigma_px: float = 3.0

    color_noise_std: float = 2.0
    ambient: float = 0.25
    background_rgb: tuple[float, float, float] = (0.18, 0.18, 0.2)

    seed: int = 0
    faults: CameraFaults = field(default_factory=CameraFaults)

    def __post_init__(self) -> None:
        positive = {
            "width_px": self.width_px,
            "height_px": self.height_px,
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "min_depth_m": self.min_depth_m,
            "stereo_baseline_m": self.stereo_baseline_m,
            "stereo_focal_px": self.stereo_focal_px,
            "dark_blob_sigma_px": self.dark_blob_sigma_px,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"camera config: {name} must be > 0, got {value!r}")
        if not self.max_depth_m > self.min_depth_m:
            raise ConfigError(
                f"camera config: max_depth_m ({self.max_depth_m}) must exceed min_depth_m ({self.min_depth_m})"
            )
        for name in ("subpixel_px", "depth_unit_m", "edge_min_jump_m", "color_noise_std"):
            if getattr(self, name) < 0:
                raise ConfigError(f"camera config: {name} must be >= 0, got {getattr(self, name)!r}")
        if self.edge_band_px < 0:
            raise ConfigError(f"camera config: edge_band_px must be >= 0, got {self.edge_band_px!r}")
        for name in ("edge_dropout_probability", "dark_dropout_probability", "dark_albedo_threshold", "ambient"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"camera config: {name} must be in [0, 1], got {getattr(self, name)!r}")
        if 0.0 < self.depth_unit_m and self.depth_unit_m * Z16_MAX_COUNT < self.max_depth_m:
            raise ConfigError(
                f"camera config: depth_unit_m {self.depth_unit_m} cannot encode {self.max_depth_m} m in 16 bits"
            )

    def with_noise_scale(self, k: float) -> "SimCameraConfig":
        """This configuration with the depth noise (stereo subpixel error) and the colour
        noise multiplied by ``k``; ``k = 0``: exact images (``noise=False``)."""
        if not k >= 0:
            raise ConfigError(f"camera config: noise scale must be >= 0, got {k!r}")
        if k == 0:
            return replace(self, noise=False)
        return replace(self, subpixel_px=self.subpixel_px * k, color_noise_std=self.color_noise_std * k)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The colour (and aligned depth) stream's intrinsics, no distortion."""
        return CameraIntrinsics(
            width=self.width_px, height=self.height_px, fx=self.fx_px, fy=self.fy_px, cx=self.cx_px, cy=self.cy_px
        )

    def depth_noise_std_m(self, z_m: np.ndarray | float) -> np.ndarray | float:
        """Standard deviation (m) of the stereo depth error at z-depth ``z_m`` (m), any
        shape, before quantisation: ``z**2 * subpixel / (focal * baseline)``."""
        return np.square(z_m) * (self.subpixel_px / (self.stereo_focal_px * self.stereo_baseline_m))
