"""The slot prior and the view pose: where the slot roughly is, where to look from.

The prior comes from the panel spec (tube spacing, slot spacing, slot angle) and the
panel's nominal pose at the workstation; the conveyor's stopping error (up to about
±10 mm, ±2°) and manufacturing scatter are what perception must remove.

The view pose puts the wrist camera on the prior's slot axis, ``distance_m`` out from
the mouth, looking into the bore (camera z along the slot axis): the bore is then a
round, dark, deep opening in the middle of the image and the collar's face a ring
around it, at a distance where the D415's depth noise is a fraction of a millimetre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError
from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.perception.types import SlotPrior


#: Closest view (m): the D415's minimum depth distance.
MIN_VIEW_DISTANCE_M = 0.16


@dataclass(frozen=True)
class ViewConfig:
    """``distance_m``: camera to the slot's mouth along the prior's axis (m);
    ``tilt_rad``: the camera looks at the mouth from this far off the axis, tilted
    about the slot's x (0: straight along the axis; a little tilt shows more of the
    collar's face below the mouth, where foliage is thinner); ``roll_rad``: the camera
    turned about its optical axis (0: its x along the slot's x). The slot fit does not
    depend on the image's roll; the arm's configuration does (a wrist at its stop on the
    way to one roll may not be on the way to another)."""

    distance_m: float = 0.25
    tilt_rad: float = 0.0
    roll_rad: float = 0.0

    def __post_init__(self) -> None:
        if not MIN_VIEW_DISTANCE_M <= self.distance_m <= 1.0:
            raise ConfigError(
                f"view distance must be within the D415's useful range 0.16..1.0 m, got {self.distance_m}"
            )
        if not abs(self.tilt_rad) <= np.radians(30.0):
            raise ConfigError(f"view tilt must be within ±30°, got {np.degrees(self.tilt_rad):.1f}°")
        if not abs(self.roll_rad) <= np.pi:
            raise ConfigError(f"view roll must be within ±180°, got {np.degrees(self.roll_rad):.1f}°")


#: Fallback views when the preferred one cannot be reached or seen: distance factors
#: and tilts (rad), tried in this order.
VIEW_DISTANCE_FACTORS = (1.0, 0.8, 0.68)
VIEW_TILTS_RAD = (0.0, np.radians(12.0), np.radians(-12.0))
#: ... and then the same views with the camera turned upside down about its axis (rad):
#: on random panels the wrist met its stop on the way to low, flat slots' views
#: (joint 5), and reached them turned by half a turn.
VIEW_ROLLS_RAD = (0.0, np.pi)


def view_candidates(view: ViewConfig = ViewConfig()) -> list[ViewConfig]:
    """The preferred view first, then closer and tilted ones (the closest stays within
    the D415's range), then all of them with the camera turned by :data:`VIEW_ROLLS_RAD`."""
    out = []
    for roll in VIEW_ROLLS_RAD:
        for tilt in VIEW_TILTS_RAD:
            for f in VIEW_DISTANCE_FACTORS:
                d = max(view.distance_m * f, MIN_VIEW_DISTANCE_M)
                turned = float(np.arctan2(np.sin(view.roll_rad + roll), np.cos(view.roll_rad + roll)))
                candidate = ViewConfig(distance_m=d, tilt_rad=view.tilt_rad + tilt, roll_rad=turned)
                if candidate not in out:
                    out.append(candidate)
    return out


def slot_prior(spec: PanelSpec, slot_id: SlotId) -> SlotPrior:
    """The prior of one slot of ``spec``."""
    tube = spec.tube_of(slot_id)
    return SlotPrior(
        slot_id=slot_id,
        T_base_slot=spec.nominal_slot_pose(slot_id),
        slot_diameter_m=tube.slot_diameter_m,
        collar_outer_diameter_m=tube.collar_outer_diameter_m,
        slot_angle_rad=tube.slot_angle_rad,
    )


def view_pose_camera(prior: SlotPrior, view: ViewConfig = ViewConfig()) -> pin.SE3:
    """``T_base_cam`` of the view pose (OpenCV camera frame, z forward)."""
    T_slot_cam = (
        pin.SE3(pin.utils.rotate("x", view.tilt_rad), np.zeros(3))
        * pin.SE3(np.eye(3), np.array([0.0, 0.0, -view.distance_m]))
        * pin.SE3(pin.utils.rotate("z", view.roll_rad), np.zeros(3))
    )
    return prior.T_base_slot * T_slot_cam


def view_pose_tcp(
    prior: SlotPrior, T_hand_cam: pin.SE3, T_hand_tcp: pin.SE3, view: ViewConfig = ViewConfig()
) -> pin.SE3:
    """``T_base_tcp`` that puts the camera (on the hand at ``T_hand_cam``) at the view pose."""
    return view_pose_camera(prior, view) * T_hand_cam.inverse() * T_hand_tcp
