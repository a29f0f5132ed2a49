"""The 1 kHz command stream as the Panda's controller judges it: one checker for the
planner's verification (:mod:`cvfd.planning.check`), the Franka backend's refusal before
moving (:mod:`cvfd.hal.franka_motion`) and the simulated robot's reflexes
(:mod:`sim_backend.robot`).

A stream is position commands ``q`` (K, n) rad, one every ``1 / rate_hz`` s. The robot
is at rest before the first command and after the last (:data:`REST_PADDING` copies of
each end), and velocity, acceleration and jerk are the first, second and third
backward differences of the padded commands, as libfranka computes them. A difference
belongs to the newest command of its stencil: the command the controller refuses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cvfd.hal.limits import JointLimits
from cvfd.hal.types import FaultKind

#: Rest samples before and after the stream: a jerk stencil reaches three samples back.
REST_PADDING = 3
#: Relative slack on the dynamic limits and absolute slack on positions (rad), for float
#: rounding only: the planner owns the margins, the controller allows none.
LIMIT_SLACK = 1e-6
POSITION_SLACK_RAD = 1e-9
#: The differenced quantities, in reporting order (position comes before all of them).
DIFFERENCES = (
    ("velocity", FaultKind.JOINT_VELOCITY_LIMIT, "rad/s"),
    ("acceleration", FaultKind.JOINT_ACCELERATION_DISCONTINUITY, "rad/s^2"),
    ("jerk", FaultKind.JOINT_JERK_DISCONTINUITY, "rad/s^3"),
)


@dataclass(frozen=True)
class StreamViolation:
    """The first command of a stream that breaks a limit.

    Attributes
    ----------
    command : int
        Index of the offending command; ``>= K`` (the stream's length) when the stream
        does not come to rest and the break is in the padding after it.
    kind : FaultKind
        What the controller reports.
    quantity, unit : str
        ``"position"`` (rad), ``"velocity"`` (rad/s), ``"acceleration"`` (rad/s^2),
        ``"jerk"`` (rad/s^3).
    joint : int
        0-based joint index.
    value, limit : float
        The commanded value and the limit it breaks, in ``unit`` (for position the
        bound it passes, signed).
    """

    command: int
    kind: FaultKind
    quantity: str
    unit: str
    joint: int
    value: float
    limit: float

    @property
    def ratio(self) -> float:
        """``|value| / |limit|``."""
        return abs(self.value) / abs(self.limit)


def padded_differences(q: np.ndarray, rate_hz: float | None) -> list[np.ndarray]:
    """Velocity, acceleration, jerk of the commands ``q`` (K, n) with the robot at rest
    before and after, each joint-major (n, K + 2 P - 1 - i) for i = 0, 1, 2 (reductions
    over time then run on contiguous rows). With ``rate_hz`` None: the bare differences
    (rad per period^i), unscaled."""
    K, n = q.shape
    rows = np.empty((n, K + 2 * REST_PADDING))
    rows[:, :REST_PADDING] = q[:1].T
    rows[:, REST_PADDING : REST_PADDING + K] = q.T
    rows[:, REST_PADDING + K :] = q[-1:].T
    out = []
    d = rows
    for _ in DIFFERENCES:
        d = np.subtract(d[:, 1:], d[:, :-1])  # slicing: np.diff's overhead shows at this size
        out.append(d)
    if rate_hz is not None:
        for i, d in enumerate(out):
            d *= rate_hz ** (i + 1)
    return out


def first_violation(
    q: np.ndarray,
    limits: JointLimits,
    rate_hz: float,
    slack: float = LIMIT_SLACK,
    position_slack_rad: float = POSITION_SLACK_RAD,
) -> StreamViolation | None:
    """The earliest command of ``q`` (K, n) rad at ``rate_hz`` that breaks ``limits``, or
    None. Only values above a limit break it (by more than ``slack`` relative, or
    ``position_slack_rad`` for positions); at the same command position is reported
    before velocity, acceleration and jerk."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    found: list[StreamViolation] = []
    outside = np.maximum(limits.q_min - position_slack_rad - q, q - limits.q_max - position_slack_rad)
    bad = np.flatnonzero((outside > 0.0).any(axis=1))
    if len(bad):
        found.append(_position_violation(int(bad[0]), q[bad[0]], outside[bad[0]], limits))
    caps = (limits.dq_max, limits.ddq_max, limits.dddq_max)
    for order, (d, (name, kind, unit), cap) in enumerate(
        zip(padded_differences(q, rate_hz), DIFFERENCES, caps), start=1
    ):
        ratio = np.abs(d) / cap[:, None]  # (n, K')
        bad = np.flatnonzero((ratio > 1.0 + slack).any(axis=0))
        if not len(bad):
            continue
        i = int(bad[0])
        j = int(np.argmax(ratio[:, i]))
        # difference i has padded sample i + order as its newest: command i + order - P.
        found.append(StreamViolation(i + order - REST_PADDING, kind, name, unit, j, float(d[j, i]), float(cap[j])))
    return min(found, key=lambda v: v.command) if found else None


def newest_violation(
    history: np.ndarray,
    limits: JointLimits,
    rate_hz: float,
    index: int,
    slack: float = LIMIT_SLACK,
    position_slack_rad: float = POSITION_SLACK_RAD,
) -> StreamViolation | None:
    """Whether the newest of ``history`` (4, n) rad (the last four commands at ``rate_hz``,
    oldest first) breaks ``limits`` as :func:`first_violation` judges: its position, or
    the velocity, acceleration or jerk of the newest differences. ``index``: its command
    number in the stream. For a stream checked as it arrives, command by command."""
    q = history[-1]
    outside = np.maximum(limits.q_min - position_slack_rad - q, q - limits.q_max - position_slack_rad)
    if (outside > 0.0).any():
        return _position_violation(index, q, outside, limits)
    d = history
    caps = (limits.dq_max, limits.ddq_max, limits.dddq_max)
    for order, ((name, kind, unit), cap) in enumerate(zip(DIFFERENCES, caps), start=1):
        d = np.diff(d, axis=0)
        value = d[-1] * rate_hz**order
        ratio = np.abs(value) / cap
        if (ratio > 1.0 + slack).any():
            j = int(np.argmax(ratio))
            return StreamViolation(index, kind, name, unit, j, float(value[j]), float(cap[j]))
    return None


def _position_violation(index: int, q: np.ndarray, outside: np.ndarray, limits: JointLimits) -> StreamViolation:
    """Command ``index`` at ``q`` (n,) rad, ``outside`` (n,) rad past the position limits
    (positive where past), as a violation of its joint furthest out."""
    j = int(np.argmax(outside))
    bound = limits.q_min[j] if q[j] < limits.q_min[j] else limits.q_max[j]
    return StreamViolation(index, FaultKind.JOINT_POSITION_LIMIT, "position", "rad", j, float(q[j]), float(bound))
