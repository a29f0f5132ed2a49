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
