"""Perception: the pose of the slot to plant into, from one RGB-D image.

The slot prior (panel spec + nominal pose) says roughly where the slot is; the camera
looks at it from a view pose; a segmenter finds the slot's opening around the prior's
pixel; the mask's rim, de-projected with the depth, gives the slot's pose; sanity
checks refuse what the image cannot support (typed PerceptionError).
"""

from cvfd.perception.look import look_at_panel, look_at_slot
from cvfd.perception.panel_registration import PanelRegistrationConfig, register_panel
from cvfd.perception.prior import ViewConfig, slot_prior
from cvfd.perception.segmenters import PerceptionConfig, build_segmenter
from cvfd.perception.slot_fit import SlotFitConfig, estimate_slot_pose
from cvfd.perception.types import Segmenter, SlotEstimate, SlotObservation

__all__ = [
    "PanelRegistrationConfig",
    "PerceptionConfig",
    "Segmenter",
    "SlotEstimate",
    "SlotFitConfig",
    "SlotObservation",
    "ViewConfig",
    "build_segmenter",
    "estimate_slot_pose",
    "look_at_panel",
    "look_at_slot",
    "register_panel",
    "slot_prior",
]
