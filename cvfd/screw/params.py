"""Screw parameters of a rigid-body displacement (Chasles).

Every displacement is a rotation about a line combined with a translation along it.
For the twist ``xi = (v, w)`` with ``exp(xi) = T`` (pinocchio's order: linear part
first, angular second):

- ``theta = |w|`` (rad); if it is (numerically) zero the motion is a pure
  translation of ``d = |v|`` metres along ``u = v / d`` (pitch infinite, no axis point),
  and if ``d`` is zero too there is no motion at all;
- otherwise ``u = w / theta`` (unit axis direction), pitch ``h = u . v / theta``
  (m/rad), the point of the axis closest to the frame's origin ``r = u x v / theta``,
  the axis moment ``m = r x u`` (Pluecker coordinates ``(u, m)``), and the
  translation along the axis ``d = h theta``.

Near zero angle the axis point moves far away (``|r| ~ |v| / theta``); that is the
geometry, not a numerical artefact. Below :data:`ROTATION_EPS` the motion is treated
as a translation so that nothing divides by noise.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

#: Rotation angles below this (rad) are treated as no rotation.
ROTATION_EPS = 1e-9
#: Translations below this (m) are treated as no translation.
TRANSLATION_EPS = 1e-12


class ScrewKind(str, enum.Enum):
    NONE = "none"
    TRANSLATION = "translation"
    SCREW = "screw"  # rotation about an axis, possibly with translation along it


@dataclass(frozen=True)
class ScrewParameters:
    """A constant screw motion.

    Attributes
    ----------
    kind : ScrewKind
    axis : ndarray (3,)
        Unit direction of the rotation axis, or of the translation; zeros for NONE.
    point : ndarray (3,) or None
        Point of the axis closest to the frame's origin (m); None unless SCREW.
    moment : ndarray (3,)
        ``point x axis`` (m); zeros unless SCREW.
    pitch : float
        Translation per radian along the axis (m/rad); ``inf`` for TRANSLATION,
        0 for NONE.
    angle : float
        Rotation about the axis (rad), >= 0.
    translation : float
        Signed translation along the axis (m).
    """

    kind: ScrewKind
    axis: np.ndarray
    point: np.ndarray | None
    moment: np.ndarray
    pitch: float
    angle: float
    translation: float

    def to_json(self) -> dict:
        return {
            "kind": self.kind.value,
            "axis": self.axis.tolist(),
            "point_m": None if self.point is None else self.point.tolist(),
            "moment_m": self.moment.tolist(),
            "pitch_m_per_rad": None if np.isinf(self.pitch) else float(self.pitch),
            "angle_rad": float(self.angle),
            "translation_m": float(self.translation),
        }


def screw_of_twist(xi: pin.Motion | np.ndarray) -> ScrewParameters:
    """Screw parameters of ``exp(xi)``; ``xi`` as a pinocchio Motion or (6,) ``[v, w]``."""
    vec = xi.vector if isinstance(xi, pin.Motion) else np.asarray(xi, dtype=float).reshape(6)
    v, w = vec[:3], vec[3:]
    theta = float(np.linalg.norm(w))
    zeros = np.zeros(3)
    if theta < ROTATION_EPS:
        d = float(np.linalg.norm(v))
        if d < TRANSLATION_EPS:
            return ScrewParameters(ScrewKind.NONE, zeros, None, zeros, 0.0, 0.0, 0.0)
        return ScrewParameters(ScrewKind.TRANSLATION, v / d, None, zeros, float("inf"), 0.0, d)
    u = w / theta
    pitch = float(u @ v) / theta
    point = np.cross(u, v) / theta
    return ScrewParameters(ScrewKind.SCREW, u, point, np.cross(point, u), pitch, theta, pitch * theta)


def screw_of_motion(T_base_start: pin.SE3, T_base_end: pin.SE3) -> ScrewParameters:
    """Screw that carries ``T_base_start`` to ``T_base_end``, expressed in the base frame
    (the spatial twist ``log6(T_base_end T_base_start^-1)``): the axis a person would draw
    into the workcell."""
    return screw_of_twist(pin.log6(T_base_end * T_base_start.inverse()))
