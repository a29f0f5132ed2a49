"""Captures on disk and pictures for people.

Files of one capture ``NAME`` in a folder: ``NAME_color.png`` (8-bit RGB), ``NAME_depth.png``
(16-bit, millimetres, 0 = no depth: the RealSense convention), ``NAME_mask.png`` (0/255)
and ``NAME_overlay.png`` (the colour image with the prompt point, the mask's outline and
the fitted slot axis drawn on it). Evidence for people (the dashboard, ``task_evidence``):
``NAME_ROLE.jpg``, a JPEG at most :data:`EVIDENCE_WIDTH_PX` wide, ROLE one of
:data:`EVIDENCE_ROLES`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin

from cvfd.errors import DataError
from cvfd.hal.types import RgbdFrame

log = logging.getLogger(__name__)

#: Depth PNG unit (m per count) and largest value.
DEPTH_PNG_UNIT_M = 0.001
DEPTH_PNG_MAX = np.iinfo(np.uint16).max
#: Length of the drawn slot axis (m).
AXIS_DRAW_M = 0.03
#: Evidence pictures: widest (px; larger images are scaled down), JPEG quality (0-100).
EVIDENCE_WIDTH_PX = 640
EVIDENCE_JPEG_QUALITY = 85
#: What an evidence picture shows: the view with the fitted rim and slot axis (``fit``),
#: the look after the task with the slot axis the task used (``after``).
EVIDENCE_ROLES = ("fit", "after")


def _write(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise DataError(f"{path}: could not write the image")
    return path


def depth_to_png16(depth_m: np.ndarray) -> np.ndarray:
    """Depth (H, W) m → uint16 millimetres (rounded; 0 stays 0 = no depth)."""
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0) / DEPTH_PNG_UNIT_M)
    return np.clip(mm, 0, DEPTH_PNG_MAX).astype(np.uint16)


def png16_to_depth(png: np.ndarray) -> np.ndarray:
    """uint16 millimetres → depth (H, W) float32 m."""
    return png.astype(np.float32) * np.float32(DEPTH_PNG_UNIT_M)


def save_capture(folder: str | Path, name: str, frame: RgbdFrame, mask: np.ndarray | None = None) -> list[Path]:
    """Write the colour, depth (and mask) PNGs of a capture; returns the paths."""
    folder = Path(folder)
    out = [
        _write(folder / f"{name}_color.png", cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)),
        _write(folder / f"{name}_depth.png", depth_to_png16(frame.depth_m)),
    ]
    if mask is not None:
        out.append(_write(folder / f"{name}_mask.png", np.where(mask, 255, 0).astype(np.uint8)))
    return out


def draw_overlay(
    frame: RgbdFrame,
    T_base_cam: pin.SE3,
    prompt_uv: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    T_base_slot: pin.SE3 | None = None,
    text: str = "",
    rim_uv: np.ndarray | None = None,
) -> np.ndarray:
    """BGR image (H, W, 3) uint8: the colour image with the prompt (cross), the mask's
    outline (yellow), the rim points the fit used (``rim_uv`` (N, 2) px, green) and the
    slot axis from the mouth 3 cm into the tube (red)."""
    img = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR).copy()
    if mask is not None and mask.any():
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 255, 255), 1)
    if rim_uv is not None:
        for u, v in np.asarray(rim_uv, dtype=float).reshape(-1, 2)[:, :2]:
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(img, (int(round(u)), int(round(v))), 1, (0, 220, 0), -1)
    if prompt_uv is not None:
        u, v = (int(round(c)) for c in prompt_uv)
        cv2.drawMarker(img, (u, v), (255, 0, 255), cv2.MARKER_CROSS, 14, 2)
    if T_base_slot is not None:
        T_cam_slot = T_base_cam.inverse() * T_base_slot
        ends = np.array([T_cam_slot.translation, T_cam_slot.act(np.array([0.0, 0.0, AXIS_DRAW_M]))])
        if np.all(ends[:, 2] > 0):
            uv = frame.intrinsics.project(ends)
            p0, p1 = (tuple(int(round(c)) for c in p) for p in uv)
            cv2.arrowedLine(img, p0, p1, (0, 0, 255), 2, tipLength=0.25)
            cv2.circle(img, p0, 3, (0, 0, 255), -1)
    if text:
        cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def save_overlay(folder: str | Path, name: str, image_bgr: np.ndarray) -> Path:
    return _write(Path(folder) / f"{name}_overlay.png", image_bgr)


def save_evidence(folder: str | Path, name: str, role: str, image_bgr: np.ndarray) -> Path:
    """Write ``NAME_ROLE.jpg``: ``image_bgr`` (H, W, 3) uint8, scaled down to at most
    :data:`EVIDENCE_WIDTH_PX` wide; returns the path."""
    if role not in EVIDENCE_ROLES:
        raise DataError(f"evidence role must be one of {EVIDENCE_ROLES}, got {role!r}")
    h, w = image_bgr.shape[:2]
    if w > EVIDENCE_WIDTH_PX:
        size = (EVIDENCE_WIDTH_PX, max(1, round(h * EVIDENCE_WIDTH_PX / w)))
        image_bgr = cv2.resize(image_bgr, size, interpolation=cv2.INTER_AREA)
    path = Path(folder) / f"{name}_{role}.jpg"
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image_bgr, [cv2.IMWRITE_JPEG_QUALITY, EVIDENCE_JPEG_QUALITY]):
        raise DataError(f"{path}: could not write the image")
    return path


def evidence_role(path: str | Path) -> str | None:
    """The role of an evidence file's name (``..._fit.jpg`` -> ``fit``), or None for
    another file."""
    stem, suffix = Path(path).stem, Path(path).suffix
    role = stem.rsplit("_", 1)[-1]
    return role if suffix == ".jpg" and role in EVIDENCE_ROLES else None


def try_save_evidence(folder: str | Path, name: str, role: str, image_bgr: np.ndarray) -> list[str]:
    """:func:`save_evidence`, best effort: ``[path]``, or ``[]`` (and a warning in the
    log) when the picture cannot be written. Evidence is for people: a full disk must not
    stop the cell's work."""
    try:
        return [str(save_evidence(folder, name, role, image_bgr))]
    except (DataError, OSError, cv2.error) as e:
        log.warning("evidence picture %s_%s not written: %s", name, role, e)
        return []
