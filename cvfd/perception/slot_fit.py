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

import cv2
import numpy as np
import open3d as o3d
import pinocchio as pin
from scipy.optimize import least_squares

from cvfd.hal.types import CameraIntrinsics
from cvfd.perception.slot_fit_config import CHECKS, SlotEstimateRejected, SlotFitConfig
from cvfd.perception.types import Segmenter, SlotEstimate, SlotObservation

__all__ = ["CHECKS", "DIAGNOSTICS", "SlotEstimateRejected", "SlotFitConfig", "estimate_slot_pose", "pixel_rays"]

#: Least depth (m) in front of the camera for the prior's slot centre to count as in view.
MIN_PROMPT_DEPTH_M = 0.05
#: Margin (px) inside the face's annulus when the plane is refitted (keeps the rim's
#: and the collar edge's mixed pixels out).
FACE_MARGIN_PX = 1.5
#: Angular bins around the fitted circle for the rim's coverage.
COVERAGE_BINS = 36
#: The robot base's up direction (base frame): slot angles are measured below the horizontal.
BASE_UP = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------ geometry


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


@dataclass(frozen=True)
class _Plane:
    """The face plane in the camera frame: points ``p`` with ``normal @ p = offset``;
    ``normal`` (3,) unit, pointing away from the camera (into the tube). ``rms_m`` of
    the inliers, their count and fraction of the band, ``axis_sigma_rad``: 1-sigma of
    the normal's direction from the residuals and the inliers' spread."""

    normal: np.ndarray
    offset: float
    rms_m: float
    n_inliers: int
    inlier_fraction: float
    axis_sigma_rad: float
    offset_sigma_m: float


@dataclass(frozen=True)
class _Circle:
    """The rim circle in the plane: ``centre_cam`` (3,) m, ``radius_m``; 1-sigma of the
    in-plane centre ``centre_sigma_m``; robust rms of the edge points about it and the
    fraction of angular bins they cover."""

    centre_cam: np.ndarray
    radius_m: float
    centre_sigma_m: float
    rms_m: float
    coverage: float


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between unit vectors ``a`` and ``b``, accurate at small angles."""
    return float(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


def pixel_rays(intrinsics: CameraIntrinsics, uv: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame ray directions with z = 1 through pixels ``uv`` (N, 2),
    undistorted with the intrinsics' Brown-Conrady coefficients where they are not 0."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if any(intrinsics.distortion):
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), intrinsics.K, np.asarray(intrinsics.distortion)).reshape(-1, 2)
    else:
        xy = np.column_stack([(uv[:, 0] - intrinsics.cx) / intrinsics.fx, (uv[:, 1] - intrinsics.cy) / intrinsics.fy])
    return np.column_stack([xy, np.ones(len(xy))])


def _project(intrinsics: CameraIntrinsics, p_cam: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of camera-frame points (N, 3), with the intrinsics' distortion."""
    p = np.atleast_2d(np.asarray(p_cam, dtype=float))
    if any(intrinsics.distortion):
        uv, _ = cv2.projectPoints(
            p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K, np.asarray(intrinsics.distortion)
        )
        return uv.reshape(-1, 2)
    return intrinsics.project(p)


def _reject(check: str, message: str, diagnostics: dict) -> SlotEstimateRejected:
    return SlotEstimateRejected(f"slot pose ({check}): {message}", check, diagnostics)


# ------------------------------------------------------------------------------ steps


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


def _disk_kernel(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


@dataclass(frozen=True)
class _Roi:
    """The part of the image around the mask that the fit looks at: rows from ``v0``,
    columns from ``u0``. ``mask`` and ``valid`` (h, w) bool, ``points`` (h, w, 3)
    camera-frame points (the pixel's ray with z = 1 times its depth; the ray alone
    where there is no depth)."""

    u0: int
    v0: int
    mask: np.ndarray
    valid: np.ndarray
    points: np.ndarray

    @classmethod
    def around(cls, depth: np.ndarray, mask: np.ndarray, intr: CameraIntrinsics, margin_px: int) -> "_Roi":
        height, width = depth.shape
        v, u = np.nonzero(mask)
        u0, v0 = max(int(u.min()) - margin_px, 0), max(int(v.min()) - margin_px, 0)
        u1, v1 = min(int(u.max()) + margin_px + 1, width), min(int(v.max()) + margin_px + 1, height)
        sub = depth[v0:v1, u0:u1]
        vv, uu = np.mgrid[v0:v1, u0:u1]
        rays = pixel_rays(intr, np.column_stack([uu.ravel(), vv.ravel()])).reshape(*sub.shape, 3)
        valid = sub > 0.0
        return cls(u0, v0, mask[v0:v1, u0:u1], valid, rays * np.where(valid, sub, 1.0)[..., None])

    def dilated_mask(self, radius_px: int) -> np.ndarray:
        """(h, w) bool: the mask grown by ``radius_px`` (a disk)."""
        return cv2.dilate(self.mask.astype(np.uint8), _disk_kernel(radius_px)).astype(bool)


def _fit_plane(points: np.ndarray, cfg: SlotFitConfig) -> _Plane:
    """Robust plane through ``points`` (N, 3) camera frame: open3d RANSAC, then two
    rounds of least squares (SVD) on the inliers; normal turned away from the camera."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    o3d.utility.random.seed(cfg.seed)  # open3d's RANSAC draws from a global generator
    model, _ = cloud.segment_plane(cfg.plane_ransac_threshold_m, 3, cfg.plane_ransac_iterations)
    normal, offset = np.asarray(model[:3], dtype=float), -float(model[3])
    scale = np.linalg.norm(normal)
    normal, offset = normal / scale, offset / scale
    for _ in range(2):
        inliers = points[np.abs(points @ normal - offset) <= cfg.plane_ransac_threshold_m]
        if len(inliers) < 3:
            break
        normal, offset = _svd_plane(inliers)
    return _plane_from(points, normal, offset, cfg.plane_ransac_threshold_m, len(points))


def _svd_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal, offset) through ``points`` (N, 3)."""
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    return vt[2], float(vt[2] @ centroid)


def _plane_from(points: np.ndarray, normal: np.ndarray, offset: float, threshold_m: float, n_candidates: int) -> _Plane:
    """The :class:`_Plane` of ``normal``/``offset`` with statistics over ``points``
    (N, 3) within ``threshold_m`` of it; ``n_candidates`` points were offered."""
    if normal @ points.mean(axis=0) < 0.0:  # away from the camera at the origin
        normal, offset = -normal, -offset
    residuals = points @ normal - offset
    inlying = np.abs(residuals) <= threshold_m
    n_in = int(inlying.sum())
    if n_in < 3:
        return _Plane(normal, offset, math.inf, n_in, n_in / max(n_candidates, 1), math.inf, math.inf)
    inliers = points[inlying]
    rms = float(np.sqrt(np.mean(residuals[inlying] ** 2)))
    # The normal's 1-sigma: rms over the lever of the points' in-plane spread, in the
    # plane's weakest in-plane direction (a partial annulus is narrow one way).
    spread = np.linalg.eigvalsh(np.cov((inliers - inliers.mean(axis=0)).T))
    lever = math.sqrt(max(spread[1], 1e-12))
    return _Plane(
        normal, offset, rms, n_in, n_in / max(n_candidates, 1), rms / (lever * math.sqrt(n_in)), rms / math.sqrt(n_in)
    )


def _refine_plane(
    points: np.ndarray, plane: _Plane, circle: _Circle, collar_radius_m: float, margin_m: float, cfg: SlotFitConfig
) -> _Plane:
    """The face plane again, from the points (N, 3) whose rays meet the first plane
    inside the face's annulus ``[rim radius + margin, collar radius - margin]`` around
    the rim circle's centre.

    Why: a pixel that sees the bore's wall (just inside the rim, a little behind the
    face) meets the face's plane inside the rim circle; one that sees the collar's
    outer wall meets it outside the collar. Both lie close to the plane in depth, so a
    residual threshold alone keeps some of them and tilts the plane; the annulus keeps
    the face only. Then least squares, trimmed once at the RANSAC threshold."""
    rays = points / points[:, 2:3]
    hits = rays * (plane.offset / (rays @ plane.normal))[:, None]
    rho = np.linalg.norm(np.cross(hits - circle.centre_cam, plane.normal), axis=1)
    on_face = (rho >= circle.radius_m + margin_m) & (rho <= collar_radius_m - margin_m)
    face = points[on_face]
    if len(face) < cfg.min_rim_points:
        return plane  # too few for a better plane: keep the RANSAC one (the checks judge it)
    normal, offset = _svd_plane(face)
    # One trim at the RANSAC threshold, not at a multiple of the rms: the z16 stream's
    # 1 mm steps make a nearly fronto-parallel face's rms tiny (most pixels on one
    # step), and trimming at 3 rms would keep that one step and lose the tilt.
    threshold = cfg.plane_ransac_threshold_m
    keep = np.abs(face @ normal - offset) <= threshold
    if keep.sum() >= 3:
        normal, offset = _svd_plane(face[keep])
    return _plane_from(face, normal, offset, threshold, len(face))


def _rim_edges(roi: _Roi, plane: _Plane, reach_px: int, tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) ``[u, v]`` (image) midpoints between face pixels and their 4-neighbours in
    the behind-the-face region connected to the mask, within ``reach_px`` of the mask,
    and (N, 2) the unit step from the hole's pixel to the face's (outward, if the edge
    is the rim's).

    Face: valid depth within ``tolerance_m`` of the plane. Behind: no depth or deeper
    than the plane by more than the tolerance (the bore). Pixels in front of the face
    (an occluder) are neither, so their boundary never counts as the rim."""
    u0, v0 = roi.u0, roi.v0
    distance = np.where(roi.valid, roi.points @ plane.normal - plane.offset, np.inf)
    face = roi.valid & (np.abs(distance) <= tolerance_m)
    behind = roi.dilated_mask(reach_px) & (distance > tolerance_m)  # no depth: +inf, behind
    _, labels = cv2.connectedComponents(behind.astype(np.uint8), connectivity=4)
    touching = np.unique(labels[roi.mask & behind])
    hole = np.isin(labels, touching[touching > 0])
    points, outward = [], []
    # Pairs of 4-neighbours, hole then face: along u (hole left or right), along v.
    for a, b, step in (
        (hole[:, :-1], face[:, 1:], (1.0, 0.0)),
        (face[:, :-1], hole[:, 1:], (-1.0, 0.0)),
        (hole[:-1, :], face[1:, :], (0.0, 1.0)),
        (face[:-1, :], hole[1:, :], (0.0, -1.0)),
    ):
        rows, cols = np.nonzero(a & b)
        # The midpoint of the two pixel centres (the first pixel is at (cols, rows)).
        du, dv = abs(step[0]) / 2, abs(step[1]) / 2
        points.append(np.column_stack([cols + u0 + du, rows + v0 + dv]))
        outward.append(np.broadcast_to(np.array(step), (len(rows), 2)))
    return np.concatenate(points).astype(float), np.concatenate(outward).astype(float)


def _in_plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``normal`` to an orthonormal basis."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(normal, helper))
    return e1, np.cross(normal, e1)


def _fit_circle(points: np.ndarray, plane: _Plane, radius_m: float, edge_sigma_m: float, cfg: SlotFitConfig) -> _Circle:
    """Circle through ``points`` (N, 3) lying in ``plane``: algebraic fit (Kasa) in the
    plane's 2D coordinates, then a robust geometric fit (Huber) with the spec's
    ``radius_m`` as a soft constraint (1-sigma ``cfg.radius_prior_sigma_m``)."""
    e1, e2 = _in_plane_basis(plane.normal)
    origin = points.mean(axis=0)
    xy = np.column_stack([(points - origin) @ e1, (points - origin) @ e2])
    A = np.column_stack([2.0 * xy, np.ones(len(xy))])
    (a, b, c), *_ = np.linalg.lstsq(A, np.sum(xy**2, axis=1), rcond=None)
    r0 = math.sqrt(max(c + a * a + b * b, 1e-12))

    def residuals(params: np.ndarray) -> np.ndarray:
        cx, cy, r = params
        data = (np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r) / edge_sigma_m
        return np.append(data, (r - radius_m) / cfg.radius_prior_sigma_m)

    def jacobian(params: np.ndarray) -> np.ndarray:
        cx, cy, _ = params
        dx, dy = xy[:, 0] - cx, xy[:, 1] - cy
        dist = np.maximum(np.hypot(dx, dy), 1e-12)
        J = np.empty((len(xy) + 1, 3))
        J[:-1, 0], J[:-1, 1], J[:-1, 2] = -dx / dist / edge_sigma_m, -dy / dist / edge_sigma_m, -1.0 / edge_sigma_m
        J[-1] = (0.0, 0.0, 1.0 / cfg.radius_prior_sigma_m)
        return J

    fit = least_squares(residuals, np.array([a, b, r0]), jac=jacobian, loss="huber", f_scale=cfg.circle_huber_scale)
    # Robust scale (MAD) of the residuals: the scatter of the good points, not the outliers'.
    data = fit.fun[:-1] * edge_sigma_m
    rms = float(1.4826 * np.median(np.abs(data - np.median(data))))
    # Then once more without the points beyond 3 robust sigmas (stray edges: a gap in
    # the face, an occluder's shadow), so that they do not pull even a little.
    keep = np.abs(data) <= max(3.0 * rms, 2.0 * edge_sigma_m)
    if cfg.min_edge_points <= keep.sum() < len(keep):
        xy = xy[keep]
        fit = least_squares(residuals, fit.x, jac=jacobian, loss="huber", f_scale=cfg.circle_huber_scale)
        data = fit.fun[:-1] * edge_sigma_m
        rms = float(1.4826 * np.median(np.abs(data - np.median(data))))
    cx, cy, r = fit.x
    J = fit.jac
    try:
        cov = np.linalg.inv(J.T @ J) * max((rms / edge_sigma_m) ** 2, 1.0)
        centre_sigma = math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))
    except np.linalg.LinAlgError:
        centre_sigma = math.inf
    angles = np.arctan2(xy[:, 1] - cy, xy[:, 0] - cx)
    bins = np.unique(np.floor((angles + math.pi) / (2 * math.pi) * COVERAGE_BINS).astype(int) % COVERAGE_BINS)
    centre = origin + cx * e1 + cy * e2
    return _Circle(centre, float(r), centre_sigma, rms, len(bins) / COVERAGE_BINS)


def _fuse_axis(
    n_data: np.ndarray, sigma_data: float, z_prior: np.ndarray, cfg: SlotFitConfig
) -> tuple[np.ndarray, float, float]:
    """The measured axis ``n_data`` (3,) base frame, 1-sigma ``sigma_data`` rad, fused
    with the prior's axis ``z_prior`` in the prior's tangent plane: coordinates along
    the horizontal ``e_h`` (the yaw direction) and ``e_v`` (the slot angle's), prior
    sigmas from the config. Returns the fused unit axis, its 1-sigma (rad, the larger
    direction) and the prior's share of the weight (0 = data only)."""
    e_h = np.cross(BASE_UP, z_prior)
    e_h = _unit(e_h) if np.linalg.norm(e_h) > 1e-6 else _in_plane_basis(z_prior)[0]
    e_v = np.cross(z_prior, e_h)
    # Gnomonic coordinates of the measured axis about the prior's.
    delta = np.array([n_data @ e_h, n_data @ e_v]) / max(float(n_data @ z_prior), 1e-6)
    info_data = np.eye(2) / max(sigma_data, 1e-9) ** 2
    info_prior = np.diag([cfg.axis_prior_azimuth_sigma_rad**-2, cfg.axis_prior_elevation_sigma_rad**-2])
    cov = np.linalg.inv(info_data + info_prior)
    fused = cov @ info_data @ delta
    axis = _unit(z_prior + fused[0] * e_h + fused[1] * e_v)
    prior_share = float(np.trace(info_prior @ cov) / 2)
    return axis, math.sqrt(float(np.linalg.eigvalsh(cov)[-1])), prior_share


def _slot_angle(axis_base: np.ndarray) -> float:
    """Angle (rad) of a slot axis below the horizontal (the axis points down into the tube)."""
    return float(math.asin(float(np.clip(-axis_base @ BASE_UP, -1.0, 1.0))))


def _quality(
    segment_score: float, coverage: float, radius_error_m: float, plane: _Plane, circle_rms_m: float, cfg: SlotFitConfig
) -> float:
    """Quality in [0, 1]: the product of factors that are 1 for a perfect fit and fall
    to 0 at the corresponding rejection limit: the rim's coverage, the radius' and the
    plane's and circle's residuals against their limits, the plane's inlier fraction,
    and the segmenter's own score (square root: it is a confidence, not a residual)."""

    def margin(value: float, limit: float) -> float:
        return max(0.0, 1.0 - value / limit)

    return float(
        np.clip(
            math.sqrt(max(segment_score, 0.0))
            * coverage
            * plane.inlier_fraction
            * (0.5 + 0.5 * margin(abs(radius_error_m), cfg.max_radius_error_m))
            * (0.5 + 0.5 * margin(plane.rms_m, cfg.max_plane_rms_m))
            * (0.5 + 0.5 * margin(circle_rms_m, cfg.max_circle_rms_m)),
            0.0,
            1.0,
        )
    )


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
