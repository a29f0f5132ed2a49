"""libfranka's errors and robot modes in cvfd's terms (pure functions, no driver).

What arrives from the driver. panda-python binds libfranka 0.9.2 with pybind11 and
registers no exception types of its own for the robot: ``franka::ControlException``,
``CommandException`` and ``NetworkException`` all derive from ``std::runtime_error``
and reach Python as :class:`RuntimeError` carrying libfranka's message (bindings that
do register them, such as pylibfranka's, give them those class names; both are read
here). The messages, as libfranka 0.9.2 writes them (its library's strings):

- ``libfranka: Move command aborted: motion aborted by reflex! ["joint_velocity_violation"]``
  followed by ``control_command_success_rate: 0.97``: a reflex, its reasons the
  robot state's error flags in brackets;
- ``libfranka: Move command aborted: User Stop pressed!``;
- ``libfranka: Move command rejected: command not possible in the current mode ("Reflex")``
  (or ``("User stopped")``, ``("Guiding")``, ...);
- ``libfranka: ... command rejected: manual error recovery required!``;
- ``libfranka: Move command preempted!``: :meth:`Robot.stop` from another thread;
- ``libfranka: Connection timeout...``, ``libfranka: UDP receive: ...``,
  ``libfranka: server closed connection``, ``libfranka: Connection to FCI refused...``:
  the network.

:func:`fault_from_exception` turns one of them into a typed
:class:`~cvfd.errors.RobotFault`; :func:`fault_from_reflexes` does the same for the
robot state's error flags (:func:`active_errors` reads them off libfranka's
``Errors`` object).

libfranka's naming of the motion-generator discontinuities: a "velocity
discontinuity" is an acceleration above the limit (the velocity jumped), an
"acceleration discontinuity" a jerk above it; they map to cvfd's
``JOINT_ACCELERATION_DISCONTINUITY`` and ``JOINT_JERK_DISCONTINUITY``.
"""

from __future__ import annotations

import re

from cvfd.errors import CommunicationError, ReflexError, RobotFault, UserStopError
from cvfd.hal.types import FaultKind, RobotMode

#: Kind of a reflex the mapping does not name (RobotFault's own default).
UNKNOWN_KIND = "unknown"

#: The robot state's error flags (libfranka ``Errors``) that cvfd names, and the kind.
REFLEX_KINDS: dict[str, FaultKind] = {
    "joint_position_limits_violation": FaultKind.JOINT_POSITION_LIMIT,
    "joint_motion_generator_position_limits_violation": FaultKind.JOINT_POSITION_LIMIT,
    "cartesian_motion_generator_joint_position_limits_violation": FaultKind.JOINT_POSITION_LIMIT,
    "joint_velocity_violation": FaultKind.JOINT_VELOCITY_LIMIT,
    "joint_motion_generator_velocity_limits_violation": FaultKind.JOINT_VELOCITY_LIMIT,
    "cartesian_motion_generator_joint_velocity_limits_violation": FaultKind.JOINT_VELOCITY_LIMIT,
    "joint_motion_generator_velocity_discontinuity": FaultKind.JOINT_ACCELERATION_DISCONTINUITY,
    "cartesian_motion_generator_joint_velocity_discontinuity": FaultKind.JOINT_ACCELERATION_DISCONTINUITY,
    "joint_motion_generator_acceleration_discontinuity": FaultKind.JOINT_JERK_DISCONTINUITY,
    "cartesian_motion_generator_joint_acceleration_discontinuity": FaultKind.JOINT_JERK_DISCONTINUITY,
    "joint_position_motion_generator_start_pose_invalid": FaultKind.START_MISMATCH,
    "joint_reflex": FaultKind.COLLISION,
    "cartesian_reflex": FaultKind.COLLISION,
    "self_collision_avoidance_violation": FaultKind.COLLISION,
    "communication_constraints_violation": FaultKind.COMMUNICATION,
}
#: When several flags are up, the one reported: the cause before its consequences
#: (a collision makes the velocity jump; a missed packet makes the command jump).
_PRIORITY = (
    FaultKind.COMMUNICATION,
    FaultKind.COLLISION,
    FaultKind.START_MISMATCH,
    FaultKind.JOINT_POSITION_LIMIT,
    FaultKind.JOINT_VELOCITY_LIMIT,
    FaultKind.JOINT_ACCELERATION_DISCONTINUITY,
    FaultKind.JOINT_JERK_DISCONTINUITY,
)

#: What a person should do after each kind of reflex.
_ADVICE = {
    FaultKind.COMMUNICATION: (
        "commands missed their 1 ms deadline (network or scheduling): connect the workstation directly to "
        "the controller's FCI port, run it on a realtime kernel (hal.franka.realtime), keep other load off, "
        "then call recover()"
    ),
    FaultKind.COLLISION: (
        "the arm felt more external force than the collision thresholds allow: look for what it touched, "
        "call recover() and move it away; raise hal.franka.*_thresholds only if the contact was intended"
    ),
    FaultKind.START_MISMATCH: "the trajectory did not start where the arm is: plan it from state().q",
    FaultKind.JOINT_POSITION_LIMIT: (
        "a joint reached its position limit: guide the arm away from the limit (or call recover()) and "
        "plan inside the limits"
    ),
    FaultKind.JOINT_VELOCITY_LIMIT: "a joint exceeded its velocity limit: time-scale the plan within the limits",
    FaultKind.JOINT_ACCELERATION_DISCONTINUITY: (
        "the commanded velocity jumped (acceleration above the limit): time-scale the plan within the limits"
    ),
    FaultKind.JOINT_JERK_DISCONTINUITY: (
        "the commanded acceleration jumped (jerk above the limit): time-scale the plan within the limits"
    ),
}

#: libfranka's RobotMode names -> cvfd's. ``kAutomaticErrorRecovery`` (recovery in
#: progress) and ``kOther`` (brakes locked, Desk in control, FCI off) accept no
#: motion: REFLEX, i.e. "needs recover()".
MODES: dict[str, RobotMode] = {
    "kIdle": RobotMode.IDLE,
    "kMove": RobotMode.MOVING,
    "kGuiding": RobotMode.GUIDING,
    "kReflex": RobotMode.REFLEX,
    "kUserStopped": RobotMode.USER_STOP,
    "kAutomaticErrorRecovery": RobotMode.REFLEX,
    "kOther": RobotMode.REFLEX,
}
#: libfranka's words for a mode in "command not possible in the current mode (...)".
_MODE_WORDS = {
    "User stopped": RobotMode.USER_STOP,
    "Reflex": RobotMode.REFLEX,
    "Guiding": RobotMode.GUIDING,
    "Move": RobotMode.MOVING,
    "Idle": RobotMode.IDLE,
}

_BRACKETS = re.compile(r"\[([^\]]*)\]")
_MODE_IN_MESSAGE = re.compile(r'current mode \("?([^")]*)"?\)')
_NETWORK_MARKERS = ("connection", "udp ", "tcp ", "network", "server closed", "timeout")


def mode_from_libfranka(mode) -> RobotMode:
    """cvfd's mode of libfranka's ``RobotMode`` (the enum or its name, e.g. ``"kReflex"``)."""
    name = getattr(mode, "name", mode)
    return MODES.get(str(name), RobotMode.REFLEX)


def active_errors(errors) -> list[str]:
    """Names of the flags that are up in libfranka's ``Errors`` object (or anything
    with those boolean attributes), in :data:`REFLEX_KINDS` order, then the rest as
    its ``repr`` lists them (libfranka prints ``["name", ...]``)."""
    up = [name for name in REFLEX_KINDS if bool(getattr(errors, name, False))]
    return up + [n for n in reflex_names(repr(errors)) if n not in up]


def reflex_names(message: str) -> list[str]:
    """The reflex reasons libfranka lists in brackets in ``message`` (may be empty)."""
    names: list[str] = []
    for group in _BRACKETS.findall(message):
        names += [n.strip().strip('"').strip("'") for n in group.split(",") if n.strip().strip("\"'")]
    return names


def fault_from_reflexes(names: list[str], where: str = "") -> RobotFault:
    """The typed fault of the robot's error flags ``names`` (libfranka's words); ``where``
    (e.g. "2.314 s into the trajectory") is added to the message."""
    kinds = [REFLEX_KINDS[n] for n in names if n in REFLEX_KINDS]
    at = f" {where}" if where else ""
    listed = ", ".join(names) if names else "no reason given"
    if not kinds:
        return ReflexError(
            f"the robot stopped itself ({listed}){at}. Read Desk's log for the reason, clear it there or call "
            "recover(), then try again.",
            kind=UNKNOWN_KIND,
        )
    kind = min(kinds, key=_PRIORITY.index)
    text = f"{kind.value.replace('_', ' ')} reflex ({listed}){at}; the arm stopped: {_ADVICE[kind]}."
    if kind is FaultKind.COMMUNICATION:
        return CommunicationError(text, kind=kind.value)
    return ReflexError(text, kind=kind.value)


def _exception_class(exc: BaseException) -> str:
    return type(exc).__name__


def fault_from_exception(exc: BaseException, where: str = "") -> RobotFault:
    """The typed fault of an error the driver raised (libfranka's ControlException,
    CommandException, NetworkException, as their own types or as RuntimeError with
    libfranka's message; module doc)."""
    message = str(exc)
    lower = message.lower()
    at = f" {where}" if where else ""
    cls = _exception_class(exc)
    if "user stop" in lower:
        return UserStopError(
            f"the user stop was pressed{at}: the arm stopped. Release it (turn the button), then call recover().",
            kind=FaultKind.USER_STOP.value,
        )
    if "aborted by reflex" in lower or cls == "ControlException":
        return fault_from_reflexes(reflex_names(message), where)
    mode = _MODE_IN_MESSAGE.search(message)
    if mode is not None:
        robot_mode = _MODE_WORDS.get(mode.group(1).strip(), RobotMode.REFLEX)
        if robot_mode is RobotMode.USER_STOP:
            return UserStopError(
                f"the robot refused the command{at}: the user stop is engaged. Release it, then call recover().",
                kind=FaultKind.USER_STOP.value,
            )
        hint = "call stop_guiding() first" if robot_mode is RobotMode.GUIDING else "call recover() first"
        return ReflexError(
            f"the robot refused the command in mode {mode.group(1)!r}{at}: {hint}.", kind=FaultKind.NOT_READY.value
        )
    if "manual error recovery" in lower:
        return ReflexError(
            f"the robot needs a manual error recovery{at} (libfranka: {message.strip()}): open Desk, follow its "
            "instructions (often: guide the arm out of a joint limit with the brakes open), then call recover().",
            kind=FaultKind.NOT_READY.value,
        )
    if "fci refused" in lower:
        return CommunicationError(
            f"the controller refused the FCI connection{at}: activate FCI in Desk (and install the FCI feature), "
            "then call recover().",
            kind=FaultKind.COMMUNICATION.value,
        )
    if cls == "NetworkException" or any(m in lower for m in _NETWORK_MARKERS):
        return CommunicationError(
            f"lost the connection to the robot{at} ({message.strip()}): check the cable to the controller's FCI "
            "port and that the controller is on, then call recover().",
            kind=FaultKind.COMMUNICATION.value,
        )
    return ReflexError(
        f"the robot rejected the command{at} ({cls}: {message.strip()}); the arm is at rest. Check Desk, call "
        "recover() and try again.",
        kind=FaultKind.NOT_READY.value,
    )


def is_preemption(exc: BaseException) -> bool:
    """Whether ``exc`` is libfranka ending a motion because ``Robot.stop()`` asked it to
    (``... command preempted!``, or a plain ``... command aborted!`` without a reason)."""
    lower = str(exc).lower().strip()
    return "preempted" in lower or lower.endswith("command aborted!")


class Disconnected:
    """Stands in for a driver object (panda-python's ``Panda``, libfranka's ``Robot`` or ``Gripper``) after the
    backend's ``close()``: every call raises the ``RuntimeError`` a lost connection raises, so the backend's own
    mapping reports it. Dropping the last reference to the driver object is what makes libfranka disconnect."""

    def __init__(self, what: str):
        self._what = what

    def __getattr__(self, name: str):
        def closed(*args, **kwargs):
            raise RuntimeError(f"libfranka: {self._what}: connection closed by close(); connect again")

        return closed
