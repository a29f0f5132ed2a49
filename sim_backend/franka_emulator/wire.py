"""libfranka 0.9.2's messages on the wire: the robot's (protocol version 5) and the hand's (version 3).

Everything is little-endian and packed. The layouts are numpy structured dtypes, so a message is one
``np.zeros((), dtype)`` record, filled by field name and sent as ``record.tobytes()``; matrices are 4x4
column-major, 16 float64 (``np.asarray(T).T.ravel()``). The sources of every number are in
docs/design/franka-emulator-notes.md.

Robot, TCP port :data:`ROBOT_PORT`: each request and response starts with :data:`ROBOT_HEADER`
(``command``, ``command_id``, ``size`` in bytes including the header); a response then has a u8 status.
Robot, UDP: the controller sends :data:`ROBOT_STATE` (2373 bytes) every millisecond to the port the client
named in Connect, and the client answers each state it acts on with :data:`ROBOT_COMMAND` (370 bytes).
Hand, TCP port :data:`GRIPPER_PORT`: the header is :data:`GRIPPER_HEADER` (``command`` u16), the status a
u16; the hand's state over UDP is :data:`GRIPPER_STATE` (23 bytes).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

ROBOT_PORT = 1337
GRIPPER_PORT = 1338
ROBOT_VERSION = 5
GRIPPER_VERSION = 3

_F8, _U8, _BOOL = "<f8", "u1", "?"


def _struct(*fields: tuple) -> np.dtype:
    """A packed little-endian record of ``(name, type[, shape])`` fields, in order."""
    return np.dtype(list(fields), align=False)


ROBOT_HEADER = _struct(("command", "<u4"), ("command_id", "<u4"), ("size", "<u4"))
GRIPPER_HEADER = _struct(("command", "<u2"), ("command_id", "<u4"), ("size", "<u4"))

ROBOT_STATE = _struct(
    ("message_id", "<u8"),
    *((name, _F8, (16,)) for name in ("O_T_EE", "O_T_EE_d", "F_T_EE", "EE_T_K", "F_T_NE", "NE_T_EE")),
    ("m_ee", _F8),
    ("I_ee", _F8, (9,)),
    ("F_x_Cee", _F8, (3,)),
    ("m_load", _F8),
    ("I_load", _F8, (9,)),
    ("F_x_Cload", _F8, (3,)),
    ("elbow", _F8, (2,)),
    ("elbow_d", _F8, (2,)),
    *((name, _F8, (7,)) for name in ("tau_J", "tau_J_d", "dtau_J", "q", "q_d", "dq", "dq_d", "ddq_d")),
    ("joint_contact", _F8, (7,)),
    ("cartesian_contact", _F8, (6,)),
    ("joint_collision", _F8, (7,)),
    ("cartesian_collision", _F8, (6,)),
    ("tau_ext_hat_filtered", _F8, (7,)),
    ("O_F_ext_hat_K", _F8, (6,)),
    ("K_F_ext_hat_K", _F8, (6,)),
    ("O_dP_EE_d", _F8, (6,)),
    ("O_ddP_O", _F8, (3,)),
    ("elbow_c", _F8, (2,)),
    ("delbow_c", _F8, (2,)),
    ("ddelbow_c", _F8, (2,)),
    ("O_T_EE_c", _F8, (16,)),
    ("O_dP_EE_c", _F8, (6,)),
    ("O_ddP_EE_c", _F8, (6,)),
    ("theta", _F8, (7,)),
    ("dtheta", _F8, (7,)),
    ("motion_generator_mode", _U8),
    ("controller_mode", _U8),
    ("errors", _BOOL, (41,)),
    ("reflex_reason", _BOOL, (41,)),
    ("robot_mode", _U8),
    ("control_command_success_rate", _F8),
)

ROBOT_COMMAND = _struct(
    ("message_id", "<u8"),
    ("q_c", _F8, (7,)),
    ("dq_c", _F8, (7,)),
    ("O_T_EE_c", _F8, (16,)),
    ("O_dP_EE_c", _F8, (6,)),
    ("elbow_c", _F8, (2,)),
    ("valid_elbow", _BOOL),
    ("motion_generation_finished", _BOOL),
    ("tau_J_d", _F8, (7,)),
)

GRIPPER_STATE = _struct(
    ("message_id", "<u4"),
    ("width", _F8),
    ("max_width", _F8),
    ("is_grasped", _BOOL),
    ("temperature", "<u2"),
)

#: Request bodies (after the header) of the robot's commands that carry data.
CONNECT = _struct(("version", "<u2"), ("udp_port", "<u2"))
MOVE = _struct(
    ("controller_mode", "<u4"),
    ("motion_generator_mode", "<u4"),
    ("max_path_deviation", _F8, (3,)),
    ("max_goal_pose_deviation", _F8, (3,)),
)
LOAD_MODEL_LIBRARY = _struct(("architecture", _U8), ("system", _U8))
GRIPPER_GRASP = _struct(("width", _F8), ("epsilon_inner", _F8), ("epsilon_outer", _F8), ("speed", _F8), ("force", _F8))
GRIPPER_MOVE = _struct(("width", _F8), ("speed", _F8))


class RobotCommand(IntEnum):
    """The robot's TCP commands (``ROBOT_HEADER.command``) in libfranka 0.9.2."""

    CONNECT = 0
    MOVE = 1
    STOP_MOVE = 2
    GET_CARTESIAN_LIMIT = 3
    SET_COLLISION_BEHAVIOR = 4
    SET_JOINT_IMPEDANCE = 5
    SET_CARTESIAN_IMPEDANCE = 6
    SET_GUIDING_MODE = 7
    SET_EE_TO_K = 8
    SET_NE_TO_EE = 9
    SET_LOAD = 10
    SET_FILTERS = 11
    AUTOMATIC_ERROR_RECOVERY = 12
    LOAD_MODEL_LIBRARY = 13


#: Request sizes (bytes, header included) by command: libfranka sends exactly these.
ROBOT_REQUEST_SIZE = {
    RobotCommand.CONNECT: 16,
    RobotCommand.MOVE: 68,
    RobotCommand.STOP_MOVE: 12,
    RobotCommand.GET_CARTESIAN_LIMIT: 16,
    RobotCommand.SET_COLLISION_BEHAVIOR: 428,
    RobotCommand.SET_JOINT_IMPEDANCE: 68,
    RobotCommand.SET_CARTESIAN_IMPEDANCE: 60,
    RobotCommand.SET_GUIDING_MODE: 19,
    RobotCommand.SET_EE_TO_K: 140,
    RobotCommand.SET_NE_TO_EE: 140,
    RobotCommand.SET_LOAD: 116,
    RobotCommand.SET_FILTERS: 52,
    RobotCommand.AUTOMATIC_ERROR_RECOVERY: 12,
    RobotCommand.LOAD_MODEL_LIBRARY: 14,
}


class MoveStatus(IntEnum):
    SUCCESS = 0
    MOTION_STARTED = 1
    PREEMPTED = 2
    COMMAND_NOT_POSSIBLE_REJECTED = 3
    START_AT_SINGULAR_POSE_REJECTED = 4
    INVALID_ARGUMENT_REJECTED = 5
    REFLEX_ABORTED = 6
    EMERGENCY_ABORTED = 7
    INPUT_ERROR_ABORTED = 8
    ABORTED = 9


class StopMoveStatus(IntEnum):
    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    EMERGENCY_ABORTED = 2
    REFLEX_ABORTED = 3
    ABORTED = 4


class RecoveryStatus(IntEnum):
    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    MANUAL_ERROR_RECOVERY_REQUIRED_REJECTED = 2
    REFLEX_ABORTED = 3
    EMERGENCY_ABORTED = 4
    ABORTED = 5


class SetterStatus(IntEnum):
    """Status of the getters and setters (commands 3-11) and of LoadModelLibrary (0 or 1)."""

    SUCCESS = 0
    COMMAND_NOT_POSSIBLE_REJECTED = 1
    INVALID_ARGUMENT_REJECTED = 2


class MoveControllerMode(IntEnum):
    """``MOVE.controller_mode`` (the request's numbering)."""

    JOINT_IMPEDANCE = 0
    CARTESIAN_IMPEDANCE = 1
    EXTERNAL_CONTROLLER = 2


class MoveMotionGeneratorMode(IntEnum):
    """``MOVE.motion_generator_mode`` (the request's numbering)."""

    JOINT_POSITION = 0
    JOINT_VELOCITY = 1
    CARTESIAN_POSITION = 2
    CARTESIAN_VELOCITY = 3


class StateMotionGeneratorMode(IntEnum):
    """``ROBOT_STATE.motion_generator_mode`` (numbered apart from the request's)."""

    IDLE = 0
    JOINT_POSITION = 1
    JOINT_VELOCITY = 2
    CARTESIAN_POSITION = 3
    CARTESIAN_VELOCITY = 4


class StateControllerMode(IntEnum):
    JOINT_IMPEDANCE = 0
    CARTESIAN_IMPEDANCE = 1
    EXTERNAL_CONTROLLER = 2
    OTHER = 3


class RobotMode(IntEnum):
    """``ROBOT_STATE.robot_mode``, numbered as ``franka::RobotMode``."""

    OTHER = 0
    IDLE = 1
    MOVE = 2
    GUIDING = 3
    REFLEX = 4
    USER_STOPPED = 5
    AUTOMATIC_ERROR_RECOVERY = 6


#: The state's mode shown for a Move request's modes.
STATE_MODE_OF_MOVE = {
    MoveMotionGeneratorMode.JOINT_POSITION: StateMotionGeneratorMode.JOINT_POSITION,
    MoveMotionGeneratorMode.JOINT_VELOCITY: StateMotionGeneratorMode.JOINT_VELOCITY,
    MoveMotionGeneratorMode.CARTESIAN_POSITION: StateMotionGeneratorMode.CARTESIAN_POSITION,
    MoveMotionGeneratorMode.CARTESIAN_VELOCITY: StateMotionGeneratorMode.CARTESIAN_VELOCITY,
}


class Error(IntEnum):
    """Indices into ``ROBOT_STATE.errors`` and ``reflex_reason`` (the 41 flags of libfranka 0.9.2); the ones the
    emulator raises."""

    JOINT_POSITION_LIMITS_VIOLATION = 0
    SELF_COLLISION_AVOIDANCE_VIOLATION = 2
    JOINT_VELOCITY_VIOLATION = 3
    JOINT_REFLEX = 6
    CARTESIAN_REFLEX = 7
    JOINT_MOTION_GENERATOR_POSITION_LIMITS_VIOLATION = 12
    JOINT_MOTION_GENERATOR_VELOCITY_LIMITS_VIOLATION = 13
    JOINT_MOTION_GENERATOR_VELOCITY_DISCONTINUITY = 14
    JOINT_MOTION_GENERATOR_ACCELERATION_DISCONTINUITY = 15
    COMMUNICATION_CONSTRAINTS_VIOLATION = 25
    POWER_LIMIT_VIOLATION = 26


N_ERRORS = 41


class GripperCommand(IntEnum):
    CONNECT = 0
    HOMING = 1
    GRASP = 2
    MOVE = 3
    STOP = 4


class GripperStatus(IntEnum):
    SUCCESS = 0
    FAIL = 1
    UNSUCCESSFUL = 2
    ABORTED = 3


GRIPPER_REQUEST_SIZE: dict[int, int] = {
    GripperCommand.CONNECT: 14,
    GripperCommand.HOMING: 10,
    GripperCommand.GRASP: 50,
    GripperCommand.MOVE: 26,
    GripperCommand.STOP: 10,
}


def column_major(T: np.ndarray) -> np.ndarray:
    """(16,) the 4x4 matrix ``T`` column by column, as libfranka's ``std::array<double, 16>``."""
    return np.asarray(T, dtype=float).reshape(4, 4).T.ravel()


def robot_response(command: int, command_id: int, status: int, body: bytes = b"") -> bytes:
    """A robot TCP response: the header (``size`` counts all of it), the u8 status, ``body``."""
    header = np.array((command, command_id, ROBOT_HEADER.itemsize + 1 + len(body)), dtype=ROBOT_HEADER)
    return header.tobytes() + bytes([status]) + body


def gripper_response(command: int, command_id: int, status: int, body: bytes = b"") -> bytes:
    """A hand TCP response: the header, the u16 status, ``body``."""
    header = np.array((command, command_id, GRIPPER_HEADER.itemsize + 2 + len(body)), dtype=GRIPPER_HEADER)
    return header.tobytes() + int(status).to_bytes(2, "little") + body
