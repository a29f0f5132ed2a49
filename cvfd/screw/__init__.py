"""SE(3) and screw mathematics, nothing else.

Poses are :class:`pinocchio.SE3`; the exponential and logarithm are pinocchio's
``exp6``/``log6``. :mod:`cvfd.screw.batch` holds vectorised variants on arrays of
positions and quaternions for the hot loops (segmentation).
"""

from cvfd.screw.distance import (
    chordal_to_angle,
    angle_to_chordal,
    position_distance,
    rotation_angle,
    rotation_chordal,
)
from cvfd.screw.params import ScrewKind, ScrewParameters, screw_of_motion, screw_of_twist
from cvfd.screw.sclerp import sclerp, sclerp_path
from cvfd.screw.se3 import (
    pose_from_matrix,
    pose_from_xyz_quat,
    pose_to_json,
    pose_to_xyz_quat,
    poses_from_xyz_quat,
    poses_to_xyz_quat,
)

__all__ = [
    "ScrewKind",
    "ScrewParameters",
    "angle_to_chordal",
    "chordal_to_angle",
    "pose_from_matrix",
    "pose_from_xyz_quat",
    "pose_to_json",
    "pose_to_xyz_quat",
    "poses_from_xyz_quat",
    "poses_to_xyz_quat",
    "position_distance",
    "rotation_angle",
    "rotation_chordal",
    "sclerp",
    "sclerp_path",
    "screw_of_motion",
    "screw_of_twist",
]
