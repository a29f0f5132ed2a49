"""Inputs and outputs of perception (SI units; pixel coordinates ``[u, v]``, OpenCV
convention: pixel centres at integers, u right, v down)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pinocchio as pin

from cvfd.hal.types import RgbdFrame
from cvfd.cell.panel import SlotId


@dataclass(frozen=True)
class SlotPrior:
    """What cvfd knows of a slot before looking: from the panel spec and the panel's
    nominal pose at the workstation.

    ``T_base_slot``: nominal slot frame (origin at the mouth's centre, z along the slot
    axis into the tube); ``slot_diameter_m``: the bore; ``collar_outer_diameter_m``: the
    collar's face around it; ``slot_angle_rad``: the slot axis' angle below the
    horizontal from the spec (the prior for the axis where data is thin)."""

    slot_id: SlotId
    T_base_slot: pin.SE3
    slot_diameter_m: float
    collar_outer_diameter_m: float
    slot_angle_rad: float


@dataclass(frozen=True)
class SlotObservation:
    """One image of a slot: the frame, where the camera was (``T_base_cam`` from the
    joint state at capture, forward kinematics and the hand-eye calibration), the prior."""

    frame: RgbdFrame
    T_base_cam: pin.SE3
    prior: SlotPrior


@dataclass(frozen=True)
class SegmentationResult:
    """``mask`` (H, W) bool: the slot's opening; ``score`` in [0, 1]: the segmenter's
    confidence."""

    mask: np.ndarray
    score: float


class Segmenter(Protocol):
    """Finds the slot's opening in an image, prompted by a pixel inside it."""

    def segment(self, frame: RgbdFrame, prompt_uv: np.ndarray, expected_radius_px: float) -> SegmentationResult:
        """``prompt_uv`` (2,) pixel where the prior puts the slot's centre;
        ``expected_radius_px``: the opening's radius the prior predicts in pixels.
        Raises :class:`~cvfd.errors.PerceptionError` when nothing plausible is found."""
        ...


@dataclass(frozen=True)
class SlotEstimate:
    """The estimated slot pose and how much to trust it.

    ``T_base_slot``: origin at the mouth's centre, z along the slot axis into the tube;
    ``position_sigma_m``, ``axis_sigma_rad``: 1-sigma uncertainties from the fit's
    residuals; ``quality`` in [0, 1]; ``mask``, ``prompt_uv``, ``rim_uv`` (N, 2): for
    the pictures; ``diagnostics``: numbers a person can read (areas, residuals, counts)."""

    T_base_slot: pin.SE3
    position_sigma_m: float
    axis_sigma_rad: float
    quality: float
    mask: np.ndarray
    prompt_uv: np.ndarray
    rim_uv: np.ndarray
    diagnostics: dict = field(default_factory=dict)
