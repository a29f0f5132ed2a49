"""Construction, validation and serialisation of poses (pinocchio ``SE3``).

Element order on the wire and in files: ``[x, y, z, qx, qy, qz, qw]``, position in
metres, unit quaternion (scalar last). Every constructor checks its input and raises
:class:`cvfd.errors.DataError` with a message naming the problem.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from cvfd.errors import DataError

#: Largest deviation of ``R^T R`` from identity accepted as a rotation matrix.
ORTHONORMAL_TOLERANCE = 1e-6
#: Largest deviation of a quaternion's norm from 1 that is silently normalised
#: (trackers and CSV round-trips lose a few digits); beyond it the input is refused.
QUATERNION_NORM_TOLERANCE = 1e-3


def pose_from_matrix(T: np.ndarray, what: str = "pose") -> pin.SE3:
    """Pose from a homogeneous transform.

    Parameters
    ----------
    T : array-like, shape (4, 4)
        ``[[R, p], [0, 0, 0, 1]]``, ``R`` a rotation matrix, ``p`` in metres.
    what : str
        Name of the pose in error messages.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise DataError(f"{what}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DataError(f"{what}: contains NaN or infinity")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise DataError(f"{what}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ORTHONORMAL_TOLERANCE or np.linalg.det(R) <= 0.0:
        raise DataError(
            f"{what}: rotation part is not a rotation matrix (|R^T R - I| = {err:.2e}, det = {np.linalg.det(R):.4f})"
        )
    return pin.SE3(R.copy(), T[:3, 3].copy())


def _checked_quaternion(q: np.ndarray, what: str) -> np.ndarray:
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise DataError(f"{what}: quaternion [qx, qy, qz, qw] = {q.tolist()} is not of unit norm")
    return q / norm


def pose_from_xyz_quat(xyzquat: Sequence[float] | np.ndarray, what: str = "pose") -> pin.SE3:
    """Pose from ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion, scalar last)."""
    v = np.asarray(xyzquat, dtype=float).reshape(-1)
    if v.shape != (7,):
        raise DataError(f"{what}: expected 7 numbers [x, y, z, qx, qy, qz, qw], got {v.size}")
    if not np.all(np.isfinite(v)):
        raise DataError(f"{what}: contains NaN or infinity")
    q = _checked_quaternion(v[3:], what)
    return pin.XYZQUATToSE3(np.concatenate([v[:3], q]))


def pose_to_xyz_quat(T: pin.SE3) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` of a pose, shape (7,), with ``qw >= 0``."""
    v = np.array(pin.SE3ToXYZQUAT(T), dtype=float)
    if v[6] < 0.0:
        v[3:] = -v[3:]
    return v


def poses_from_xyz_quat(rows: np.ndarray, what: str = "poses") -> list[pin.SE3]:
    """Poses from an array of shape (N, 7), rows ``[x, y, z, qx, qy, qz, qw]``."""
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise DataError(f"{what}: expected shape (N, 7), got {rows.shape}")
    return [pose_from_xyz_quat(r, f"{what}[{i}]") for i, r in enumerate(rows)]


def poses_to_xyz_quat(poses: Sequence[pin.SE3]) -> np.ndarray:
    """Array of shape (N, 7) of poses; quaternion signs are made continuous along the
    sequence (each quaternion in the hemisphere of its predecessor, the first with
    ``qw >= 0``) so that the rows can be interpolated and differentiated."""
    out = np.array([pose_to_xyz_quat(T) for T in poses], dtype=float).reshape(-1, 7)
    for i in range(1, len(out)):
        if np.dot(out[i, 3:], out[i - 1, 3:]) < 0.0:
            out[i, 3:] = -out[i, 3:]
    return out


def yaw_rad(R: np.ndarray) -> float:
    """The turn about z (rad) of rotation ``R`` (3, 3): the heading of its x axis in the
    x-y plane (for a rotation about z alone, its angle)."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def pose_to_json(T: pin.SE3) -> dict[str, list[float]]:
    """``{"position": [x, y, z], "quaternion": [qx, qy, qz, qw]}`` (m; ``qw >= 0``): the
    pose as it appears in cvfd's JSON files and messages."""
    v = pose_to_xyz_quat(T)
    return {"position": v[:3].tolist(), "quaternion": v[3:].tolist()}
