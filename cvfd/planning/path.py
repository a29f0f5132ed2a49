"""Geometric joint paths: what the ScLERP planner produces and the time-scaler consumes.

A :class:`JointPath` is one constant-screw segment: joint waypoints ``q`` (M, 7) rad at
path parameters ``s`` (M,) in [0, 1], such that the TCP pose at ``q[k]`` is (within the
planner's tolerance) ``sclerp(T_base_start, T_base_end, s[k])``: the screw the segment must
keep. ``s`` is the ScLERP parameter itself, so the planned pose for any ``s`` is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import PlanningError


@dataclass(frozen=True)
class JointPath:
    """One constant-screw segment in joint space.

    Attributes
    ----------
    s : ndarray (M,)
        Path parameter, strictly increasing, ``s[0] = 0``, ``s[-1] = 1``.
    q : ndarray (M, 7)
        Joint angles (rad) at each ``s``.
    T_base_start, T_base_end : SE3
        TCP poses the screw carries one into the other (world = robot base).
    label : str
        What the segment is for, for people (``"approach pod"``, ``"insert"``...).
    on_screw : bool
        The TCP follows the screw from ``T_base_start`` to ``T_base_end`` (False: a straight
        line in joint space between the two, for free-space moves only).
    """

    s: np.ndarray
    q: np.ndarray
    T_base_start: pin.SE3
    T_base_end: pin.SE3
    label: str = ""
    on_screw: bool = True

    def __post_init__(self) -> None:
        s = np.asarray(self.s, dtype=float)
        q = np.asarray(self.q, dtype=float)
        if s.ndim != 1 or len(s) < 2 or q.shape != (len(s), q.shape[-1] if q.ndim == 2 else -1):
            raise PlanningError(f"joint path: s (M,) and q (M, n) do not match: {s.shape}, {q.shape}")
        if abs(s[0]) > 1e-12 or abs(s[-1] - 1.0) > 1e-12 or np.any(np.diff(s) <= 0.0):
            raise PlanningError("joint path: s must increase strictly from 0 to 1")
        if not np.all(np.isfinite(q)):
            raise PlanningError("joint path: joint angles contain NaN or infinity")
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "q", q)

    def T_base_planned(self, s: float) -> pin.SE3:
        """The pose the TCP should have at path parameter ``s``."""
        return self.T_base_start * pin.exp6(float(s) * pin.log6(self.T_base_start.inverse() * self.T_base_end))


#: Share of the path parameter added to the arc-length parameter (:func:`arc_length`):
#: keeps it strictly increasing where waypoints do not move the joints at all, and is too
#: small to bend a curve through it anywhere else (a larger share would, where the joints
#: move slowly).
ARC_LENGTH_BLEND = 1e-6


def arc_length(path: JointPath, dq_max: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The joints' arc length along ``path``: its parameter at the waypoints ``u`` (M,),
    from 0 to 1 (the cumulative length of the waypoint polygon, each joint's step divided
    by its velocity limit ``dq_max`` (n,) rad/s, Euclidean norm over the joints, plus
    :data:`ARC_LENGTH_BLEND` of ``path.s``), and the polygon's length (s at those
    velocities). Where the joints do not move: ``path.s`` and 0."""
    s = path.s
    scale = np.ones(path.q.shape[1]) if dq_max is None else np.asarray(dq_max, dtype=float)
    steps = np.linalg.norm(np.diff(path.q, axis=0) / scale, axis=1)
    length = float(steps.sum())
    if length <= 0.0:
        return s.copy(), 0.0
    u = np.r_[0.0, np.cumsum(steps)] / length + ARC_LENGTH_BLEND * s
    return u / u[-1], length
