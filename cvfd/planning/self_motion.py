"""The Panda's self-motion: the joint angles that hold the TCP where it is.

Seven joints for six degrees of freedom leave the arm one way to move without moving the
TCP (the elbow swinging about the line from shoulder to wrist). Where a free move ends at
a pose, not at given joint angles, any point of that one-dimensional family will do, and
the joint line to some of them is much shorter than to the one the screw follower happens
to land on. :func:`self_motion` walks the family from one solution; :func:`line_time_s`
ranks the joint lines to its points cheaply; :func:`fastest_first` does both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.hal.limits import JointLimits
from cvfd.planning.path_rates import bang_coast_bang_duration
from cvfd.planning.robot_model import PandaModel


@dataclass(frozen=True)
class SelfMotionConfig:
    """How far and how finely :func:`self_motion` walks (rad of joint-space arc length,
    the Euclidean norm over the seven joints).

    Attributes
    ----------
    span_rad : float, default 1.5
        Each way from the start, at most; 0 walks nowhere.
    step_rad : float, default 0.1
        Between two returned solutions.
    tolerance_m, tolerance_rad : float, default 1e-6 m, 1e-6 rad
        How close to the start's TCP pose every returned solution holds it.
    limit_margin_rad : float, default 0.05
        Every returned solution keeps this far from each joint limit; the walk stops
        where it would not.
    """

    span_rad: float = 1.5
    step_rad: float = 0.1
    tolerance_m: float = 1e-6
    tolerance_rad: float = 1e-6
    limit_margin_rad: float = 0.05

    def __post_init__(self) -> None:
        if not self.span_rad >= 0.0:
            raise ValueError(f"self motion: span_rad must be >= 0, got {self.span_rad}")
        for name in ("step_rad", "tolerance_m", "tolerance_rad", "limit_margin_rad"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"self motion: {name} must be > 0, got {getattr(self, name)}")


#: Gauss-Newton corrections back onto the pose after each step along the null space.
CORRECTIONS = 6
#: Below this smallest singular value of the TCP's Jacobian (m/rad and rad/rad alike)
#: the null space is no longer one line: the walk stops there.
SINGULAR_VALUE = 1e-3


def self_motion(model: PandaModel, q: np.ndarray, config: SelfMotionConfig = SelfMotionConfig()) -> list[np.ndarray]:
    """Joint angles (7,) rad that put the TCP where ``q`` (7,) rad does, within the
    tolerances: ``q`` itself first, then the walk along the Jacobian's null space both
    ways, every ``step_rad``, up to ``span_rad`` or until a joint limit's margin, a
    singularity or a step that does not land back on the pose ends that way."""
    q = np.asarray(q, dtype=float)
    if q.shape != (model.nq,):
        raise ValueError(f"self motion: joint angles ({model.nq},) expected, got {q.shape}")
    T_goal = model.fk(q)
    out = [q.copy()]
    steps = int(np.floor(config.span_rad / config.step_rad + 1e-9))
    for sign in (1.0, -1.0):
        qc, previous = q.copy(), None
        for _ in range(steps):
            n = _null_direction(model, qc, previous)
            if n is None:
                break
            nxt = _onto_pose(model, qc + sign * config.step_rad * n, T_goal, config)
            if nxt is None or not model.limits.within_position(nxt, config.limit_margin_rad):
                break
            out.append(nxt)
            qc, previous = nxt, n
    return out


def line_time_s(q_from: np.ndarray, q_to: np.ndarray, limits: JointLimits) -> float:
    """A lower bound of the rest-to-rest time of the joint line ``q_from`` → ``q_to``
    (each (7,) rad) under ``limits``' velocities (rad/s) and accelerations (rad/s^2),
    jerk ignored: the slowest joint's bang-coast-bang time (s)."""
    d = np.abs(np.asarray(q_to, dtype=float) - np.asarray(q_from, dtype=float))
    return float(bang_coast_bang_duration(d, limits.dq_max, limits.ddq_max).max())


def fastest_first(
    model: PandaModel, q_from: np.ndarray, q_end: np.ndarray, config: SelfMotionConfig = SelfMotionConfig()
) -> list[np.ndarray]:
    """:func:`self_motion` of ``q_end``, ordered by :func:`line_time_s` from ``q_from``
    (the fastest joint line first; ties keep ``q_end`` ahead)."""
    family = self_motion(model, q_end, config)
    times = [line_time_s(q_from, c, model.limits) for c in family]
    return [family[i] for i in np.argsort(times, kind="stable")]


def _null_direction(model: PandaModel, q: np.ndarray, previous: np.ndarray | None) -> np.ndarray | None:
    """The unit null-space vector of the TCP's (6, 7) Jacobian at ``q``, signed like
    ``previous`` (the walk keeps its way) or, first, so that joint 3 increases; None near
    a singularity, where the null space is not one line."""
    _, J = model.fk_jacobian(q)
    _, s, vt = np.linalg.svd(J)
    if s[-1] < SINGULAR_VALUE:
        return None
    n = vt[-1]
    reference = previous if previous is not None else np.eye(len(n))[2]
    return -n if float(n @ reference) < 0.0 else n


def _onto_pose(model: PandaModel, q: np.ndarray, T_goal: pin.SE3, config: SelfMotionConfig) -> np.ndarray | None:
    """``q`` corrected back onto ``T_goal`` (Gauss-Newton on the body twist), or None if
    it does not get within the tolerances."""
    for correction in range(CORRECTIONS + 1):  # the last pass only checks
        T, J = model.fk_jacobian(q)
        err = pin.log6(T.inverse() * T_goal).vector
        if np.linalg.norm(err[:3]) <= config.tolerance_m and np.linalg.norm(err[3:]) <= config.tolerance_rad:
            return q
        if correction < CORRECTIONS:
            q = q + np.linalg.pinv(J) @ err
    return None
