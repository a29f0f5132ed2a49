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
    still_m: float = 1e-5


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
                events.append(GripperEvent(start, GripperAction.GRASP, float(w[k])))
                closed, ref = True, w[k]
        else:
            ref = min(ref, w[k])
            if w[k] - ref >= config.min_change_m:
                start = _start_of_change(w, k, +1.0, config.still_m)
                events.append(GripperEvent(start, GripperAction.RELEASE, float(w[k])))
                closed, ref = False, w[k]
    return _with_settled_widths(w, events)


def _with_settled_widths(w: np.ndarray, events: list[GripperEvent]) -> list[GripperEvent]:
    """Each event's width: where the fingers settled before the next event (closed on
    the object: the narrowest; opened: the widest), whatever the recording rate."""
    out = []
    for n, e in enumerate(events):
        end = events[n + 1].index if n + 1 < len(events) else len(w)
        window = w[e.index : max(end, e.index + 1)]
        settled = float(window.min() if e.action is GripperAction.GRASP else window.max())
        out.append(GripperEvent(e.index, e.action, settled))
    return out
