"""Typed errors of cvfd.

Every error a user can cause (a file, a command, a configuration, an object pose)
is one of these, with a message that says what was wrong and what to do about it.
Code that catches them can decide by type: a :class:`DataError` never moved the
robot; a :class:`PlanningError` means no motion was produced at all.
"""

from __future__ import annotations


class CvfdError(Exception):
    """Base class of every error cvfd raises on purpose."""


class ConfigError(CvfdError):
    """A configuration file or option is missing, malformed or out of range."""


class DataError(CvfdError):
    """Input data (a pose, an array, a file's content) is malformed."""


class DemonstrationError(DataError):
    """A demonstration file or its content cannot be used."""


class TransferError(CvfdError):
    """A demonstration cannot be transferred to the given task instance."""


class PlanningError(CvfdError):
    """No motion could be planned; nothing partial is returned."""


class ContactForeseenError(PlanningError):
    """The motion would touch something in cvfd's model of the cell; ``what`` names the
    model ("panel", "sapling tray", ...)."""

    def __init__(self, message: str, what: str = ""):
        super().__init__(message)
        self.what = what


class FreeMoveBlockedError(PlanningError):
    """A free-space move into an object's phase would touch the cell; another way in
    (a standoff on the phase's first screw) may not."""


class UnreachablePoseError(PlanningError):
    """The arm cannot reach a key pose (out of workspace or joint limits)."""


class JointLimitError(PlanningError):
    """The path runs into a joint limit before reaching its goal."""


class TrajectoryLimitError(PlanningError):
    """A time-scaled trajectory breaks a velocity, acceleration or jerk limit."""


class PerceptionError(CvfdError):
    """An image does not support a trustworthy estimate."""


class RobotFault(CvfdError):
    """The robot reported a fault (reflex, communication, user stop).

    ``kind`` is one of :class:`cvfd.hal.types.FaultKind`'s values, so that callers can
    decide by kind; the message says what happened in words."""

    def __init__(self, message: str, kind: str = "unknown"):
        super().__init__(message)
        self.kind = kind


class ReflexError(RobotFault):
    """The robot stopped itself: a limit or discontinuity reflex, or a collision."""


class CommunicationError(RobotFault):
    """The connection to the robot (or camera) broke or missed its deadlines."""


class UserStopError(RobotFault):
    """The user stop (or an external e-stop) is engaged."""


class CameraError(CvfdError):
    """The camera gave no frame (timeout, disconnected) or an unusable one."""


class GripperError(CvfdError):
    """The gripper failed a command or lost its object."""
