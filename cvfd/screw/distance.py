"""Distances between poses, as used by segmentation and by the trajectory checks.

- position distance: Euclidean distance of the origins, metres;
- rotation distance: chordal distance of unit quaternions,
  ``min(|q1 - q2|, |q1 + q2|)`` (dimensionless, in [0, sqrt 2]); it equals
  ``2 sin(angle / 4)`` for the rotation angle between the two orientations, so 0.15
  is about 17.2 degrees. :func:`rotation_angle` gives the angle itself (radians);
  people read degrees (``np.degrees``).

Both are invariant under a change of world frame (left multiplication of both poses
by the same transform), which is what makes segmentation frame invariant.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def position_distance(T1: pin.SE3, T2: pin.SE3) -> float:
    """Distance of the two origins, metres."""
    return float(np.linalg.norm(T1.translation - T2.translation))


def rotation_chordal(T1: pin.SE3, T2: pin.SE3) -> float:
    """Quaternion chordal distance ``min(|q1 - q2|, |q1 + q2|)`` of the orientations."""
    q1 = pin.Quaternion(T1.rotation).coeffs()
    q2 = pin.Quaternion(T2.rotation).coeffs()
    return float(min(np.linalg.norm(q1 - q2), np.linalg.norm(q1 + q2)))


def rotation_angle(T1: pin.SE3, T2: pin.SE3) -> float:
    """Angle of the rotation between the two orientations, radians, in [0, pi]."""
    return float(np.linalg.norm(pin.log3(T1.rotation.T @ T2.rotation)))


def chordal_to_angle(chordal: float | np.ndarray) -> float | np.ndarray:
    """Rotation angle (rad) that has the given quaternion chordal distance."""
    return 4.0 * np.arcsin(np.clip(np.asarray(chordal) / 2.0, 0.0, 1.0))


def angle_to_chordal(angle: float | np.ndarray) -> float | np.ndarray:
    """Quaternion chordal distance of a rotation by ``angle`` radians."""
    return 2.0 * np.sin(np.abs(np.asarray(angle)) / 4.0)
