"""The classical segmenter: the slot's opening from the depth image, no model needed.

Seen along its axis, a slot is a hole in the collar's face: an annulus of surface (the
face, a few millimetres wide) around a region where the depth is much larger (the bore,
the tube's inside) or missing (a dark or shadowed hole). :class:`ClassicalSegmenter`
finds that region around the prompt pixel:

1. crop a window around the prompt, sized from the expected radius (the opening may
   lie up to :attr:`ClassicalConfig.max_prompt_offset_radii` radii off the prompt: the
   conveyor's stopping error moves the slot, not the prior);
2. the face depth: the nearest *dense* cluster of depths within a disk around the
   prompt (if it encloses no opening, e.g. a neighbouring collar that stands several
   centimetres nearer, the next cluster is tried);
3. "deep" pixels: no depth, or deeper than the face by more than
   :attr:`ClassicalConfig.deep_margin_m` (the margin covers the face's own depth span
   when it is seen a little obliquely); if that finds no opening, missing depth is
   treated as unknown instead (a gap in the face's depth would otherwise join the bore
   to the tube around the collar) and the opening grows back into the missing pixels
   along its edge;
4. connected components of the deep pixels (after an opening that cuts thin bridges);
   candidates must be enclosed (not touch the window's border: the tube around the
   collar does), of plausible area and round (``cv2.fitEllipse`` on the contour);
   the one containing the prompt wins, else the one nearest to it;
5. its holes filled (the outer contour drawn filled): the opening's mask.

Colour is not used: the bore is not reliably darker than the face (in the simulator it
is lit like the face, on the cell it depends on the light), while its depth is always
discontinuous.

Pixel coordinates are ``[u, v]`` (column, row), OpenCV's convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from cvfd.errors import ConfigError, PerceptionError
from cvfd.hal.types import RgbdFrame
from cvfd.perception.types import SegmentationResult

#: The window must contain at least this many pixels per side to segment anything.
MIN_WINDOW_PX = 16
#: Area of the collar's face in units of r^2 (r: the bore's radius): the annulus out to
#: about 1.2 r, the proportions of the panels' collars (36/30 mm, 41/35 mm).
FACE_AREA_PER_R2 = math.pi * (1.2**2 - 1.0)
#: Smallest expected radius (px) the segmenter accepts: a smaller opening is too far
#: away (or the prior is wrong) for a pose precise enough to plant into.
MIN_EXPECTED_RADIUS_PX = 5.0


@dataclass(frozen=True)
class ClassicalConfig:
    """Parameters of :class:`ClassicalSegmenter` (lengths in m, image sizes in units of
    the expected radius ``r`` in px unless named ``_px``).

    Attributes
    ----------
    max_prompt_offset_radii : float
        How far (in radii) the opening's centre may lie from the prompt: the prior's
        error. The conveyor's +-10 mm / +-2 deg move a slot up to about 15 mm across
        the view, 1.0 radius of a 30 mm slot; 1.5 leaves room for the view pose's own
        error and stays well short of the neighbouring slots (40 mm or more away).
    window_margin_radii : float
        Extra window beyond the farthest possible opening edge (radii): room for the
        collar's face around it, so that an enclosed opening does not touch the border.
    face_search_radii : float
        Radius (radii) of the disk around the prompt where the face depth is looked for.
    max_face_candidates : int
        How many depth clusters (nearest first) are tried as the collar's face.
    face_cluster_width_m : float
        Depth span (m) within which the face's pixels are counted as one cluster.
    face_cluster_min_fraction : float
        The face cluster must hold at least this fraction of the face's expected area
        (:data:`FACE_AREA_PER_R2` r^2); fewer pixels nearer are clutter or noise.
    deep_margin_m : float
        A pixel deeper than the face depth by more than this (m) belongs to an opening.
        Must exceed the face's depth span: 2 * collar radius * tan(view obliquity),
        6 mm for 36 mm collars seen 10 deg off their axis.
    min_area_ratio, max_area_ratio : float
        Plausible area of the opening relative to pi r^2.
    min_axis_ratio : float
        Least minor/major axis ratio of the ellipse fitted to the opening's contour
        (a circle seen up to about 50 deg off its axis).
    min_fill_ratio : float
        Least area of the mask over the area of its fitted ellipse (a round opening
        fills it; a crescent or an L-shaped gap does not).
    missing_grow_px : int
        When missing depth is treated as unknown (the second try), the opening grows
        into the missing pixels within this many px: the stereo shadow along the rim
        (the D415 loses 1-3 px there).
    opening_px : int
        Size (px) of the morphological opening applied to the deep pixels: cuts
        bridges of missing depth through the face thinner than this.
    """

    max_prompt_offset_radii: float = 1.5
    window_margin_radii: float = 0.6
    face_search_radii: float = 2.2
    max_face_candidates: int = 8
    face_cluster_width_m: float = 0.004
    face_cluster_min_fraction: float = 0.25
    deep_margin_m: float = 0.008
    min_area_ratio: float = 0.35
    max_area_ratio: float = 1.8
    min_axis_ratio: float = 0.6
    min_fill_ratio: float = 0.8
    missing_grow_px: int = 3
    opening_px: int = 3

    def __post_init__(self) -> None:
        positive = (
            "max_prompt_offset_radii",
            "window_margin_radii",
            "face_search_radii",
            "face_cluster_width_m",
            "face_cluster_min_fraction",
            "deep_margin_m",
            "min_area_ratio",
            "max_area_ratio",
            "min_axis_ratio",
            "min_fill_ratio",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"classical segmenter: {name} must be a finite number > 0, got {value!r}")
        if not self.min_area_ratio < self.max_area_ratio:
            raise ConfigError("classical segmenter: min_area_ratio must be below max_area_ratio")
        if self.min_axis_ratio > 1.0 or self.min_fill_ratio > 1.0:
            raise ConfigError("classical segmenter: min_axis_ratio and min_fill_ratio must be <= 1")
        if self.max_face_candidates < 1:
            raise ConfigError(
                f"classical segmenter: max_face_candidates must be >= 1, got {self.max_face_candidates!r}"
            )
        if self.opening_px < 0 or self.missing_grow_px < 0:
            raise ConfigError("classical segmenter: opening_px and missing_grow_px must be >= 0")


@dataclass(frozen=True)
class _Window:
    """A crop of the image: rows ``v0:v1``, columns ``u0:u1``."""

    u0: int
    v0: int
    u1: int
    v1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.v0, self.v1), slice(self.u0, self.u1)


class ClassicalSegmenter:
    """Segments the slot's opening as an enclosed region of large or missing depth
    around the prompt (see the module's description). Implements
    :class:`cvfd.perception.types.Segmenter`; stateless, so one instance serves any
    number of frames (and threads)."""

    def __init__(self, config: ClassicalConfig = ClassicalConfig()) -> None:
        self.config = config

    def segment(self, frame: RgbdFrame, prompt_uv: np.ndarray, expected_radius_px: float) -> SegmentationResult:
        """The opening nearest to ``prompt_uv`` (2,) ``[u, v]`` px whose radius is about
        ``expected_radius_px``: ``mask`` (H, W) bool, ``score`` in [0, 1] (how round and
        how close to the expected size it is).

        Raises :class:`~cvfd.errors.PerceptionError` when the prompt is outside the
        image, the depth around it is missing, or no enclosed, round opening of
        plausible size lies near it."""
        cfg = self.config
        depth = np.asarray(frame.depth_m)
        height, width = depth.shape
        prompt = np.asarray(prompt_uv, dtype=float).reshape(-1)
        r = float(expected_radius_px)
        if prompt.shape != (2,) or not np.all(np.isfinite(prompt)):
            raise PerceptionError(f"segmenter: the prompt must be a pixel [u, v], got {prompt_uv!r}")
        if not (0.0 <= prompt[0] <= width - 1 and 0.0 <= prompt[1] <= height - 1):
            raise PerceptionError(
                f"segmenter: the prompt ({prompt[0]:.0f}, {prompt[1]:.0f}) lies outside the {width}x{height} image: "
                "the slot is not in view; move the camera to the slot's view pose and retake the image"
            )
        if not (math.isfinite(r) and r >= MIN_EXPECTED_RADIUS_PX):
            raise PerceptionError(
                f"segmenter: the expected opening radius {r:.1f} px is below {MIN_EXPECTED_RADIUS_PX:g} px: the "
                "camera is too far from the slot (or the prior is wrong); take the image from nearer"
            )
        window = _window(prompt, r * (1.0 + cfg.max_prompt_offset_radii + cfg.window_margin_radii), width, height)
        crop = depth[window.slices]
        valid = crop > 0.0
        if not valid.any():
            raise PerceptionError(
                "segmenter: no depth at all around the slot: check that the depth stream is on and the lens "
                "and projector are clean, then retake the image"
            )
        local_prompt = prompt - (window.u0, window.v0)
        failures = []
        candidates = _face_depth_candidates(crop, valid, local_prompt, r, cfg)
        # First with missing depth counted as deep (a dark or shadowed bore), trying
        # every face candidate; then with missing depth as unknown: a gap in the face's
        # own depth (a wet or dark patch) then cannot join the bore to the tube around
        # the collar; the missing pixels along the opening's edge are added back.
        for missing_is_deep in (True, False):
            for face_m in candidates:
                far = valid & (crop > face_m + cfg.deep_margin_m)
                try:
                    mask_crop, score = _pick_opening(far | ~valid if missing_is_deep else far, local_prompt, r, cfg)
                except PerceptionError as e:
                    failures.append(e)
                    continue
                if not missing_is_deep:
                    mask_crop = _grow_into_missing(mask_crop, ~valid, cfg.missing_grow_px)
                mask = np.zeros((height, width), dtype=bool)
                mask[window.slices] = mask_crop
                return SegmentationResult(mask=mask, score=score)
        raise failures[0]


def _window(centre_uv: np.ndarray, half_px: float, width: int, height: int) -> _Window:
    """The crop of half-size ``half_px`` around ``centre_uv``, clipped to the image."""
    h = max(int(math.ceil(half_px)), MIN_WINDOW_PX // 2)
    u, v = int(round(centre_uv[0])), int(round(centre_uv[1]))
    return _Window(max(u - h, 0), max(v - h, 0), min(u + h + 1, width), min(v + h + 1, height))


def _disk(shape: tuple[int, int], centre_uv: np.ndarray, radius_px: float) -> np.ndarray:
    """(H, W) bool: pixels within ``radius_px`` of ``centre_uv`` ``[u, v]``."""
    vv, uu = np.ogrid[: shape[0], : shape[1]]
    return (uu - centre_uv[0]) ** 2 + (vv - centre_uv[1]) ** 2 <= radius_px**2


def _face_depth_candidates(
    crop: np.ndarray, valid: np.ndarray, prompt_uv: np.ndarray, r: float, cfg: ClassicalConfig
) -> list[float]:
    """Candidate depths (m) of the collar's face near the prompt, nearest first: the
    dense clusters of valid depths in the search disk (a depth ``z`` with at least the
    face cluster's minimum count of pixels in ``[z, z + cluster width]``), each at
    least the deep margin behind the previous one, at most
    :attr:`ClassicalConfig.max_face_candidates`.

    Why the nearest dense cluster first: the face stands out of the tube towards the
    camera, so in the disk it is the nearest surface; a cluster (not the single nearest
    pixel) ignores stray depths. Why more than one: on steep tubes the collar above
    stands several centimetres nearer and can reach into the disk; its face then gives
    no enclosed opening and the next cluster is tried."""
    disk = _disk(crop.shape, prompt_uv, cfg.face_search_radii * r) & valid
    z = np.sort(crop[disk])
    # The face: an annulus between r and about 1.2 r (the collars' proportions).
    min_count = max(int(cfg.face_cluster_min_fraction * FACE_AREA_PER_R2 * r * r), 8)
    if z.size < min_count:
        raise PerceptionError(
            f"segmenter: too little depth near the slot ({z.size} pixels with depth, need {min_count}): the "
            "collar's face is not visible (dark, wet or out of range); retake the image from the slot's view pose"
        )
    counts = np.searchsorted(z, z + cfg.face_cluster_width_m, side="right") - np.arange(z.size)
    candidates: list[float] = []
    for i in np.flatnonzero(counts >= min_count):
        if candidates and z[i] <= candidates[-1] + cfg.deep_margin_m:
            continue
        # The cluster's median rather than its nearest pixel: the face's depth, not its edge.
        candidates.append(float(np.median(z[i : i + int(counts[i])])))
        if len(candidates) == cfg.max_face_candidates:
            break
    if not candidates:
        raise PerceptionError(
            "segmenter: no surface near the prompt is large enough to be the collar's face; "
            "retake the image from the slot's view pose"
        )
    return candidates


def _pick_opening(deep: np.ndarray, prompt_uv: np.ndarray, r: float, cfg: ClassicalConfig) -> tuple[np.ndarray, float]:
    """The enclosed, round, plausibly sized component of ``deep`` (H, W) bool that
    contains the prompt, or else the nearest one to it; returns its filled mask and a
    score in [0, 1]. Raises PerceptionError with the reason of the best candidate's
    rejection when none qualifies."""
    img: np.ndarray = deep.astype(np.uint8)
    if cfg.opening_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.opening_px, cfg.opening_px))
        img = cv2.morphologyEx(img, cv2.MORPH_OPEN, kernel)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(img, connectivity=8)
    h, w = deep.shape
    expected_area = math.pi * r * r
    pu, pv = int(round(prompt_uv[0])), int(round(prompt_uv[1]))
    prompt_label = labels[min(max(pv, 0), h - 1), min(max(pu, 0), w - 1)]
    max_offset = cfg.max_prompt_offset_radii * r
    reasons: list[tuple[float, str]] = []  # (distance to the prompt, why refused)
    best: tuple[float, np.ndarray, float] | None = None
    for label in range(1, n):
        x, y, bw, bh, area = (int(s) for s in stats[label])
        centre = centroids[label]
        distance = 0.0 if label == prompt_label else float(np.hypot(*(centre - prompt_uv)))
        if distance > max_offset + r:
            continue  # far from the prompt: another slot or the background, not a candidate
        if x == 0 or y == 0 or x + bw == w or y + bh == h:
            reasons.append(
                (
                    distance,
                    "the deep region around the prompt is not enclosed by a collar face "
                    "(it runs to the edge of the search window)",
                )
            )
            continue
        component = labels[y : y + bh, x : x + bw] == label
        filled = fill_holes(component)
        filled_area = int(filled.sum())
        ratio = filled_area / expected_area
        if not cfg.min_area_ratio <= ratio <= cfg.max_area_ratio:
            reasons.append(
                (
                    distance,
                    f"the opening's area is {ratio:.2f} x the expected "
                    f"(allowed {cfg.min_area_ratio:g}-{cfg.max_area_ratio:g})",
                )
            )
            continue
        roundness = roundness_of(filled)
        if roundness is None:
            reasons.append((distance, "the opening's outline is too small to fit an ellipse"))
            continue
        axis_ratio, fill_ratio = roundness
        if axis_ratio < cfg.min_axis_ratio or fill_ratio < cfg.min_fill_ratio:
            reasons.append(
                (
                    distance,
                    f"the opening is not round (axis ratio {axis_ratio:.2f}, fill "
                    f"{fill_ratio:.2f}; need {cfg.min_axis_ratio:g} and {cfg.min_fill_ratio:g})",
                )
            )
            continue
        if label != prompt_label and distance > max_offset:
            reasons.append(
                (
                    distance,
                    f"the nearest opening lies {distance / r:.1f} radii from the prompt "
                    f"(allowed {cfg.max_prompt_offset_radii:g})",
                )
            )
            continue
        score = _score(ratio, axis_ratio, fill_ratio)
        if best is None or distance < best[0]:
            full = np.zeros_like(deep)
            full[y : y + bh, x : x + bw] = filled
            best = (distance, full, score)
    if best is None:
        why = min(reasons)[1] if reasons else "nothing deeper than the collar's face lies near the prompt"
        raise PerceptionError(
            f"segmenter: no slot opening found near the prompt: {why}; retake the image from the slot's view "
            "pose (or check the panel spec if the slot is not where the spec puts it)"
        )
    return best[1], best[2]


def _grow_into_missing(mask: np.ndarray, missing: np.ndarray, grow_px: int) -> np.ndarray:
    """``mask`` plus the ``missing`` pixels within ``grow_px`` of it (the sensor's
    dropout band along the rim), holes filled."""
    if grow_px <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
    near = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
    return fill_holes(mask | (near & missing))


def fill_holes(component: np.ndarray) -> np.ndarray:
    """(h, w) bool: ``component`` with its holes filled (outer contours drawn filled)."""
    contours, _ = cv2.findContours(component.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros(component.shape, dtype=np.uint8)
    cv2.drawContours(out, contours, -1, 1, thickness=cv2.FILLED)
    return out.astype(bool)


def roundness_of(filled: np.ndarray) -> tuple[float, float] | None:
    """(minor / major axis ratio, area / ellipse area) of the ellipse fitted to the
    largest outer contour of ``filled``; None when the contour is too short."""
    contours, _ = cv2.findContours(filled.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=len)
    if len(contour) < 5:  # fitEllipse needs five points
        return None
    (_, _), (d1, d2), _ = cv2.fitEllipse(contour)
    if min(d1, d2) <= 0.0:
        return None
    # Pixel areas count whole pixels; the contour runs through boundary pixel centres,
    # so the ellipse through them is half a pixel smaller all round.
    ellipse_area = math.pi * (d1 / 2 + 0.5) * (d2 / 2 + 0.5)
    return min(d1, d2) / max(d1, d2), float(filled.sum()) / ellipse_area


def _score(area_ratio: float, axis_ratio: float, fill_ratio: float) -> float:
    """Confidence in [0, 1]: 1 for a full-size, circular, solid opening; falls with the
    log of the area ratio and with elongation or raggedness."""
    size = math.exp(-((math.log(area_ratio) / 0.5) ** 2))
    return float(np.clip(size * axis_ratio * min(fill_ratio, 1.0), 0.0, 1.0))
