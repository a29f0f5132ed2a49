"""The layout of a demonstration file (MCAP, JSON schemas): the channels, the schemas
their messages follow, the metadata record. :mod:`cvfd.skill.demo_io` writes and reads
it; the table of channels is in its docstring."""

from __future__ import annotations

from typing import Any

import pinocchio as pin

from cvfd.screw.se3 import pose_to_xyz_quat
from cvfd.skill.demonstration import ARM_JOINTS

#: Version of this layout; written to and checked in the metadata record. Version 2:
#: joint states as ``foxglove.JointStates`` (version 1: ``cvfd.JointState``, still read),
#: the TCP path channel.
FORMAT_VERSION = "2"
READABLE_VERSIONS = ("1", "2")
#: The Panda hand's finger joints (prismatic, each half the opening, m) as the URDF names them.
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
#: Most poses one TCP path message carries (a longer path is thinned evenly).
MAX_PATH_POSES = 1000
#: Robot base frame: the world frame of a demonstration.
BASE_FRAME = "panda_link0"

TOPIC_TCP_POSE = "/cvfd/tcp_pose"
TOPIC_TF = "/tf"
TOPIC_JOINT_STATES = "/cvfd/joint_states"
TOPIC_GRIPPER = "/cvfd/gripper"
TOPIC_TASK_INSTANCE = "/cvfd/task_instance"
TOPIC_TCP_PATH = "/cvfd/tcp_path"
TOPIC_KEY_POSES = "/cvfd/key_poses"
TOPIC_CAMERA = "/cvfd/camera"
TOPIC_SLOT_POSE = "/cvfd/slot_pose"
#: Channels without which a file is not a demonstration.
REQUIRED_TOPICS = (TOPIC_TCP_POSE, TOPIC_TASK_INSTANCE)

METADATA_RECORD = "cvfd.demonstration"

NS_PER_S = 1_000_000_000
#: First bytes of every MCAP file (the spec's magic).
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Number of float joint angles / quaternion / position components.
N_JOINTS = len(ARM_JOINTS)
#: Permission bits of a newly created file (rw-r--r--).
NEW_FILE_MODE = 0o644

# --- JSON schemas --------------------------------------------------------------------
# Foxglove's well-known schemas as it publishes them (title/type/properties); Foxglove
# recognises them by schema name, other tools can read the JSON schema.

_TIME_SCHEMA = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": NS_PER_S - 1},
    },
}
_VECTOR3_SCHEMA = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {axis: {"type": "number"} for axis in "xyz"},
}
_QUATERNION_SCHEMA = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {axis: {"type": "number"} for axis in "xyzw"},
}
_POSE_SCHEMA = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {"position": _VECTOR3_SCHEMA, "orientation": _QUATERNION_SCHEMA},
}
_T_S_SCHEMA = {"type": "number", "description": "cvfd extension: sample time, float seconds (exact)"}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME_SCHEMA,
            "frame_id": {"type": "string"},
            "pose": _POSE_SCHEMA,
            "t_s": _T_S_SCHEMA,
        },
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME_SCHEMA,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VECTOR3_SCHEMA,
            "rotation": _QUATERNION_SCHEMA,
        },
    },
    "foxglove.JointStates": {
        "title": "foxglove.JointStates",
        "description": "The state of a set of joints at a given time (rad, m)",
        "type": "object",
        "properties": {
            "timestamp": _TIME_SCHEMA,
            "joints": {
                "type": "array",
                "items": {
                    "title": "foxglove.JointState",
                    "type": "object",
                    "properties": {"name": {"type": "string"}, "position": {"type": "number"}},
                },
            },
        },
    },
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame",
        "description": "An array of timestamped poses for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME_SCHEMA,
            "frame_id": {"type": "string"},
            "poses": {"type": "array", "items": _POSE_SCHEMA},
        },
    },
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage",
        "description": "A compressed image",
        "type": "object",
        "properties": {
            "timestamp": _TIME_SCHEMA,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    "cvfd.JointState": {
        "title": "cvfd.JointState",
        "description": "Panda arm joint angles (rad)",
        "type": "object",
        "properties": {
            "timestamp": _TIME_SCHEMA,
            "name": {"type": "array", "items": {"type": "string"}, "minItems": N_JOINTS, "maxItems": N_JOINTS},
            "position": {"type": "array", "items": {"type": "number"}, "minItems": N_JOINTS, "maxItems": N_JOINTS},
        },
    },
    "cvfd.GripperState": {
        "title": "cvfd.GripperState",
        "description": "Opening of the parallel-jaw gripper (m)",
        "type": "object",
        "properties": {"timestamp": _TIME_SCHEMA, "width_m": {"type": "number", "minimum": 0}},
    },
    "cvfd.TaskInstance": {
        "title": "cvfd.TaskInstance",
        "description": "Poses of the task objects in the robot base frame",
        "type": "object",
        "properties": {
            "objects": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"name": {"type": "string"}, "pose": _POSE_SCHEMA},
                },
            }
        },
    },
}

#: Schema name of each channel.
CHANNEL_SCHEMAS = {
    TOPIC_TCP_POSE: "foxglove.PoseInFrame",
    TOPIC_TF: "foxglove.FrameTransform",
    TOPIC_JOINT_STATES: "foxglove.JointStates",
    TOPIC_TCP_PATH: "foxglove.PosesInFrame",
    TOPIC_KEY_POSES: "foxglove.PosesInFrame",
    TOPIC_CAMERA: "foxglove.CompressedImage",
    TOPIC_SLOT_POSE: "foxglove.PoseInFrame",
    TOPIC_GRIPPER: "cvfd.GripperState",
    TOPIC_TASK_INSTANCE: "cvfd.TaskInstance",
}


def stamp_message(t_ns: int) -> dict[str, int]:
    """A Foxglove ``time`` (``sec``, ``nsec``) of integer nanoseconds ``t_ns``."""
    sec, nsec = divmod(int(t_ns), NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def pose_message(T: pin.SE3) -> dict[str, dict[str, float]]:
    """A Foxglove ``Pose`` (position m, orientation quaternion x y z w) of ``T``."""
    v = pose_to_xyz_quat(T)
    return {
        "position": dict(zip("xyz", map(float, v[:3]))),
        "orientation": dict(zip("xyzw", map(float, v[3:]))),
    }


def transform_message(t_ns: int, child: str, T_base_child: pin.SE3) -> dict[str, Any]:
    """A ``foxglove.FrameTransform`` from the base frame to ``child`` at ``t_ns`` (ns)."""
    pose = pose_message(T_base_child)
    return {
        "timestamp": stamp_message(t_ns),
        "parent_frame_id": BASE_FRAME,
        "child_frame_id": child,
        "translation": pose["position"],
        "rotation": pose["orientation"],
    }


def joint_states_message(stamp: dict[str, int], q: Any, gripper_width_m: float | None = None) -> dict[str, Any]:
    """A ``foxglove.JointStates`` message: the arm's 7 angles ``q`` (rad) and, with the
    hand's opening (m), its two finger joints at half of it each (the URDF's joints, so
    Foxglove's 3D panel moves the fingers too)."""
    joints = [{"name": name, "position": float(x)} for name, x in zip(ARM_JOINTS, q, strict=True)]
    if gripper_width_m is not None:
        joints += [{"name": name, "position": 0.5 * float(gripper_width_m)} for name in FINGER_JOINTS]
    return {"timestamp": stamp, "joints": joints}


def arm_positions(message: dict[str, Any], version: str) -> list[Any]:
    """The 7 arm joint positions of a joint-states message of file ``version``, in
    :data:`ARM_JOINTS` order; a :class:`ValueError` saying what is wrong otherwise."""
    if version == "1":
        if list(message.get("name") or []) != list(ARM_JOINTS):
            raise ValueError(f"joint names {message.get('name')!r}, expected {list(ARM_JOINTS)}")
        position = message.get("position")
        if not isinstance(position, list) or len(position) != N_JOINTS:
            raise ValueError(f"'position' must be a list of {N_JOINTS} angles")
        return position
    joints = message.get("joints")
    if not isinstance(joints, list) or not all(isinstance(j, dict) for j in joints):
        raise ValueError("'joints' must be a list of {name, position} objects")
    by_name = {j.get("name"): j.get("position") for j in joints}
    missing = [n for n in ARM_JOINTS if n not in by_name]
    if missing:
        raise ValueError(f"no position for joint(s) {missing}")
    return [by_name[n] for n in ARM_JOINTS]


def thinned(n: int, most: int = MAX_PATH_POSES) -> list[int]:
    """Indices of at most ``most`` of ``n`` samples, evenly spread, first and last kept."""
    if n <= most:
        return list(range(n))
    return sorted({round(i * (n - 1) / (most - 1)) for i in range(most)})
