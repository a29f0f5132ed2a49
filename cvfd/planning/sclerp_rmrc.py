"""ScLERP with the Jacobian pseudo-inverse (Sarker, Sinha & Chakraborty, IROS 2020).

From the current joint angles, each segment follows its constant screw to the next key
pose: the screw is sampled at steps of at most ``max_step_m`` / ``max_step_rad``, and at
each sample ``g(s) = g_i exp(s log(g_i^-1 g_f))`` the joint angles are corrected by
damped least-squares steps on the body error ``log6(T_base_tcp(q)^-1 g(s))`` until the TCP
is on the screw within ``tolerance_m`` / ``tolerance_rad``. The first correction at each
sample is exactly the authors' resolved-motion-rate step (the pseudo-inverse applied
to the screw increment); the following ones remove the drift that the pure rate scheme
accumulates, so the TCP stays on the screw all along, not only at the end.

Redundancy: the Panda has 7 joints for 6 constraints; the null space (the self-motion
that keeps the TCP where it is) pushes joints that come within ``limit_zone`` of a
limit back towards the middle of their range. Damping grows only near a singularity,
where the Jacobian's smallest singular value falls below ``singular_value``
(Chiaverini's singular-region damping): a pose that is merely awkward, the arm bent low
over the lowest slots, still converges in a few corrections, while steps stay bounded
where the arm is truly singular.

A pose that cannot be reached, or a joint limit in the way, raises a typed
:class:`~cvfd.errors.PlanningError`: no partial path is ever returned.

The minimal loop, for a single target (cf. pinocchio's IK example)::

    for _ in range(max_iterations):
        T, J = model.fk_jacobian(q)
        err = pin.log6(T.inverse() * T_goal).vector      # body error [v, w]
        if converged(err): break
        q = q + J.T @ solve(J @ J.T + damping**2 * I, err)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import JointLimitError, PlanningError, UnreachablePoseError
from cvfd.planning.path import JointPath
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.self_motion import SelfMotionConfig


@dataclass(frozen=True)
class RmrcConfig:
    """Options of the ScLERP-RMRC planner (SI units).

    Attributes
    ----------
    max_step_m, max_step_rad : float
        Largest TCP translation (m) and rotation (rad) between two waypoints.
    tolerance_m, tolerance_rad : float
        How close to the screw every waypoint must be (0.1 mm and 0.06 degrees by
        default: insertion of a 15 mm pod into a 30 mm slot needs sub-millimetre).
    max_corrections : int
        Damped least-squares corrections per waypoint before giving up.
    damping : float
        Base damping of the least squares (m-equivalent; small).
    singular_value : float
        Smallest singular value of the (6, 7) body Jacobian (m/rad and rad/rad alike)
        below which the damping rises, to ``max_damping`` at a singularity.
        The Panda's is about 0.2 at the ready pose and 0.01 bent low over the
        panel's lowest slots, where the arm must still follow the screws.
    max_damping : float
        Damping added at a singularity.
    between_tolerance_m, between_tolerance_rad : float
        How far the TCP may leave the screw halfway between two waypoints, the joints
        interpolated linearly there (0.5 mm, 0.3 degrees by default).
    max_halvings : int
        Times a waypoint step may be halved where the arm cannot follow it or the
        TCP would leave the screw between waypoints (4: down to 1/16 of a step).
    limit_margin_rad : float
        Waypoints keep this far from every joint limit.
    limit_zone : float
        Fraction of a joint's range near each limit where the null space pushes back.
    null_space_gain : float
        Gain of that push (rad per correction at the limit).
    goal_self_motion_rad : float, default 0
        Where a camera move ends at a pose (not at given joint angles), how far its end
        may swing the elbow along the arm's self-motion (joint-space arc length, rad),
        to the joint angles whose joint line from the start is the fastest clear one
        (:mod:`cvfd.planning.self_motion`). 0: the end the screw lands on. (The daemon
        sets it for the looks after a harvest: ``[daemon] look_self_motion_rad``.)
    goal_self_motion_step_rad : float, default 0.1
        Between two of those candidate ends (rad).
    """

    max_step_m: float = 0.01
    max_step_rad: float = 0.05
    tolerance_m: float = 1e-4
    tolerance_rad: float = 1e-3
    max_corrections: int = 25
    damping: float = 1e-4
    singular_value: float = 0.005
    max_damping: float = 0.05
    between_tolerance_m: float = 5e-4
    between_tolerance_rad: float = 5e-3
    max_halvings: int = 4
    limit_margin_rad: float = 0.01
    limit_zone: float = 0.1
    null_space_gain: float = 0.05
    goal_self_motion_rad: float = 0.0
    goal_self_motion_step_rad: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "max_step_m",
            "max_step_rad",
            "tolerance_m",
            "tolerance_rad",
            "singular_value",
            "between_tolerance_m",
            "between_tolerance_rad",
        ):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"RmrcConfig.{name} must be > 0")
        if self.max_corrections < 1:
            raise ValueError("RmrcConfig.max_corrections must be >= 1")
        if not 0 <= self.max_halvings <= 10:
            raise ValueError("RmrcConfig.max_halvings must be 0..10")
        if not (self.goal_self_motion_rad >= 0.0 and self.goal_self_motion_step_rad > 0.0):
            raise ValueError("RmrcConfig.goal_self_motion_rad must be >= 0 and goal_self_motion_step_rad > 0")

    @property
    def goal_self_motion(self) -> SelfMotionConfig:
        """How far and how finely a camera move's end walks the self-motion."""
        return SelfMotionConfig(self.goal_self_motion_rad, self.goal_self_motion_step_rad)


class ScrewFollower:
    """Plans joint paths that keep the TCP on constant screws."""

    def __init__(self, model: PandaModel, config: RmrcConfig = RmrcConfig()):
        self.model = model
        self.config = config
        lim = model.limits
        self._lo = lim.q_min + config.limit_margin_rad
        self._hi = lim.q_max - config.limit_margin_rad
        self._mid = 0.5 * (lim.q_min + lim.q_max)
        self._zone = config.limit_zone * (lim.q_max - lim.q_min)

    def _null_space_push(self, q: np.ndarray) -> np.ndarray:
        """Joint displacement away from limits that q is within the zone of (rad)."""
        lim = self.model.limits
        below = np.clip((lim.q_min + self._zone - q) / self._zone, 0.0, 1.0)
        above = np.clip((q - (lim.q_max - self._zone)) / self._zone, 0.0, 1.0)
        return self.config.null_space_gain * (below - above)

    def _damping(self, sigma_min: float) -> float:
        """Damping of the least squares for the Jacobian's smallest singular value."""
        cfg = self.config
        closeness = max(0.0, 1.0 - (sigma_min / cfg.singular_value) ** 2)
        return cfg.damping + cfg.max_damping * closeness

    def _correct(self, q: np.ndarray, T_goal: pin.SE3) -> tuple[np.ndarray, float, float, bool]:
        """Damped least-squares corrections of q towards T_goal.

        Returns (q, position error m, rotation error rad, clamped by a joint limit)."""
        cfg = self.config
        clamped = False
        for _ in range(cfg.max_corrections):
            T, J = self.model.fk_jacobian(q)
            err = pin.log6(T.inverse() * T_goal).vector
            e_pos, e_rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if e_pos <= cfg.tolerance_m and e_rot <= cfg.tolerance_rad:
                return q, e_pos, e_rot, clamped
            U, sigma, Vt = np.linalg.svd(J)  # J = U diag(sigma) Vt[:6]; Vt[6] spans the null space
            lam = self._damping(float(sigma[-1]))
            dq = Vt[:6].T @ (sigma / (sigma * sigma + lam * lam) * (U.T @ err))
            push = self._null_space_push(q)
            if np.any(push):
                self_motion = Vt[6]
                dq += self_motion * float(self_motion @ push)
            q_next = q + dq
            q_clip = np.clip(q_next, self._lo, self._hi)
            clamped = clamped or bool(np.any(q_clip != q_next))
            q = q_clip
        T = self.model.fk(q)
        err = pin.log6(T.inverse() * T_goal).vector
        return q, float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:])), clamped

    def follow(self, q_start: np.ndarray, T_base_start: pin.SE3, T_base_end: pin.SE3, label: str = "") -> JointPath:
        """Joint path from ``q_start`` along the screw ``T_base_start -> T_base_end``.

        ``q_start`` (7,) rad should put the TCP at ``T_base_start``; it is corrected onto it
        first (within the tolerance) if it does not. Where a waypoint step cannot be
        followed, or the TCP would leave the screw between two waypoints by more than
        ``between_tolerance_m`` / ``between_tolerance_rad`` (the joints turn fast near
        a singularity), the step is halved, up to ``max_halvings`` times.

        Raises
        ------
        UnreachablePoseError
            The TCP cannot follow the screw (out of reach, singular).
        JointLimitError
            A joint limit blocks the screw.
        """
        cfg = self.config
        q = np.asarray(q_start, dtype=float).copy()
        if q.shape != (self.model.nq,) or not np.all(np.isfinite(q)):
            raise PlanningError(f"start joint angles must be {self.model.nq} finite numbers")
        if not self.model.limits.within_position(q):
            raise JointLimitError(f"{label or 'segment'}: start configuration is outside the joint limits")
        screw = _Screw(T_base_start, pin.log6(T_base_start.inverse() * T_base_end).vector, label or "segment")
        dist, angle = float(np.linalg.norm(screw.xi[:3])), float(np.linalg.norm(screw.xi[3:]))
        ds_nominal = 1.0 / max(1, math.ceil(max(dist / cfg.max_step_m, angle / cfg.max_step_rad)))
        ds_min = ds_nominal / 2**cfg.max_halvings
        q, failure = self._waypoint(q, screw, 0.0)
        if failure is not None:
            raise failure
        s_values, qs = [0.0], [q]
        s, ds = 0.0, ds_nominal
        while s < 1.0:
            s_next = 1.0 if 1.0 - (s + ds) < 0.5 * ds_min else s + ds
            q_next, failure = self._waypoint(q, screw, s_next)
            if failure is None:
                failure = self._leaves_screw_between(q, q_next, screw, s, s_next)
            if failure is None:
                s, q = s_next, q_next
                s_values.append(s)
                qs.append(q)
                ds = min(ds_nominal, 2.0 * ds)
            elif ds > ds_min * (1.0 + 1e-9):
                ds *= 0.5
            else:
                raise failure
        return JointPath(
            s=np.array(s_values), q=np.array(qs), T_base_start=T_base_start, T_base_end=T_base_end, label=label
        )

    def _waypoint(self, q: np.ndarray, screw: "_Screw", s: float) -> tuple[np.ndarray, PlanningError | None]:
        """Joint angles from ``q`` that put the TCP on the screw at ``s``, or why not."""
        cfg = self.config
        T_goal = screw.at(s)
        q, e_pos, e_rot, clamped = self._correct(q, T_goal)
        if e_pos <= cfg.tolerance_m and e_rot <= cfg.tolerance_rad:
            return q, None
        where = f"{screw.label} at s = {s:.3f} (TCP {np.round(T_goal.translation, 3).tolist()} m)"
        detail = f"off the screw by {e_pos * 1e3:.2f} mm / {np.degrees(e_rot):.2f} deg"
        at_limit = np.flatnonzero((q <= self._lo + 1e-9) | (q >= self._hi - 1e-9)) + 1
        if clamped and at_limit.size:
            return q, JointLimitError(f"{where}: joint(s) {at_limit.tolist()} at their limit, {detail}")
        return q, UnreachablePoseError(f"{where}: the arm cannot follow the screw, {detail}")

    def _leaves_screw_between(
        self, q_a: np.ndarray, q_b: np.ndarray, screw: "_Screw", s_a: float, s_b: float
    ) -> UnreachablePoseError | None:
        """Why the TCP would leave the screw halfway between two waypoints (joints
        interpolated linearly), or None if it stays within the between-tolerance."""
        cfg = self.config
        s_mid = 0.5 * (s_a + s_b)
        err = pin.log6(self.model.fk(0.5 * (q_a + q_b)).inverse() * screw.at(s_mid)).vector
        e_pos, e_rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
        if e_pos <= cfg.between_tolerance_m and e_rot <= cfg.between_tolerance_rad:
            return None
        return UnreachablePoseError(
            f"{screw.label} at s = {s_mid:.3f}: near a singularity, the TCP would leave the screw by "
            f"{e_pos * 1e3:.2f} mm / {np.degrees(e_rot):.2f} deg between waypoints (joints turning up to "
            f"{np.abs(q_b - q_a).max():.2f} rad in a step of s = {s_b - s_a:.4f})"
        )


@dataclass(frozen=True)
class _Screw:
    """The constant screw a segment follows: ``T_base_start exp(s xi)`` for s in [0, 1]."""

    T_base_start: pin.SE3
    xi: np.ndarray
    label: str

    def at(self, s: float) -> pin.SE3:
        return self.T_base_start * pin.exp6(s * self.xi)
