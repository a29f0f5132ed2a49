"""The slot's pose from one RGB-D image: segment the opening, fit the collar's face.

:func:`estimate_slot_pose` turns a :class:`~cvfd.perception.types.SlotObservation` (the
frame, the camera pose, the slot prior) into a :class:`~cvfd.perception.types.SlotEstimate`
or refuses with :class:`SlotEstimateRejected` (a :class:`~cvfd.errors.PerceptionError`)
saying which check failed, so that the caller may retake the image from another view.
Steps: the prior's centre as a prompt, the segmenter's mask, the face plane around it (RANSAC, then SVD), the rim
traced against the plane, a robust circle, the plane's normal fused with the prior's axis, then the checks of
:class:`SlotFitConfig`. The slot frame: origin at the circle's centre, z the axis into the tube, x the prior's x
projected onto the plane, y = z x x.

Frames: ``cam`` is the camera's optical frame (OpenCV: x right, y down, z forward),
``base`` the robot base; points are (N, 3) in metres.

Design notes: docs/design/slot-pose-fit.md
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.hal.types import CameraIntrinsics
from cvfd.perception.rim_geometry import (
    _angle,
    _Circle,
    _fit_circle,
    _fit_plane,
    _fuse_axis,
    _Plane,
    _project,
    _quality,
    _refine_plane,
    _rim_edges,
    _Roi,
    _slot_angle,
    _unit,
    pixel_rays,
)
from cvfd.perception.slot_fit_config import CHECKS, SlotEstimateRejected, SlotFitConfig
from cvfd.perception.types import Segmenter, SlotEstimate, SlotObservation

__all__ = ["CHECKS", "DIAGNOSTICS", "SlotEstimateRejected", "SlotFitConfig", "estimate_slot_pose", "pixel_rays"]

#: Least depth (m) in front of the camera for the prior's slot centre to count as in view.
MIN_PROMPT_DEPTH_M = 0.05
#: Margin (px) inside the face's annulus when the plane is refitted (keeps the rim's
#: and the collar edge's mixed pixels out).
FACE_MARGIN_PX = 1.5


# ------------------------------------------------------------------------------ steps


@dataclass(frozen=True)
class _PriorView:
    """Where the prior puts the slot in the image. ``prompt_uv`` (2,) px; ``depth_m``:
    the centre's z in the camera; ``radius_px``: the bore's radius there; ``area_px``:
    the opening's expected area (the ellipse of a circle seen at ``obliquity_rad``);
    ``face_width_px``: the collar face's radial width there."""

    prompt_uv: np.ndarray
    depth_m: float
    radius_px: float
    area_px: float
    obliquity_rad: float
    face_width_px: float


def _reject(check: str, message: str, diagnostics: dict) -> SlotEstimateRejected:
    return SlotEstimateRejected(f"slot pose ({check}): {message}", check, diagnostics)


def _prior_view(obs: SlotObservation) -> _PriorView:
    """Project the prior's slot centre into the image (see :class:`_PriorView`)."""
    prior, intr = obs.prior, obs.frame.intrinsics
    T_cam_slot = obs.T_base_cam.inverse() * prior.T_base_slot
    centre = T_cam_slot.translation
    if not centre[2] > MIN_PROMPT_DEPTH_M:
        raise _reject(
            "prompt",
            f"the slot's prior centre is {'behind' if centre[2] <= 0 else 'at'} the camera "
            f"(z = {centre[2]:.3f} m): the camera does not look at slot {prior.slot_id}; move it "
            "to the slot's view pose",
            {"prompt_depth_m": float(centre[2])},
        )
    uv = _project(intr, centre)[0]
    if not (0.0 <= uv[0] <= intr.width - 1 and 0.0 <= uv[1] <= intr.height - 1):
        raise _reject(
            "prompt",
            f"the slot's prior centre projects to ({uv[0]:.0f}, {uv[1]:.0f}), outside the "
            f"{intr.width}x{intr.height} image: slot {prior.slot_id} is not in view; move the "
            "camera to its view pose",
            {"prompt_uv": uv.tolist()},
        )
    focal = 0.5 * (intr.fx + intr.fy)
    z = float(centre[2])
    radius_px = focal * prior.slot_diameter_m / 2 / z
    obliquity = _angle(T_cam_slot.rotation[:, 2], _unit(centre))
    face_px = focal * (prior.collar_outer_diameter_m - prior.slot_diameter_m) / 2 / z
    return _PriorView(uv, z, radius_px, math.pi * radius_px**2 * math.cos(obliquity), obliquity, face_px)


def _checked_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise _reject(
            "mask",
            f"the segmenter returned a {mask.dtype} mask of shape {mask.shape}, expected bool "
            f"{shape}: a bug in the segmenter",
            {},
        )
    return mask


def _check_plane(plane: _Plane, min_inlier_fraction: float, cfg: SlotFitConfig, diag: dict) -> None:
    if plane.rms_m > cfg.max_plane_rms_m or plane.inlier_fraction < min_inlier_fraction:
        raise _reject(
            "plane",
            f"the depth around the opening is not a flat face: rms {plane.rms_m * 1e3:.2f} mm "
            f"(allowed {cfg.max_plane_rms_m * 1e3:.2f}), {plane.inlier_fraction:.0%} on the plane "
            f"(need {min_inlier_fraction:.0%}); retake the image from another view",
            diag,
        )


def _trace_rim(
    roi: _Roi,
    plane: _Plane,
    intr: CameraIntrinsics,
    reach_px: int,
    radius_m: float,
    band_m: float,
    pixel_m: float,
    cfg: SlotFitConfig,
    diag: dict,
    around: _Circle | None = None,
) -> tuple[np.ndarray, _Circle]:
    """The rim's edge points (N, 2) px against ``plane`` and the circle fitted to their
    rays' intersections with it; records the counts and the circle in ``diag``.

    With ``around`` (an earlier circle), only the edges within ``band_m`` of it and
    with the hole on their inner side count: where the mask leaks out of the face (a
    gap in its depth), the face's outer edge and the tube's edges are also "face next
    to hole", but they lie farther out or face the other way."""
    tolerance = max(cfg.face_tolerance_m, 3.0 * plane.rms_m)
    rim_uv, outward = _rim_edges(roi, plane, reach_px, tolerance)
    rays = pixel_rays(intr, rim_uv)
    edge_points = rays * (plane.offset / (rays @ plane.normal))[:, None]
    if around is not None and len(rim_uv):
        radial = edge_points - around.centre_cam
        rho = np.linalg.norm(np.cross(radial, plane.normal), axis=1)
        centre_uv = _project(intr, around.centre_cam)[0]
        inward_hole = np.sum(outward * (rim_uv - centre_uv), axis=1) > 0.0
        keep = (np.abs(rho - around.radius_m) <= band_m) & inward_hole
        rim_uv, edge_points = rim_uv[keep], edge_points[keep]
    diag["edge_points"] = len(rim_uv)
    if len(rim_uv) < cfg.min_edge_points:
        raise _reject(
            "edge_points",
            f"only {len(rim_uv)} points on the rim's edge (need {cfg.min_edge_points}): "
            "the opening's edge is not seen against the face; retake the image",
            diag,
        )
    circle = _fit_circle(edge_points, plane, radius_m, cfg.edge_sigma_px * pixel_m, cfg)
    diag.update(
        rim_coverage=circle.coverage,
        circle_radius_m=circle.radius_m,
        radius_error_m=circle.radius_m - radius_m,
        circle_rms_m=circle.rms_m,
    )
    return rim_uv, circle


# ------------------------------------------------------------------------------ the API


def estimate_slot_pose(
    obs: SlotObservation, segmenter: Segmenter, config: SlotFitConfig = SlotFitConfig()
) -> SlotEstimate:
    """The slot's pose in the robot base frame from one image (see the module's
    description for the algorithm).

    Parameters
    ----------
    obs : SlotObservation
        ``frame`` (colour (H, W, 3) uint8, depth (H, W) float32 m, 0 = none),
        ``T_base_cam`` (the camera's optical frame at capture), ``prior``.
    segmenter : Segmenter
        Finds the opening's mask around the prompt.
    config : SlotFitConfig

    Returns
    -------
    SlotEstimate
        ``T_base_slot`` (origin at the mouth's centre, z along the axis into the
        tube, x the prior's x projected onto the face); ``position_sigma_m``,
        ``axis_sigma_rad`` (1-sigma, from the residuals and point counts plus floors);
        ``quality`` in [0, 1]; ``mask`` (H, W) bool; ``prompt_uv`` (2,); ``rim_uv``
        (N, 2) the rim's edge points; ``diagnostics`` (see :data:`DIAGNOSTICS`).

    Raises
    ------
    SlotEstimateRejected
        A sanity check failed (``check`` names it); a PerceptionError.
    PerceptionError
        The segmenter found no opening.
    """
    cfg, frame, prior = config, obs.frame, obs.prior
    depth = np.asarray(frame.depth_m)
    intr = frame.intrinsics
    view = _prior_view(obs)
    diag: dict = {
        "prompt_uv": view.prompt_uv.tolist(),
        "prompt_depth_m": view.depth_m,
        "expected_radius_px": view.radius_px,
        "expected_area_px": view.area_px,
        "view_obliquity_rad": view.obliquity_rad,
    }

    seg = segmenter.segment(frame, view.prompt_uv, view.radius_px)
    mask = _checked_mask(seg.mask, depth.shape)
    area = int(mask.sum())
    diag.update(segmenter_score=float(seg.score), mask_area_px=area, mask_area_ratio=area / view.area_px)
    if area == 0 or not cfg.min_mask_area_ratio <= area / view.area_px <= cfg.max_mask_area_ratio:
        raise _reject(
            "mask_area",
            f"the mask's area is {area} px, {area / view.area_px:.2f} x the "
            f"{view.area_px:.0f} px expected (allowed {cfg.min_mask_area_ratio:g}-"
            f"{cfg.max_mask_area_ratio:g}): the segmenter found something other than the "
            "slot's opening; retake the image from another view",
            diag,
        )

    band_px = max(cfg.min_rim_band_px, int(round(cfg.rim_band_face_fraction * view.face_width_px)))
    reach = max(int(math.ceil(view.face_width_px)), band_px) + 2
    roi = _Roi.around(depth, mask, intr, reach + 2)
    band = roi.dilated_mask(band_px) & ~roi.mask
    valid_band = band & roi.valid
    n_band, n_valid = int(band.sum()), int(valid_band.sum())
    diag.update(rim_band_px=band_px, rim_pixels=n_band, rim_points=n_valid)
    if n_valid < cfg.min_rim_points or n_valid < cfg.min_rim_valid_fraction * n_band:
        raise _reject(
            "rim_points",
            f"only {n_valid} of the {n_band} pixels around the opening have depth (need "
            f"{cfg.min_rim_points} and {cfg.min_rim_valid_fraction:.0%}): the collar's face "
            "is not seen; retake the image from another view",
            diag,
        )
    plane = _fit_plane(roi.points[valid_band], cfg)
    diag.update(plane_rms_m=plane.rms_m, plane_inliers=plane.n_inliers, plane_inlier_fraction=plane.inlier_fraction)
    _check_plane(plane, cfg.min_band_inlier_fraction, cfg, diag)

    # The rim is traced against the RANSAC plane, then again keeping only the edges near
    # that first circle; the plane is refitted to the face's annulus around it (see
    # _refine_plane) and the rim traced a last time against that plane.
    pixel_m = view.depth_m / (0.5 * (intr.fx + intr.fy))
    radius = prior.slot_diameter_m / 2
    diag["expected_radius_m"] = radius
    # Half the face's width: the rim's edges lie within it of the circle, the face's
    # outer edge does not.
    band_m = (prior.collar_outer_diameter_m - prior.slot_diameter_m) / 4
    _, circle = _trace_rim(roi, plane, intr, reach, radius, band_m, pixel_m, cfg, diag)
    _, circle = _trace_rim(roi, plane, intr, reach, radius, band_m, pixel_m, cfg, diag, around=circle)
    near = roi.dilated_mask(reach) & ~roi.mask & roi.valid
    plane = _refine_plane(
        roi.points[near], plane, circle, prior.collar_outer_diameter_m / 2, FACE_MARGIN_PX * pixel_m, cfg
    )
    diag.update(plane_rms_m=plane.rms_m, plane_inliers=plane.n_inliers, plane_inlier_fraction=plane.inlier_fraction)
    _check_plane(plane, cfg.min_plane_inlier_fraction, cfg, diag)
    rim_uv, circle = _trace_rim(roi, plane, intr, reach, radius, band_m, pixel_m, cfg, diag, around=circle)
    if circle.coverage < cfg.min_rim_coverage:
        raise _reject(
            "rim_coverage",
            f"the rim's edge is seen over {circle.coverage:.0%} of its circumference "
            f"(need {cfg.min_rim_coverage:.0%}): too little to place the centre; retake "
            "the image from a view looking more along the slot",
            diag,
        )
    if abs(circle.radius_m - radius) > cfg.max_radius_error_m:
        raise _reject(
            "radius",
            f"the opening's radius is {circle.radius_m * 1e3:.1f} mm, the spec's "
            f"{radius * 1e3:.1f} mm (allowed +-{cfg.max_radius_error_m * 1e3:.1f} mm): the mask is "
            "not this slot's bore (or the panel spec is wrong); retake the image",
            diag,
        )
    if circle.rms_m > cfg.max_circle_rms_m:
        raise _reject(
            "circle",
            f"the rim's edge points scatter {circle.rms_m * 1e3:.2f} mm about the circle "
            f"(allowed {cfg.max_circle_rms_m * 1e3:.2f} mm): the edge is not round; retake the "
            "image",
            diag,
        )

    # To the base frame; the checks use the measured axis, the pose the fused one.
    R_bc, t_bc = obs.T_base_cam.rotation, obs.T_base_cam.translation
    centre = R_bc @ circle.centre_cam + t_bc
    n_data = R_bc @ plane.normal
    z_prior, x_prior = prior.T_base_slot.rotation[:, 2], prior.T_base_slot.rotation[:, 0]
    # The fusion weighs the data by the fit's own sigma; the floor (errors the residuals
    # do not show) widens the reported sigma only: in the weights it would pull a
    # well-measured axis towards a prior that is off by the arrival error.
    axis, axis_sigma, prior_share = _fuse_axis(n_data, plane.axis_sigma_rad, z_prior, cfg)
    axis_sigma = math.hypot(axis_sigma, cfg.axis_sigma_floor_rad)
    distance = float(np.linalg.norm(centre - prior.T_base_slot.translation))
    axis_to_prior = _angle(n_data, z_prior)
    angle_error = _slot_angle(n_data) - prior.slot_angle_rad
    diag.update(
        distance_to_prior_m=distance,
        axis_angle_to_prior_rad=axis_to_prior,
        slot_angle_rad=_slot_angle(n_data),
        slot_angle_error_rad=angle_error,
        axis_prior_weight=prior_share,
    )
    if distance > cfg.max_prior_distance_m:
        raise _reject(
            "prior_distance",
            f"the opening found is {distance * 1e3:.0f} mm from where the prior puts "
            f"slot {prior.slot_id} (allowed {cfg.max_prior_distance_m * 1e3:.0f} mm): "
            "probably a neighbouring slot; check the panel's position and spec, then "
            "retake the image",
            diag,
        )
    if axis_to_prior > cfg.max_prior_axis_angle_rad:
        raise _reject(
            "prior_axis",
            f"the measured slot axis is {math.degrees(axis_to_prior):.1f} deg from the "
            f"prior's (allowed {math.degrees(cfg.max_prior_axis_angle_rad):.1f}): the face "
            "seen is not this slot's; retake the image from another view",
            diag,
        )
    if abs(angle_error) > cfg.max_spec_angle_error_rad:
        raise _reject(
            "spec_angle",
            f"the measured slot angle is {math.degrees(_slot_angle(n_data)):.1f} deg below "
            f"the horizontal, the spec says {math.degrees(prior.slot_angle_rad):.1f} (allowed "
            f"+-{math.degrees(cfg.max_spec_angle_error_rad):.1f}): check the panel spec, or "
            "retake the image",
            diag,
        )

    quality = _quality(seg.score, circle.coverage, circle.radius_m - radius, plane, circle.rms_m, cfg)
    diag["quality"] = quality
    if quality < cfg.min_quality:
        raise _reject(
            "quality",
            f"the fit's quality is {quality:.2f} (need {cfg.min_quality:.2f}): rim coverage "
            f"{circle.coverage:.0%}, plane rms {plane.rms_m * 1e3:.2f} mm, radius off by "
            f"{abs(circle.radius_m - radius) * 1e3:.2f} mm; retake the image",
            diag,
        )

    x_axis = _unit(x_prior - (x_prior @ axis) * axis)
    rotation = np.column_stack([x_axis, np.cross(axis, x_axis), axis])
    position_sigma = math.sqrt(circle.centre_sigma_m**2 + plane.offset_sigma_m**2 + cfg.position_sigma_floor_m**2)
    return SlotEstimate(
        T_base_slot=pin.SE3(rotation, centre),
        position_sigma_m=position_sigma,
        axis_sigma_rad=axis_sigma,
        quality=quality,
        mask=mask,
        prompt_uv=view.prompt_uv,
        rim_uv=rim_uv,
        diagnostics=diag,
    )


#: Keys of :attr:`SlotEstimate.diagnostics` (SI units; px for image quantities; a
#: rejection's diagnostics hold those measured before the failed check).
DIAGNOSTICS = (
    "prompt_uv",
    "prompt_depth_m",
    "expected_radius_px",
    "expected_area_px",
    "view_obliquity_rad",
    "segmenter_score",
    "mask_area_px",
    "mask_area_ratio",
    "rim_band_px",
    "rim_pixels",
    "rim_points",
    "plane_rms_m",
    "plane_inliers",
    "plane_inlier_fraction",
    "edge_points",
    "rim_coverage",
    "circle_radius_m",
    "expected_radius_m",
    "radius_error_m",
    "circle_rms_m",
    "distance_to_prior_m",
    "axis_angle_to_prior_rad",
    "slot_angle_rad",
    "slot_angle_error_rad",
    "axis_prior_weight",
    "quality",
)
