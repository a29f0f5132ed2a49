"""The layout of a demonstration file (MCAP, JSON schemas): the channels, the schemas
their messages follow, the metadata record. :mod:`cvfd.skill.demo_io` writes and reads
it; the table of channels is in its docstring."""

from __future__ import annotations

from typing import Any

from cvfd.skill.demonstration import ARM_JOINTS

#: Version of this layout; written to and checked in the metadata record.
FORMAT_VERSION = "1"
#: Robot base frame: the world frame of a demonstration.
BASE_FRAME = "panda_link0"

TOPIC_TCP_POSE = "/cvfd/tcp_pose"
TOPIC_TF = "/tf"
TOPIC_JOINT_STATES = "/cvfd/joint_states"
TOPIC_GRIPPER = "/cvfd/gripper"
TOPIC_TASK_INSTANCE = "/cvfd/task_instance"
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
    TOPIC_JOINT_STATES: "cvfd.JointState",
    TOPIC_GRIPPER: "cvfd.GripperState",
    TOPIC_TASK_INSTANCE: "cvfd.TaskInstance",
}
