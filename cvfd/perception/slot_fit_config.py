"""The options of the slot-pose fit (:class:`SlotFitConfig`, ``[perception]``'s slot fit)
and its refusal (:class:`SlotEstimateRejected`, naming one of :data:`CHECKS`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from cvfd.errors import ConfigError, PerceptionError


class SlotEstimateRejected(PerceptionError):
    """The image does not support a trustworthy slot pose. ``check`` names the failed
    check (one of :data:`CHECKS`); ``diagnostics`` holds the numbers measured so far."""

    def __init__(self, message: str, check: str, diagnostics: dict | None = None) -> None:
        super().__init__(message)
        self.check = check
        self.diagnostics = dict(diagnostics or {})


#: Names of the sanity checks (``SlotEstimateRejected.check``).
CHECKS = (
    "prompt",
    "mask",
    "mask_area",
    "rim_points",
    "plane",
    "edge_points",
    "rim_coverage",
    "radius",
    "circle",
    "prior_distance",
    "prior_axis",
    "spec_angle",
    "quality",
)


@dataclass(frozen=True)
class SlotFitConfig:
    """Parameters and sanity limits of :func:`estimate_slot_pose` (SI units: m, rad;
    ``_px`` in pixels).

    Defaults are set from the panel's tolerances: the conveyor stops within +-10 mm
    and +-2 deg, manufacturing scatters a slot by about 1 mm and 1 deg (clipped at 3
    sigma); the D415's depth at 0.2-0.3 m is noisy by about 0.3 mm and quantised to 1 mm.

    Attributes
    ----------
    rim_band_face_fraction : float
        Width of the band outside the mask used for the face plane, as a fraction of
        the collar face's expected width in px (keeps the band on the face).
    min_rim_band_px : int
        Least band width (px), for distant views where the face is thin.
    plane_ransac_threshold_m : float
        RANSAC inlier distance of the face plane (m): about 4 sigma of the depth noise.
    plane_ransac_iterations : int
        RANSAC iterations (the band's outliers are a minority: few are needed).
    face_tolerance_m : float
        Least distance (m) from the plane within which a pixel counts as the face when
        the rim is traced (three times the plane's rms if that is larger).
    edge_sigma_px : float
        1-sigma scatter of an edge point across the rim (px): the half-pixel
        quantisation of the midpoints, about 0.3 px, plus mixed pixels.
    radius_prior_sigma_m : float
        Weight of the spec's bore radius in the circle fit (1-sigma, m).
    circle_huber_scale : float
        Residual (in edge sigmas) above which the circle fit's loss turns linear.
    axis_prior_azimuth_sigma_rad : float
        Prior 1-sigma of the slot axis about the vertical (rad): the conveyor's yaw
        error (uniform +-2 deg, 1.2 deg rms) and the slot azimuth scatter.
    axis_prior_elevation_sigma_rad : float
        Prior 1-sigma of the slot angle below the horizontal (rad): the spec's angle
        is manufactured to about 1 deg.
    position_sigma_floor_m : float
        Added (in quadrature) to the fit's position sigma (m): calibration and the
        pixel grid, which the residuals do not show.
    axis_sigma_floor_rad : float
        Added (in quadrature) to the reported axis sigma (rad), for the same reason
        and for the z16 stream's 1 mm depth steps, which correlate the plane's
        residuals (measured: errors about 0.2 deg median, 0.6 deg p95 at 0.2-0.3 m
        while the residuals promise 0.05 deg). Not used in the prior's weighting.
    min_mask_area_ratio, max_mask_area_ratio : float
        Plausible mask area relative to the expected ellipse of the opening.
    min_rim_points : int
        Least band pixels with valid depth for the face plane.
    min_rim_valid_fraction : float
        Least fraction of the band's pixels with valid depth.
    max_plane_rms_m : float
        Largest rms (m) of the face plane's inliers: a larger one is not a flat face.
    min_band_inlier_fraction : float
        Least fraction of the band's depth points on the first (RANSAC) plane: the band
        may hold much else where the mask leaks through a gap in the face's depth.
    min_plane_inlier_fraction : float
        Least fraction of the face annulus' depth points on the refitted plane.
    min_edge_points : int
        Least rim edge points for the circle.
    min_rim_coverage : float
        Least fraction of the rim's angular bins (around the fitted centre) holding
        edge points: a short arc fixes the centre poorly.
    max_radius_error_m : float
        Largest difference (m) between the fitted and the spec's bore radius: a mask of
        another round thing (the collar's outside, a pod) is refused by it.
    max_circle_rms_m : float
        Largest robust rms (m) of the edge points about the circle.
    max_prior_distance_m : float
        Largest distance (m) of the estimated centre from the prior's: the stopping
        error (10 mm, plus the yaw's lever on far tubes) and scatter stay within it, a
        neighbouring slot (8 cm or more away) does not.
    max_prior_axis_angle_rad : float
        Largest angle (rad) between the measured axis and the prior's.
    max_spec_angle_error_rad : float
        Largest difference (rad) between the measured slot angle below the horizontal
        and the spec's (the yaw does not change it; scatter is up to 3 deg).
    min_quality : float
        Estimates of lower quality (see :func:`~cvfd.perception.rim_geometry._quality`) are refused.
    seed : int
        Seed of the RANSAC (results are reproducible).
    """

    rim_band_face_fraction: float = 0.8
    min_rim_band_px: int = 2
    plane_ransac_threshold_m: float = 0.0015
    plane_ransac_iterations: int = 200
    face_tolerance_m: float = 0.0015
    edge_sigma_px: float = 0.35
    radius_prior_sigma_m: float = 0.0005
    circle_huber_scale: float = 2.0
    axis_prior_azimuth_sigma_rad: float = math.radians(1.5)
    axis_prior_elevation_sigma_rad: float = math.radians(1.0)
    position_sigma_floor_m: float = 0.0003
    axis_sigma_floor_rad: float = math.radians(0.3)

    min_mask_area_ratio: float = 0.4
    max_mask_area_ratio: float = 1.6
    min_rim_points: int = 40
    min_rim_valid_fraction: float = 0.3
    max_plane_rms_m: float = 0.0015
    min_band_inlier_fraction: float = 0.25
    min_plane_inlier_fraction: float = 0.7
    min_edge_points: int = 24
    min_rim_coverage: float = 0.5
    max_radius_error_m: float = 0.0015
    max_circle_rms_m: float = 0.001
    max_prior_distance_m: float = 0.025
    max_prior_axis_angle_rad: float = math.radians(8.0)
    max_spec_angle_error_rad: float = math.radians(6.0)
    min_quality: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if name == "seed":
                continue
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"slot fit: {name} must be a finite number >= 0, got {value!r}")
        for name in (
            "plane_ransac_threshold_m",
            "face_tolerance_m",
            "edge_sigma_px",
            "radius_prior_sigma_m",
            "circle_huber_scale",
            "axis_prior_azimuth_sigma_rad",
            "axis_prior_elevation_sigma_rad",
            "max_plane_rms_m",
            "max_radius_error_m",
            "max_circle_rms_m",
            "max_prior_distance_m",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"slot fit: {name} must be > 0, got {getattr(self, name)!r}")
        if not self.min_mask_area_ratio < self.max_mask_area_ratio:
            raise ConfigError("slot fit: min_mask_area_ratio must be below max_mask_area_ratio")
        if self.plane_ransac_iterations < 1 or self.min_rim_points < 3 or self.min_edge_points < 3:
            raise ConfigError(
                "slot fit: plane_ransac_iterations >= 1, min_rim_points >= 3 and min_edge_points >= 3 are needed"
            )
        for name in (
            "min_rim_valid_fraction",
            "min_band_inlier_fraction",
            "min_plane_inlier_fraction",
            "min_rim_coverage",
            "min_quality",
        ):
            if getattr(self, name) > 1:
                raise ConfigError(f"slot fit: {name} must be in [0, 1], got {getattr(self, name)!r}")
