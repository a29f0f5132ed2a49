"""Screw linear interpolation (ScLERP) on pinocchio's exp6/log6.

``g(t) = g_i exp(t log(g_i^-1 g_f))`` for ``t`` in [0, 1] moves the frame along the
single constant screw that carries ``g_i`` to ``g_f``; it is what
``pin.SE3.Interpolate`` computes. It is invariant under a change of world frame:
``sclerp(T g_i, T g_f, t) = T sclerp(g_i, g_f, t)``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pinocchio as pin


def sclerp(T_base_start: pin.SE3, T_base_end: pin.SE3, t: float) -> pin.SE3:
    """Pose at fraction ``t`` (0 gives start, 1 gives end) along the screw."""
    return T_base_start * pin.exp6(t * pin.log6(T_base_start.inverse() * T_base_end))


def sclerp_path(T_base_start: pin.SE3, T_base_end: pin.SE3, ts: Iterable[float]) -> list[pin.SE3]:
    """Poses at each fraction of ``ts`` along the screw (one log6, one exp6 per pose)."""
    xi = pin.log6(T_base_start.inverse() * T_base_end)
    return [T_base_start * pin.exp6(float(t) * xi) for t in np.asarray(list(ts), dtype=float)]
