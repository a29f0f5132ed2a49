"""Teaching-mode helpers of the Franka backend: the hand's width sampled beside the
1 kHz joint log, and the recording made of both (see :mod:`cvfd.hal.franka`).
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from cvfd.errors import GripperError, ReflexError
from cvfd.hal.franka_motion import WidthSamples, resample_width
from cvfd.hal.types import FaultKind, GuidingRecording

_log = logging.getLogger(__name__)


def recording_from_log(log: dict, widths: WidthSamples | None, capacity: int | None = None) -> GuidingRecording:
    """The :class:`GuidingRecording` of panda-python's ``get_log()`` (``"q"``: N arrays
    (7,) rad; ``"time"``: N robot times in ms) and the hand's width samples (robot clock,
    s), ``t`` from 0. A log that filled its ``capacity`` dropped its oldest samples."""
    q = np.array([np.ravel(v) for v in log.get("q", [])], dtype=float).reshape(-1, 7)
    t_ms = np.array([float(np.ravel(v)[0]) for v in log.get("time", [])], dtype=float)
    if len(q) == 0 or len(t_ms) != len(q):
        raise ReflexError(
            f"teaching mode recorded no usable joint samples ({len(q)} positions, {len(t_ms)} times): "
            "check that the arm was idle and teaching mode was on, then record again.",
            kind=FaultKind.NOT_READY.value,
        )
    if capacity is not None and len(q) >= capacity:
        _log.warning(
            "the teaching log filled its %d samples: the start of the demonstration is lost "
            "(raise hal.franka.max_guiding_s)",
            capacity,
        )
    t_s = t_ms * 1e-3
    width = resample_width(t_s, widths) if widths is not None else None
    return GuidingRecording(t=t_s - t_s[0], q=q, gripper_width_m=width)


class WidthSampler:
    """Reads the hand's width at ``rate_hz`` in a thread, stamped with the robot's clock
    (panda-python's cached state, refreshed by the teaching controller at 1 kHz)."""

    def __init__(self, gripper, panda, rate_hz: float):
        self._gripper, self._panda, self._period_s = gripper, panda, 1.0 / rate_hz
        self._done = threading.Event()
        self._t: list[float] = []
        self._w: list[float] = []
        self._thread = threading.Thread(target=self._loop, name="franka-hand-width", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        while not self._done.is_set():
            try:
                # the hand's read blocks until its next state packet: stamp the middle
                t_before = self._panda.get_state().time.to_sec()
                width = self._gripper.width()
                t_s = 0.5 * (t_before + self._panda.get_state().time.to_sec())
            except (RuntimeError, GripperError) as e:
                _log.warning("hand width no longer sampled while teaching: %s", e)
                return
            self._t.append(t_s)
            self._w.append(width)
            self._done.wait(self._period_s)

    def stop(self) -> WidthSamples:
        self._done.set()
        self._thread.join()
        return WidthSamples(np.array(self._t), np.array(self._w))
