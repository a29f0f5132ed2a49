"""From a guiding-mode recording (HAL) to a demonstration.

In teach mode the robot records its joint stream (1 kHz on the Panda) with the hand's
width alongside. A demonstration keeps it at ``rate_hz`` (100 Hz by default: a person's
motion has no content above a few hertz, and segmentation cost grows with samples),
computes the TCP poses by forward kinematics and attaches the task instance it was
shown on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cvfd.errors import DemonstrationError
from cvfd.skill.demonstration import ArmKinematics, Demonstration, TaskInstance, TaskKind

#: Default sample rate of a stored demonstration (Hz).
DEMONSTRATION_RATE_HZ = 100.0


def demonstration_from_recording(
    t: np.ndarray,
    q: np.ndarray,
    gripper_width_m: np.ndarray | None,
    model: ArmKinematics,
    task: TaskInstance,
    kind: TaskKind,
    rate_hz: float = DEMONSTRATION_RATE_HZ,
    metadata: dict[str, Any] | None = None,
) -> Demonstration:
    """Demonstration from a recorded joint stream.

    Parameters
    ----------
    t : (N,) s, strictly increasing; q : (N, 7) rad; gripper_width_m : (N,) m or None.
    rate_hz : keep one sample per ``1 / rate_hz`` seconds (the last sample always).
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if t.ndim != 1 or len(t) < 2 or q.shape != (len(t), 7):
        raise DemonstrationError(f"recording: expected t (N,) and q (N, 7) with N >= 2, got {t.shape}, {q.shape}")
    if not rate_hz > 0:
        raise DemonstrationError(f"recording: rate must be > 0 Hz, got {rate_hz}")
    # Nearest recorded sample to each tick of the new rate; no interpolation, so every
    # kept sample is one the robot really was at.
    ticks = np.arange(t[0], t[-1], 1.0 / rate_hz)
    keep = np.unique(np.r_[np.searchsorted(t, ticks).clip(0, len(t) - 1), len(t) - 1])
    width = None if gripper_width_m is None else np.asarray(gripper_width_m, dtype=float)[keep]
    return Demonstration(
        t=t[keep] - t[0],
        T_base_tcp=tuple(model.fk(qk) for qk in q[keep]),
        task=task,
        kind=kind,
        q=q[keep],
        gripper_width=width,
        metadata=dict(metadata or {}),
    )
