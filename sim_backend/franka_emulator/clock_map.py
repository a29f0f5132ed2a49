"""libfranka's clock against the simulated one.

libfranka's clock is the robot state's message id, one per millisecond tick of the stream (``RobotState.time``,
ms); it runs on while the simulated arm stands still and its clock with it. :class:`ClockMap` books the pairs
(message id, simulated time) where the simulated clock's rate changes, and maps a libfranka time back.
"""

from __future__ import annotations

import threading

import numpy as np


class ClockMap:
    """Pairs (message id, simulated time, s), as few as the line they draw needs; thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ids: list[int] = []
        self._sim_s: list[float] = []

    def __len__(self) -> int:
        return len(self._ids)

    def book(self, message_id: int, sim_now_s: float) -> None:
        """The state ``message_id`` goes out at simulated time ``sim_now_s``."""
        with self._lock:
            ids, sim = self._ids, self._sim_s
            if sim and sim_now_s == sim[-1]:
                return
            if ids and ids[-1] != message_id - 1:
                # The clock stood still since the last pair: book where it still stood, so that
                # interpolating between the pairs keeps it still there.
                ids.append(message_id - 1)
                sim.append(sim[-1])
            elif len(ids) >= 2:
                before = (sim[-1] - sim[-2]) / (ids[-1] - ids[-2])
                if abs((sim_now_s - sim[-1]) - before) < 1e-12:  # on the line of the pairs before (1 ms a tick)
                    ids.pop()  # keep the line's ends only: an hour of motion is a few pairs, not millions
                    sim.pop()
            ids.append(message_id)
            sim.append(sim_now_s)

    def simulated_time_at(self, robot_time_s: float, default_s: float) -> float:
        """The simulated time (s) when libfranka's clock read ``robot_time_s`` (s); ``default_s`` before any."""
        with self._lock:
            ids, sim = np.array(self._ids, dtype=float), np.array(self._sim_s)
        if not len(ids):
            return float(default_s)
        return float(np.interp(robot_time_s * 1000.0, ids, sim))
