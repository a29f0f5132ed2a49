"""The geometry of the slot fit (:mod:`cvfd.perception.slot_fit`): pixel rays, the face plane, the rim, the circle.

What :func:`~cvfd.perception.slot_fit.estimate_slot_pose` runs between its checks: the region of interest around
the mask (:class:`_Roi`), the face plane (open3d RANSAC, then SVD; refitted to the face's annulus), the rim's edge
points against the plane, the robust circle through them (Kasa, then Huber), the plane's normal fused with the
prior's axis, the slot angle and the fit's quality. The small results (:class:`_Plane`, :class:`_Circle`) are
frozen dataclasses; nothing here raises a rejection, the caller checks.

Frames: ``cam`` is the camera's optical frame (OpenCV: x right, y down, z forward), ``base`` the robot base;
points are (N, 3) and (h, w, 3) in metres, pixels ``[u, v]`` (column, row) with centres at integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.optimize import least_squares

from cvfd.hal.types import CameraIntrinsics
from cvfd.perception.slot_fit_config import SlotFitConfig

__all__ = ["BASE_UP", "COVERAGE_BINS", "pixel_rays"]

#: Angular bins around the fitted circle for the rim's coverage.
COVERAGE_BINS = 36
#: The robot base's up direction (base frame): slot angles are measured below the horizontal.
BASE_UP = np.array([0.0, 0.0, 1.0])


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
