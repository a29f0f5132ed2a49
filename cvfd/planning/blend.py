"""Key poses passed without stopping: one joint curve and one time law over several segments.

Rest to rest, every key pose of a task is a full stop, also where nothing happens there.
Where no gripper action waits at a join and the joint path is smooth enough there, the
segments on both sides are planned as one: a C2 cubic spline through all their waypoints
(:func:`composite_spline`), one time law along it, and each segment keeps its own part
(:func:`piece_spline`, :meth:`~cvfd.planning.time_law.TimeLaw.window`), so that the
trajectory still has one segment per path and everything that reads segments (the
executor, the checks, the logs) sees the same plan.

A spline through waypoints on both sides of a corner cuts the corner: between the
waypoints next to the join it leaves the segments' own curves. :func:`blend_joins` makes
that cut as small as needed: it adds waypoints from each segment's own curve ever closer
to the join (halving the distance each time) until the TCP stays within
:attr:`BlendConfig.tolerance_m` and :attr:`BlendConfig.tolerance_rad` of both segments'
curves, or leaves the join a stop. Between two demonstrated screws (inside the region of
interest of an object, where the slot's or the tray's axis matters) the tolerance is the
planner's own (:attr:`BlendConfig.axis_tolerance_m`, ``_rad``); where the joint path turns
back or turns sharply (joint tangents more than about 45 degrees apart) the join stays a stop.

Units: joint angles rad, TCP distances m and rad; a spline's parameter is unitless, its
knots span [0, 1]. Design notes: docs/design/blending.md
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline

from cvfd.planning.path import JointPath, arc_length
from cvfd.planning.robot_model import PandaModel

#: Spline end conditions, as :func:`cvfd.planning.timescale.joint_spline`'s.
_SPLINE_BC = "not-a-knot"
#: Length (s at the velocity limits) given to a path that does not move the joints, so
#: that the composite's knots still increase through it.
_SHORTEST_S = 1e-9
#: Waypoint intervals on each side of a join where the cut is measured: a cubic spline's
#: change from one waypoint decays about fourfold per interval.
_MEASURED_INTERVALS = 3
#: TCP samples per measured interval.
_SAMPLES_PER_INTERVAL = 6


@dataclass(frozen=True)
class BlendConfig:
    """Where and how closely a join may be passed without stopping.

    Attributes
    ----------
    enabled : bool, default True
        Pass joins where the rules below allow; False: every join is a stop.
    tolerance_m, tolerance_rad : float, default 3e-4 m, 3.5e-3 rad (0.3 mm, 0.2 deg)
        Largest TCP distance (position, rotation angle) of the blended curve from the
        segments' own curves near a join.
    axis_tolerance_m, axis_tolerance_rad : float, default 1e-4 m, 1e-3 rad
        The same between two demonstrated screws (the planner's own waypoint tolerance).
    max_refinements : int, default 6
        At most this many halvings of the distance to the join of the waypoints added
        on each side before the join is left a stop.
    min_tangent_cos : float, default 0.7
        A join whose joint-space tangents have a cosine at or below this (45.6 degrees
        apart) stays a stop: a corner that sharp, rounded within the tolerance, can only be
        passed slowly (on 176 planned tasks, blending such joins too made no motion
        shorter by more than 0.1 % and cost planning time); one that turns back (cosine
        <= 0) never passes.
    """

    enabled: bool = True
    tolerance_m: float = 3e-4
    tolerance_rad: float = 3.5e-3
    axis_tolerance_m: float = 1e-4
    axis_tolerance_rad: float = 1e-3
    max_refinements: int = 6
    min_tangent_cos: float = 0.7

    def __post_init__(self) -> None:
        for name in ("tolerance_m", "tolerance_rad", "axis_tolerance_m", "axis_tolerance_rad"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"blending: {name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.max_refinements <= 20:
            raise ValueError(f"blending: max_refinements must be 0..20, got {self.max_refinements!r}")
        if not -1.0 <= self.min_tangent_cos < 1.0:
            raise ValueError(f"blending: min_tangent_cos must be in [-1, 1), got {self.min_tangent_cos!r}")


def composite_spline(paths: Sequence[JointPath], dq_max: np.ndarray) -> tuple[CubicSpline, np.ndarray]:
    """One C2 curve ``q(x)`` through the waypoints of consecutive ``paths`` (each starts
    where the one before ends), ``x`` the joints' arc length normalised to [0, 1]; and the
    parameters (P + 1,) where each path starts and the last ends."""
    # Each path's own arc-length parameter (its spline's knots), scaled to its length.
    parts = [arc_length(p, dq_max) for p in paths]
    lengths = [u * max(length, _SHORTEST_S) for u, length in parts]
    offsets = np.r_[0.0, np.cumsum([length[-1] for length in lengths])]
    total = offsets[-1]
    x = np.concatenate([lengths[0]] + [o + length[1:] for o, length in zip(offsets[1:], lengths[1:])])
    q = np.concatenate([paths[0].q] + [p.q[1:] for p in paths[1:]])
    return CubicSpline(x / total, q, axis=0, bc_type=_SPLINE_BC), offsets / total


def piece_spline(composite: CubicSpline, first: int, last: int, x_from: float, x_to: float) -> CubicSpline:
    """The part of ``composite`` over its knots ``first..last`` (one path's waypoints),
    from ``x_from`` to ``x_to`` (within rounding of those two knots), re-parameterised to
    [0, 1]: ``q(u) = composite(x_from + u (x_to - x_from))``, its knots aligned with the
    path's waypoints."""
    span = x_to - x_from
    local = (composite.x[first : last + 1] - x_from) / span
    local[0], local[-1] = 0.0, 1.0
    c = composite.c[:, first:last].copy()  # (4, intervals, n): powers 3, 2, 1, 0 of (x - x_k)
    shift = x_from - composite.x[first]  # the first interval starts at x_from: expand it there
    if shift != 0.0:
        a3, a2, a1, _ = c[:, 0]
        c[:, 0] = np.stack([a3, a2 + 3.0 * a3 * shift, a1 + shift * (2.0 * a2 + 3.0 * a3 * shift), composite(x_from)])
    c *= (span ** np.array([3.0, 2.0, 1.0, 0.0]))[:, None, None]
    return CubicSpline.construct_fast(c, local, extrapolate=True, axis=0)


@dataclass(frozen=True)
class _OwnCurve:
    """A path's own curve (its spline, knots aligned with its waypoints ``s``), read at
    path parameters ``s``: it stays the reference when waypoints are added to the path."""

    spline: CubicSpline
    s: np.ndarray

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return self.spline(np.interp(s, self.s, self.spline.x))


def _densified(path: JointPath, own: _OwnCurve, at_end: bool, levels: int) -> JointPath:
    """``path`` with ``levels`` waypoints on its own curve added in the waypoint interval
    next to its end (or its start): at a half, a quarter... of that interval from it."""
    if levels == 0:
        return path
    fractions = 0.5 ** np.arange(1, levels + 1)
    s = path.s
    extra = s[-1] - (s[-1] - s[-2]) * fractions if at_end else s[0] + (s[1] - s[0]) * fractions
    s_new = np.unique(np.r_[s, extra])
    keep = np.isin(s_new, s)
    q_new = own(s_new)
    q_new[keep] = path.q  # the planned waypoints stay exactly as they were
    return replace(path, s=s_new, q=q_new)


def _cut(
    model: PandaModel, a: JointPath, b: JointPath, own_a: _OwnCurve, own_b: _OwnCurve, dq_max: np.ndarray
) -> tuple[float, float]:
    """Largest TCP distance (m, rad) of the curve through ``a``'s and ``b``'s waypoints
    from their own curves, over the :data:`_MEASURED_INTERVALS` waypoint intervals on
    each side of their join."""
    composite, _ = composite_spline([a, b], dq_max)
    na = len(a.s)
    sides = (
        (a, own_a, composite.x[:na], slice(-_MEASURED_INTERVALS - 1, None)),
        (b, own_b, composite.x[na - 1 :], slice(0, _MEASURED_INTERVALS + 1)),
    )
    worst_m = worst_rad = 0.0
    for path, own, knots, near in sides:
        k = knots[near]
        x = np.linspace(k[0], k[-1], (len(k) - 1) * _SAMPLES_PER_INTERVAL + 1)
        for q_blend, q_own in zip(composite(x), own(np.interp(x, knots, path.s))):
            T_blend, T_own = model.fk(q_blend), model.fk(q_own)
            worst_m = max(worst_m, float(np.linalg.norm(T_blend.translation - T_own.translation)))
            worst_rad = max(worst_rad, float(np.linalg.norm(pin.log3(T_own.rotation.T @ T_blend.rotation))))
    return worst_m, worst_rad


def blend_joins(
    model: PandaModel,
    paths: Sequence[JointPath],
    may_pass: Sequence[bool],
    on_axis: Sequence[bool],
    splines: Sequence[CubicSpline],
    dq_max: np.ndarray,
    config: BlendConfig = BlendConfig(),
) -> tuple[list[JointPath], list[bool]]:
    """Decide which joins of ``paths`` (P,) the time law passes without stopping.

    Parameters
    ----------
    may_pass : sequence of bool (P - 1,)
        Joins the task allows to pass (no gripper action there).
    on_axis : sequence of bool (P - 1,)
        Joins between two demonstrated screws: the axis tolerance applies.
    splines : sequence of CubicSpline (P,)
        Each path's own curve, knots aligned with its waypoints
        (:func:`cvfd.planning.timescale.joint_spline`).
    dq_max : ndarray (n,)
        Velocity limits (rad/s), the arc length's units.

    Returns
    -------
    paths : list of JointPath (P,)
        With the waypoints added near each passed join (on the paths' own curves; the
        planned waypoints are kept).
    passed : list of bool (P - 1,)
        The joins to pass.
    """
    out = list(paths)
    passed = [False] * (len(paths) - 1)
    if not config.enabled:
        return out, passed
    own = [_OwnCurve(spline, path.s) for spline, path in zip(splines, paths)]
    for j in range(len(paths) - 1):
        a, b = out[j], out[j + 1]
        if not may_pass[j] or _still(a) or _still(b):
            continue
        ta, tb = splines[j](splines[j].x[-1], 1), splines[j + 1](splines[j + 1].x[0], 1)
        if float(ta @ tb) <= config.min_tangent_cos * float(np.linalg.norm(ta) * np.linalg.norm(tb)):
            continue  # the path turns back here
        tol_m, tol_rad = (
            (config.axis_tolerance_m, config.axis_tolerance_rad)
            if on_axis[j]
            else (config.tolerance_m, config.tolerance_rad)
        )
        for levels in range(config.max_refinements + 1):
            a_dense = _densified(a, own[j], True, levels)
            b_dense = _densified(b, own[j + 1], False, levels)
            cut_m, cut_rad = _cut(model, a_dense, b_dense, own[j], own[j + 1], dq_max)
            if cut_m <= tol_m and cut_rad <= tol_rad:
                out[j], out[j + 1], passed[j] = a_dense, b_dense, True
                break
    return out, passed


def _still(path: JointPath) -> bool:
    """Whether the path does not move the joints at all (a zero-duration segment)."""
    return bool(np.max(np.abs(path.q - path.q[0])) <= 1e-9)
