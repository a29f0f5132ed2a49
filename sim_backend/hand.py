"""The simulated Franka Hand's fingertips, as a parameter of the simulation.

The paper conjectures that part of its failures came from the finger geometry (the
pod not fully in, a fingertip hitting the slot's rim). To test that, the rubber tips
of the simulated fingers can be made longer or shorter, thicker or thinner than the
Franka Hand's; everything in the simulator that knows the tips follows: the arm's
collision geometry (so a tip touching a collar is a collision reflex and the judge's
"fingertip hit the slot"), the gripper's pad region (what the fingers can grasp) and
the judge's test for foliage caught between the pads.

cvfd itself is not told: it plans with the standard Panda URDF, as a cell whose
fingers were changed without updating the model would.

Geometry, in each finger's frame (URDF ``panda_leftfinger`` / ``panda_rightfinger``;
z along the hand's approach axis, y across the closing axis, away from the other
finger for positive |y|): the tip is a box 17.5 mm (x) by 15.2 mm (y) by 18.5 mm (z)
centred at z = 45.25 mm, its inner face on the closing plane. A longer tip grows at
its distal end (the inner, gripping face keeps its place); a thicker tip grows
outwards, away from the object it holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

#: The URDF's rubber tip (m): half extents (x, y, z) and its centre in the finger frame (|y|, z).
TIP_HALF_EXTENTS_M = (0.0175 / 2.0, 0.0152 / 2.0, 0.0185 / 2.0)
TIP_CENTRE_Y_M = 0.00758
TIP_CENTRE_Z_M = 0.04525
#: The finger joints' origin in the ``panda_hand`` frame, along z (m).
FINGER_JOINT_Z_M = 0.0584
#: Shortest tip dimension (m) this model accepts: a thinner tip is not a finger.
MIN_TIP_SIZE_M = 0.004
#: The finger links whose tips are resized.
FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger")


@dataclass(frozen=True)
class FingerGeometry:
    """Change of the fingertips against the Franka Hand's (m; 0, 0: the real hand).

    Attributes
    ----------
    extra_length_m : float
        Added to each tip's length along the approach axis, at its distal end
        (negative: shorter).
    extra_thickness_m : float
        Added to each tip's thickness across the closing axis, on its outer side
        (negative: thinner).
    """

    extra_length_m: float = 0.0
    extra_thickness_m: float = 0.0

    def __post_init__(self) -> None:
        for name, extra, half in (
            ("extra_length_m", self.extra_length_m, TIP_HALF_EXTENTS_M[2]),
            ("extra_thickness_m", self.extra_thickness_m, TIP_HALF_EXTENTS_M[1]),
        ):
            if not np.isfinite(extra) or 2.0 * half + extra < MIN_TIP_SIZE_M or abs(extra) > 0.05:
                raise ValueError(
                    f"finger geometry: {name} = {extra * 1e3:g} mm leaves a tip of "
                    f"{(2.0 * half + extra) * 1e3:g} mm; keep it within "
                    f"[{(MIN_TIP_SIZE_M - 2.0 * half) * 1e3:g}, 50] mm"
                )

    @property
    def is_standard(self) -> bool:
        return self.extra_length_m == 0.0 and self.extra_thickness_m == 0.0

    @property
    def tip_half_extents_m(self) -> np.ndarray:
        """(3,) half extents (x, y, z) of one tip box (m)."""
        hx, hy, hz = TIP_HALF_EXTENTS_M
        return np.array([hx, hy + self.extra_thickness_m / 2.0, hz + self.extra_length_m / 2.0])

    @property
    def pad_z_range_m(self) -> tuple[float, float]:
        """(z_min, z_max) of the gripping pads in the ``panda_hand`` frame (m)."""
        z_centre = FINGER_JOINT_Z_M + TIP_CENTRE_Z_M
        hz = TIP_HALF_EXTENTS_M[2]
        return z_centre - hz, z_centre + hz + self.extra_length_m

    @property
    def pad_half_x_m(self) -> float:
        return TIP_HALF_EXTENTS_M[0]

    @property
    def pad_thickness_m(self) -> float:
        return 2.0 * TIP_HALF_EXTENTS_M[1] + self.extra_thickness_m

    def apply(self, model: pin.Model, geom_model: pin.GeometryModel) -> int:
        """Resize the fingertip boxes of ``geom_model`` (built from the Panda URDF on
        ``model``) in place; returns how many were resized (2)."""
        if self.is_standard:
            return 0
        half = self.tip_half_extents_m
        resized = 0
        for g in geom_model.geometryObjects:
            if model.frames[g.parentFrame].name not in FINGER_LINKS or not _is_tip(g):
                continue
            side = float(np.sign(g.placement.translation[1]))  # outward, away from the other finger
            centre = np.array(
                [
                    0.0,
                    side * (TIP_CENTRE_Y_M + self.extra_thickness_m / 2.0),
                    TIP_CENTRE_Z_M + self.extra_length_m / 2.0,
                ]
            )
            g.geometry = coal.Box(*(2.0 * half))
            g.placement = pin.SE3(g.placement.rotation, centre)
            resized += 1
        if resized != len(FINGER_LINKS):
            raise ValueError(
                f"finger geometry: found {resized} fingertip boxes in the URDF, expected {len(FINGER_LINKS)}"
            )
        return resized


def _is_tip(g: pin.GeometryObject) -> bool:
    t = g.placement.translation
    box = isinstance(g.geometry, coal.Box)
    return box and abs(t[2] - TIP_CENTRE_Z_M) < 1e-6 and abs(abs(t[1]) - TIP_CENTRE_Y_M) < 1e-6
