"""Grasp and release events from the demonstration's gripper-width signal.

While the farmer guides the arm, the hand is closed on the pod (or stem) and later
opened. A *grasp* is a closing of at least ``min_change_m`` from the widest opening
since the last release; a *release* an opening of at least ``min_change_m`` from the
narrowest width since the grasp. The event is placed where the width starts to change
(the hand is at the grasp pose then; it rests while the fingers move), so that the
grasp pose is a key pose of the segmentation.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from cvfd.errors import DemonstrationError


class GripperAction(str, enum.Enum):
    GRASP = "grasp"
    RELEASE = "release"


@dataclass(frozen=True)
class GripperEventConfig:
    """Attributes: ``min_change_m`` width change that counts as an event (m);
    ``still_m`` width change per sample below which the fingers count as still (m)."""

    min_change_m: float = 0.005
    still_m: float = 1e-4


@dataclass(frozen=True)
class GripperEvent:
    """An event at sample ``index``; ``width_m`` is the width the fingers settled at
    after it (the held object's width for a grasp, the opening for a release)."""

    index: int
    action: GripperAction
    width_m: float

    def to_json(self) -> dict:
        return {"index": self.index, "action": self.action.value, "width_m": self.width_m}


def _start_of_change(w: np.ndarray, k: int, sign: float, still_m: float) -> int:
    """Walk back from sample k to where the width began moving in direction ``sign``."""
    while k > 0 and sign * (w[k] - w[k - 1]) > still_m:
        k -= 1
    return k


def _settled_width(w: np.ndarray, k: int, still_m: float) -> float:
    """Width once the fingers stop moving after sample k."""
    while k + 1 < len(w) and abs(w[k + 1] - w[k]) > still_m:
        k += 1
    return float(w[k])


def detect_gripper_events(width_m: np.ndarray, config: GripperEventConfig = GripperEventConfig()) -> list[GripperEvent]:
    """Grasp and release events, in time order, from widths (N,) in metres."""
    w = np.asarray(width_m, dtype=float)
    if w.ndim != 1 or not np.all(np.isfinite(w)):
        raise DemonstrationError("gripper widths must be a finite 1-D array")
    events: list[GripperEvent] = []
    closed = False
    ref = w[0] if len(w) else 0.0  # widest since release, or narrowest since grasp
    for k in range(1, len(w)):
        if not closed:
            ref = max(ref, w[k])
            if ref - w[k] >= config.min_change_m:
                start = _start_of_change(w, k, -1.0, config.still_m)
                events.append(GripperEvent(start, GripperAction.GRASP, _settled_width(w, k, config.still_m)))
                closed, ref = True, w[k]
        else:
            ref = min(ref, w[k])
            if w[k] - ref >= config.min_change_m:
                start = _start_of_change(w, k, +1.0, config.still_m)
                events.append(GripperEvent(start, GripperAction.RELEASE, _settled_width(w, k, config.still_m)))
                closed, ref = False, w[k]
    return events
